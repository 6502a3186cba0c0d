"""Shippable rigs: K-sparse weights and (optionally) rigid handles, from a dense rig.

Starting from the dense HSIS rig ``(X, W)`` the alternation

1. start: affine handles are the dense ones; rigid handles are a rigid fit
   per region and pose (region = each vertex's dominant dense handle,
   :func:`region_rigid_fit`);
2. weights: :func:`sparse_weights` (supports by the error each candidate
   handle removes: greedy at the start, add-drop swaps every ``swap_every``
   iterations, the previous support kept where nothing does better; the
   weights on the fixed supports in between);
3. handles: least squares for fixed weights (affine,
   :func:`handles_given_coefficients`) or SSDR's weighted Procrustes sweep
   (rigid, :func:`rigid_handles`);

repeats 2-3 while the relative decrease of the energy
``E = sum_i || V_i X w_i - y_i ||^2`` is at least ``tol``. Each half-step
is an exact minimisation over its block (or keeps the previous point), so
``E`` is non-increasing.
"""

import time
from typing import NamedTuple

import numpy as np

from ..bilinear import handles_given_coefficients
from ..errors import HsisError
from .rigid_handles import region_rigid_fit, rigid_handles
from .sparse_weights import handle_gram, solve_fixed_support, sparse_weights

#: support re-choice (swaps) every this many iterations: measured on cat-poses H=10 rigid,
#: 40 iterations, see results/shippable.md
SWAP_EVERY = 3


class ShippableRig(NamedTuple):
    """Result of :func:`shippable_rig`.

    Attributes
    ----------
    handles : (12P, H) float array
    weights : (N, H) float array
        At most K non-zeros per row, rows on the simplex.
    support : (N, K) int array
    history : list of float
        Energy after the first weight solve and after every iteration
        (non-increasing).
    """

    handles: np.ndarray
    weights: np.ndarray
    support: np.ndarray
    history: list


def shippable_rig(vb, Y, handles, weights, max_influences, rigid=False, tol=1e-4,
                  max_iter=100, max_time=None, swap_every=SWAP_EVERY, progress=None,
                  should_stop=None):
    """Alternate K-sparse weights and affine or rigid handles from a dense rig.

    Parameters
    ----------
    vb : (N, 4) float array
        Homogeneous rest positions (normalised).
    Y : (N, 3P) float array
        Stacked deformed positions (normalised).
    handles : (12P, H) float array
        Dense rig's handles.
    weights : (N, H) float array
        Dense rig's weights.
    max_influences : int
        K, at most this many non-zero weights per vertex (K >= H: dense).
    rigid : bool
        Rotation + translation handles (det +1) instead of affine ones.
    tol : float
        Stop when an iteration lowers ``E`` by less than ``tol`` relatively.
    max_iter : int
    max_time : float, optional
        Seconds.
    swap_every : int
        Every this many iterations the supports are re-chosen (one add-drop
        swap per vertex, :func:`swap_supports`, kept where it lowers the
        error); in between only the weights on the supports are re-solved.
    progress : callable, optional
        ``progress(iteration, energy)``.
    should_stop : callable, optional
        Polled between iterations; True ends the loop with the current rig.

    Returns
    -------
    ShippableRig
    """
    N, R3 = Y.shape
    H = weights.shape[1]
    K = int(max_influences)
    if K < 1:
        raise HsisError(f"max_influences: expected an integer >= 1, got {max_influences}")
    K = min(K, H)
    t0 = time.perf_counter()
    if rigid:
        X = region_rigid_fit(vb, Y, np.argmax(weights, axis=1), H)
    else:
        X = np.array(handles, dtype=float)
    sw = sparse_weights(*handle_gram(X, vb, Y), K, swaps=1)
    E = float(sw.energy.sum())
    hist = [E]
    for it in range(1, int(max_iter) + 1):
        if should_stop is not None and should_stop():
            break
        if rigid:
            Xn, _ = rigid_handles(vb, Y, sw.weights, X, sweeps=1)
        else:
            Xn = handles_given_coefficients(sw.weights, vb, Y)
        if (it - 1) % swap_every == 0:
            swn = sparse_weights(*handle_gram(Xn, vb, Y), K, current=sw, greedy=False, swaps=1)
        else:
            swn = solve_fixed_support(Xn, vb, Y, sw)
        En = float(swn.energy.sum())
        if not En <= E:  # rounding at convergence: keep the better point
            break
        dec = (E - En) / max(E, 1e-300)
        X, sw, E = Xn, swn, En
        hist.append(E)
        if progress:
            progress(it, E)
        if dec < tol or (max_time is not None and time.perf_counter() - t0 > max_time):
            break
    return ShippableRig(X, sw.weights, sw.support, hist)
