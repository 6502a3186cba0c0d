"""Stage 5: refinement by alternating handles and weights (beyond HSIS).

(a) handles for fixed weights: linear least squares, one 4H x 4H normal
matrix shared by all 3P right-hand sides; (b) weights for fixed handles:
the Stage-4 QP warm-started from the previous weights. Each half-step is
an exact minimisation, so the error never increases.
"""

import time

import numpy as np

from ..bilinear import handles_given_coefficients
from .weights import lbs_energy, solve_weights_lbs


def refine(vb, Y, handles, weights, tol=1e-4, max_iter=50, max_time=120.0, progress=None):
    """Alternate handles and weights until the relative decrease is below ``tol``.

    Parameters
    ----------
    vb : (N, 4) float array
        Homogeneous rest positions.
    Y : (N, 3P) float array
        Stacked deformed positions.
    handles : (12P, H) float array
        Initial handle points.
    weights : (N, H) float array
        Initial weights (on the simplex).
    tol : float
        Stop when ``(E_old - E_new) / E_old < tol``.
    max_iter : int
    max_time : float
        Seconds.
    progress : callable, optional
        ``progress(iteration, energy)``.

    Returns
    -------
    handles : (12P, H) float array
    weights : (N, H) float array
    history : list of float
        Energy ``sum_i ||V_i X w_i - y_i||^2`` before the first and after
        every iteration (non-increasing).
    """
    t0 = time.perf_counter()
    E = lbs_energy(handles, weights, vb, Y)
    hist = [E]
    for it in range(1, max_iter + 1):
        Xn = handles_given_coefficients(weights, vb, Y)
        # the weights' QP from per-vertex Gram terms: no (N, 3P, H) array
        wn, _, _, En = solve_weights_lbs(Xn, vb, Y, w0=weights)
        if not En <= E:  # numerical noise at convergence: keep the better point
            break
        dec = (E - En) / max(E, 1e-300)
        handles, weights, E = Xn, wn, En
        hist.append(E)
        if progress:
            progress(it, E)
        if dec < tol or time.perf_counter() - t0 > max_time:
            break
    return handles, weights, hist
