"""Shippable rigs: K-sparse weights and (optionally) rigid handles, from a dense rig.

Starting from the dense HSIS rig ``(X, W)`` the alternation

1. start: an affine (least squares) or rigid (:func:`region_rigid_fit`)
   fit per region and pose, region = each vertex's dominant dense handle;
   from it, a warm-up of steps 2-3 on a random subset of the vertices;
2. weights: :func:`sparse_weights` (supports by the error each candidate
   handle removes: greedy at the start; every ``swap_every`` iterations an
   add-drop swap, and at every :data:`GREEDY_EVERY`-th of those a greedy
   selection anew (on every vertex, the re-choices without it make the best
   one-for-one exchange instead of the swap, :data:`EXCHANGE`), the previous
   support kept where nothing does better; the weights on the fixed supports
   in between);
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
from .rigid_handles import nearest_rotations, region_rigid_fit, rigid_handles
from .sparse_weights import handle_gram, solve_fixed_support, sparse_weights

#: support re-choice (an add-drop swap; greedy anew at every GREEDY_EVERY-th) every this
#: many iterations (see TUNING.md)
SWAP_EVERY = 2
#: candidates per support step solved exactly after screening, and add-drop swaps per
#: re-choice (:func:`~hsis_nlp.stages.sparse_weights.sparse_weights`)
N_EXACT, SWAPS = 2, 1
#: greedy selection anew at every this many re-choices (the others only swap)
GREEDY_EVERY = 2
#: on every vertex (not in the warm-up), a re-choice without a greedy selection makes the
#: best one-for-one exchange (:func:`~hsis_nlp.stages.sparse_weights.exchange_supports`)
#: instead of an add-drop swap (see TUNING.md)
EXCHANGE = True
#: smallest vertex subset of a warm-up
MIN_WARMUP_VERTICES = 500
#: Procrustes passes over the rigid handles per iteration (each pass costs O(H^2 P), after
#: one product over the vertices: see TUNING.md)
RIGID_SWEEPS = 2
#: extrapolation step along an iteration's handle change: start, growth on success, largest
ALPHA_START, ALPHA_GROW, ALPHA_MAX = 2.0, 1.5, 8.0


class ShippableRig(NamedTuple):
    """Result of :func:`shippable_rig`.

    Attributes
    ----------
    handles : (12P, H) float array
    weights : (N, H) float array
        At most K non-zeros per row, rows on the simplex.
    support : (N, K) int array
    history : list of float
        Energy after the first weight solve on every vertex and after every
        iteration on every vertex (non-increasing).
    """

    handles: np.ndarray
    weights: np.ndarray
    support: np.ndarray
    history: list


def shippable_rig(vb, Y, handles, weights, max_influences, rigid=False, tol=1e-4,
                  max_iter=100, max_time=None, swap_every=SWAP_EVERY, warmup_iter=0,
                  warmup_fraction=0.25, seed=0, progress=None, should_stop=None):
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
    warmup_iter : int
        Iterations on a random ``warmup_fraction`` of the vertices first
        (not counted in ``max_iter``; skipped when that subset would have
        fewer than :data:`MIN_WARMUP_VERTICES`); the iterations on every
        vertex then start from their handles (with supports chosen anew).
    warmup_fraction : float
    seed : int
        Seed of the warm-up's random vertex subset. The alternation ends in
        one of several local minima, and which one depends on the subset
        (``benchmarks/shippable_settings.py --seeds`` shows the spread).
    progress : callable, optional
        ``progress(iteration, energy)`` (iterations on every vertex).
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
        # affine fit per region (one-hot weights): a better start than the dense handles,
        # which the K-sparse weights cannot blend as the dense weights did
        onehot = np.zeros_like(weights)
        onehot[np.arange(N), np.argmax(weights, axis=1)] = 1.0
        X = handles_given_coefficients(onehot, vb, Y)
    n_sub = int(round(warmup_fraction * N))
    if warmup_iter and MIN_WARMUP_VERTICES <= n_sub < N:
        sub = np.sort(np.random.default_rng(seed).choice(N, n_sub, replace=False))
        # the warm-up iterations on a random subset of the vertices: the handles they find
        # start the iterations on every vertex
        X, _, _ = _alternate(vb[sub], Y[sub], X, K, rigid, warmup_iter, 0.0, swap_every,
                             None if max_time is None else max_time - (time.perf_counter() - t0),
                             None, should_stop)
    X, sw, hist = _alternate(vb, Y, X, K, rigid, max_iter, tol, swap_every,
                             None if max_time is None else max_time - (time.perf_counter() - t0),
                             progress, should_stop, exchange=EXCHANGE)
    return ShippableRig(X, sw.weights, sw.support, hist)


def _extrapolated(X, Xn, alpha, rigid):
    """``X + alpha (Xn - X)``; for rigid handles each 3x3 part back on the rotations."""
    Xe = X + alpha * (Xn - X)
    if not rigid:
        return Xe
    R3, H = Xe.shape[0] // 4, Xe.shape[1]
    T = Xe.reshape(R3 // 3, 3, 4, H).transpose(0, 3, 1, 2)  # (P, H, 3, 4)
    # the rotation nearest to M maximises tr(R M^T): nearest_rotations of C = M^T
    T[..., :3] = nearest_rotations(np.swapaxes(T[..., :3], -1, -2))
    return np.ascontiguousarray(T.transpose(0, 2, 3, 1)).reshape(-1, H)


def _alternate(vb, Y, X, K, rigid, max_iter, tol, swap_every, max_time, progress, should_stop,
               exchange=False):
    """The alternation of :func:`shippable_rig` from handles ``X``: (X, SparseWeights, history).

    Each iteration: the handles for the current weights (rigid: ``RIGID_SWEEPS``
    Procrustes passes), then the weights (every ``swap_every``-th iteration
    the supports re-chosen: greedy anew and one swap, or, with ``exchange``
    and no greedy selection, one exchange; each vertex keeps the best of
    those and its current support), then an extrapolated point
    ``X + alpha (X_new - X)`` with its weights on the new supports, kept when
    it is lower (``alpha`` grows on success, falls back on failure, as the
    alternating flat back-end's).
    """
    t0 = time.perf_counter()
    sw = sparse_weights(*handle_gram(X, vb, Y), K, swaps=SWAPS, n_exact=N_EXACT)
    E = float(sw.energy.sum())
    hist = [E]
    alpha = ALPHA_START
    for it in range(1, int(max_iter) + 1):
        if should_stop is not None and should_stop():
            break
        if rigid:
            Xn, _ = rigid_handles(vb, Y, sw.weights, X, sweeps=RIGID_SWEEPS, energy=False)
        else:
            Xn = handles_given_coefficients(sw.weights, vb, Y)
        if (it - 1) % swap_every == 0:
            greedy = ((it - 1) // swap_every) % GREEDY_EVERY == 0
            swn = sparse_weights(*handle_gram(Xn, vb, Y), K, current=sw, greedy=greedy,
                                  swaps=SWAPS, n_exact=N_EXACT,
                                  exchange=exchange and not greedy)
        else:
            swn = solve_fixed_support(Xn, vb, Y, sw)
        En = float(swn.energy.sum())
        Xe = _extrapolated(X, Xn, alpha, rigid)
        swe = solve_fixed_support(Xe, vb, Y, swn)
        Ee = float(swe.energy.sum())
        if Ee < En:
            Xn, swn, En = Xe, swe, Ee
            alpha = min(alpha * ALPHA_GROW, ALPHA_MAX)
        else:
            alpha = ALPHA_START
        if not En <= E:  # rounding at convergence: keep the better point
            break
        dec = (E - En) / max(E, 1e-300)
        X, sw, E = Xn, swn, En
        hist.append(E)
        if progress:
            progress(it, E)
        if dec < tol or (max_time is not None and time.perf_counter() - t0 > max_time):
            break
    return X, sw, hist
