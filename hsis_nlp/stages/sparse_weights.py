"""K-sparse weights: at most K non-zero weights per vertex, for fixed handles.

For handles ``X`` fixed, vertex ``i`` gets

.. math:: w_i = \\arg\\min_{w \\ge 0,\\ 1^T w = 1,\\ \\mathrm{supp}(w) \\subseteq S_i}
          \\| V_i X w - y_i \\|^2, \\qquad |S_i| = K,

written on the normal equations ``Q_i = G_i^T G_i``, ``q_i = G_i^T y_i``,
``c_i = ||y_i||^2`` (``G_i = V_i X``): the error of ``w`` is
``e_i(w) = w^T Q_i w - 2 q_i^T w + c_i``.

:func:`sparse_weights` chooses the supports ``S_i`` and solves the weights:

- greedy forward selection by the error each candidate handle removes: start
  from the best single handle, then add, one at a time, the handle whose
  K'-support QP (solved exactly) has the least error;
- swap moves: exchange one member of the support for a non-member when the
  QP on the new support has less error;
- the current support (re-solved for the new handles) is always a candidate,
  so that alternating with a handle update never increases the error.

Every QP is solved for all vertices (and all candidate supports) at once by
the batched active-set solver of Stage 4 (:func:`solve_weights_gram`).
:func:`sparse_weights_problem` writes the QP on a fixed support as one
block-sparse CasADi NLP for the generic back-ends (stage ``"sparse_weights"``).
"""

from typing import NamedTuple

import casadi as ca
import numpy as np
import scipy.sparse as sp

from ..bilinear import lbs_grams, vertex_matrices
from ..errors import ProblemError
from ..problem import Block, Problem
from .per_vertex import homogeneous, stacked_positions
from .weights import solve_weights_gram


class SparseWeights(NamedTuple):
    """Weights with at most K non-zeros per vertex.

    Attributes
    ----------
    weights : (N, H) float array
        On the simplex, zero outside each vertex's support.
    support : (N, K) int array
        Handle indices of each vertex's support (distinct; a member may
        carry weight 0).
    energy : (N,) float array
        ``e_i(w_i)``, the squared error of each vertex.
    """

    weights: np.ndarray
    support: np.ndarray
    energy: np.ndarray


def gram(G, Y):
    """Normal equations of the per-vertex weight problems.

    Parameters
    ----------
    G : (N, 3P, H) float array
        ``V_i X``.
    Y : (N, 3P) float array

    Returns
    -------
    Q : (N, H, H) float array
    q : (N, H) float array
    c : (N,) float array
    """
    Q = np.einsum("nrh,nrk->nhk", G, G, optimize=True)
    q = np.einsum("nrh,nr->nh", G, Y, optimize=True)
    c = np.einsum("nr,nr->n", Y, Y)
    return Q, q, c


def handle_gram(handles, vb, Y):
    """:func:`gram` of ``G_i = V_i X`` without forming ``G_i`` (:func:`~hsis_nlp.bilinear.lbs_grams`).

    Parameters
    ----------
    handles : (12P, H) float array
    vb : (N, 4) float array
    Y : (N, 3P) float array

    Returns
    -------
    Q, q, c
        As :func:`gram`.
    """
    return lbs_grams(handles, vb, Y)


def support_gram(handles, vb, Y, support):
    """:func:`gram` restricted to each vertex's support.

    Parameters
    ----------
    handles : (12P, H) float array
    vb : (N, 4) float array
    Y : (N, 3P) float array
    support : (N, K) int array

    Returns
    -------
    Qs : (N, K, K) float array
    qs : (N, K) float array
    c : (N,) float array
    """
    Q, q, c = lbs_grams(handles, vb, Y)
    S = np.asarray(support, dtype=np.intp)
    return (Q[np.arange(len(S))[:, None, None], S[:, :, None], S[:, None, :]],
            np.take_along_axis(q, S, axis=1), c)


def solve_fixed_support(handles, vb, Y, current):
    """The weight QP on ``current.support`` for new handles (no support change).

    Parameters
    ----------
    handles : (12P, H) float array
    vb : (N, 4) float array
    Y : (N, 3P) float array
    current : SparseWeights
        Supports and warm-start weights.

    Returns
    -------
    SparseWeights
    """
    S = current.support
    N, K = S.shape
    H = handles.shape[1]
    Qs, qs, c = support_gram(handles, vb, Y, S)
    if K == 1:
        u = np.ones((N, 1))
    else:
        u, _, _ = solve_weights_gram(Qs, qs, w0=np.take_along_axis(current.weights, S, axis=1))
    return SparseWeights(support_weights(S, u, H), S, _energy(Qs, qs, c, u))


def _energy(Qs, qs, c, ws):
    """``w^T Q w - 2 q^T w + c`` over any leading batch shape."""
    return np.einsum("...h,...hk,...k->...", ws, Qs, ws) - 2 * np.einsum("...h,...h->...", qs, ws) + c


def _solve_batch(Q, q, c, S, w0=None):
    """QP on supports ``S`` (B..., k) of vertices' Gram data broadcast over the batch.

    ``Q`` (N, H, H), ``q`` (N, H), ``c`` (N,); ``S`` (N, M, k) int.
    Returns weights on the support (N, M, k) and energies (N, M).
    """
    N, M, k = S.shape
    n_idx = np.arange(N)[:, None, None, None]
    Qs = Q[n_idx, S[..., :, None], S[..., None, :]]  # (N, M, k, k)
    qs = q[np.arange(N)[:, None, None], S]  # (N, M, k)
    if k == 1:
        ws = np.ones((N, M, 1))
    else:
        w0f = None if w0 is None else w0.reshape(N * M, k)
        ws, _, _ = solve_weights_gram(Qs.reshape(N * M, k, k), qs.reshape(N * M, k), w0=w0f)
        ws = ws.reshape(N, M, k)
    return ws, _energy(Qs, qs, c[:, None], ws)


def solve_on_support(Q, q, c, support, w0=None):
    """The weight QP of every vertex on its given support.

    Parameters
    ----------
    Q : (N, H, H) float array
    q : (N, H) float array
    c : (N,) float array
    support : (N, K) int array
        Distinct handle indices per vertex.
    w0 : (N, H) float array, optional
        Warm start (its values on the support).

    Returns
    -------
    SparseWeights
    """
    N, H = q.shape
    support = np.asarray(support, dtype=np.intp)
    ws0 = None if w0 is None else np.take_along_axis(w0, support, axis=1)[:, None, :]
    ws, e = _solve_batch(Q, q, c, support[:, None, :], ws0)
    w = np.zeros((N, H))
    np.put_along_axis(w, support, ws[:, 0], axis=1)
    return SparseWeights(w, support, e[:, 0])


def _complement(S, H):
    """Per row, the handles not in ``S`` (N, k): (N, H - k) int array."""
    N = S.shape[0]
    mask = np.ones((N, H), bool)
    np.put_along_axis(mask, S, False, axis=1)
    return np.nonzero(mask)[1].reshape(N, -1)


def removal_scores(Q, q, w):
    """Error each handle would remove from each vertex by a line search towards it.

    Moving weight from ``w`` towards handle ``j``, ``w + t (e_j - w)``, ``t`` in
    [0, 1], changes the error by ``2 t b_j + t^2 a_j`` with
    ``b_j = (Q w - q)^T (e_j - w)`` and ``a_j = (e_j - w)^T Q (e_j - w)``;
    the best step removes ``b_j^2 / a_j`` (``t = -b_j / a_j`` when that is
    at most 1, else ``-2 b_j - a_j``), or nothing when ``b_j >= 0``. It is a
    lower bound on what adding ``j`` to the support and re-solving removes.

    Parameters
    ----------
    Q : (N, H, H) float array
    q : (N, H) float array
    w : (N, H) float array
        Current weights (on the simplex).

    Returns
    -------
    (N, H) float array
        Non-negative.
    """
    Qw = np.einsum("nhk,nk->nh", Q, w)
    wQw = np.einsum("nh,nh->n", w, Qw)
    grad = Qw - q
    b = grad - np.einsum("nh,nh->n", grad, w)[:, None]
    a = np.einsum("nhh->nh", Q) - 2 * Qw + wQw[:, None]
    a = np.maximum(a, 1e-300)
    t = np.clip(-b / a, 0.0, 1.0)
    return np.maximum(-(2 * t * b + t * t * a), 0.0)


def _add_best(Q, q, c, S, ws, n_exact):
    """Add to each support the best of its ``n_exact`` best-scored non-members (exact QPs)."""
    N, H = q.shape
    k = S.shape[1] + 1
    w = np.zeros((N, H))
    np.put_along_axis(w, S, ws, axis=1)
    score = removal_scores(Q, q, w)
    np.put_along_axis(score, S, -np.inf, axis=1)
    M = min(int(n_exact), H - k + 1)
    cand = np.argpartition(-score, M - 1, axis=1)[:, :M] if M < H - k + 1 else _complement(S, H)
    M = cand.shape[1]
    Sk = np.concatenate([np.broadcast_to(S[:, None, :], (N, M, k - 1)), cand[..., None]], axis=2)
    w0 = np.concatenate([np.broadcast_to(ws[:, None, :], (N, M, k - 1)),
                         np.zeros((N, M, 1))], axis=2)
    wk, ek = _solve_batch(Q, q, c, Sk, w0)
    best = np.argmin(ek, axis=1)
    rows = np.arange(N)
    return Sk[rows, best], wk[rows, best], ek[rows, best]


def greedy_supports(Q, q, c, K, n_exact=2):
    """Forward selection: add, one at a time, the handle whose QP removes most error.

    The candidates of each step are screened by :func:`removal_scores`; the
    ``n_exact`` best of them are solved exactly and the best QP is kept
    (``n_exact >= H``: every non-member is solved).

    Parameters
    ----------
    Q : (N, H, H) float array
    q : (N, H) float array
    c : (N,) float array
    K : int
        Support size (at most H).
    n_exact : int

    Returns
    -------
    SparseWeights
    """
    N, H = q.shape
    K = min(int(K), H)
    # best single handle: e_i(e_j) = Q_jj - 2 q_j + c
    e1 = np.einsum("nhh->nh", Q) - 2 * q + c[:, None]
    S = np.argmin(e1, axis=1)[:, None]
    ws = np.ones((N, 1))
    for _ in range(2, K + 1):
        S, ws, _ = _add_best(Q, q, c, S, ws, n_exact)
    w = np.zeros((N, H))
    np.put_along_axis(w, S, ws, axis=1)
    return SparseWeights(w, S, _energy(Q, q, c, w))


def swap_supports(Q, q, c, current, n_exact=2):
    """One add-drop move per vertex: add the best non-member, drop the weakest member.

    The support of K + 1 handles (:func:`_add_best`) is solved, the member
    with the least weight is dropped and the K-support QP re-solved; a vertex
    takes the new support only if its error is lower.

    Parameters
    ----------
    Q : (N, H, H) float array
    q : (N, H) float array
    c : (N,) float array
    current : SparseWeights
    n_exact : int

    Returns
    -------
    SparseWeights
        Error per vertex no larger than ``current``'s.
    """
    N, H = q.shape
    S = current.support
    K = S.shape[1]
    if K >= H:
        return current
    ws = np.take_along_axis(current.weights, S, axis=1)
    S1, w1, _ = _add_best(Q, q, c, S, ws, n_exact)
    drop = np.argmin(w1, axis=1)
    keep = np.ones(S1.shape, bool)
    keep[np.arange(N), drop] = False
    S2 = S1[keep].reshape(N, K)
    w2 = w1[keep].reshape(N, K)
    w2 = np.where(w2.sum(axis=1, keepdims=True) > 0, w2, 1.0 / K)
    cand = solve_on_support(Q, q, c, S2, w0=support_weights(S2, w2, H))
    return _best_of(current, cand)


def drop_one(Q, q, c, current):
    """Shrink every support by one handle: the member whose removal costs least error.

    Every removal is solved exactly (``k`` QPs of ``k - 1`` handles per vertex).

    Parameters
    ----------
    Q : (N, H, H) float array
    q : (N, H) float array
    c : (N,) float array
    current : SparseWeights
        Supports of ``k >= 2`` handles.

    Returns
    -------
    SparseWeights
        Supports of ``k - 1`` handles.
    """
    N, H = q.shape
    S = current.support
    k = S.shape[1]
    if k < 2:
        raise ProblemError("sparse weights: cannot shrink a support of one handle")
    keep = ~np.eye(k, dtype=bool)  # row a: every member but a
    Sc = np.broadcast_to(S[:, None, :], (N, k, k))[:, keep].reshape(N, k, k - 1)
    ws = np.take_along_axis(current.weights, S, axis=1)
    w0 = np.broadcast_to(ws[:, None, :], (N, k, k))[:, keep].reshape(N, k, k - 1)
    w0 = np.where(w0.sum(axis=2, keepdims=True) > 0, w0, 1.0 / (k - 1))
    wc, ec = _solve_batch(Q, q, c, Sc, w0)
    best = np.argmin(ec, axis=1)
    rows = np.arange(N)
    S2, w2 = Sc[rows, best], wc[rows, best]
    return SparseWeights(support_weights(S2, w2, H), S2, ec[rows, best])


def _best_of(a, b):
    """Per vertex, the lower-error of two SparseWeights."""
    take = b.energy < a.energy
    return SparseWeights(np.where(take[:, None], b.weights, a.weights),
                         np.where(take[:, None], b.support, a.support),
                         np.where(take, b.energy, a.energy))


def sparse_weights(Q, q, c, K, current=None, greedy=True, swaps=1, n_exact=2):
    """K-sparse weights for fixed handles: supports chosen by the error they remove.

    Parameters
    ----------
    Q : (N, H, H) float array
    q : (N, H) float array
    c : (N,) float array
        Normal equations (:func:`gram`).
    K : int
        At most this many non-zero weights per vertex.
    current : SparseWeights, optional
        Supports (and warm-start weights) of the previous handles: re-solved
        and kept where no new support does better, so that the error per
        vertex is at most the one of ``current.support`` re-solved.
    greedy : bool
        Also try the greedy forward selection (:func:`greedy_supports`).
    swaps : int
        Rounds of :func:`swap_supports`.
    n_exact : int
        Candidates per step solved exactly after screening by
        :func:`removal_scores`.

    Returns
    -------
    SparseWeights
    """
    N, H = q.shape
    K = int(K)
    if K < 1:
        raise ProblemError(f"sparse weights: K must be at least 1, got {K}")
    K = min(K, H)
    best = None
    if current is not None:
        if current.support.shape != (N, K):
            raise ProblemError(
                f"sparse weights: current support has shape {current.support.shape}, "
                f"expected ({N}, {K})")
        best = solve_on_support(Q, q, c, current.support, w0=current.weights)
    if greedy or best is None:
        g = greedy_supports(Q, q, c, K, n_exact=n_exact)
        best = g if best is None else _best_of(best, g)
    for _ in range(int(swaps)):
        nxt = swap_supports(Q, q, c, best, n_exact=n_exact)
        if nxt is best:
            break
        best = nxt
    return best


def sparse_weights_problem(rest, poses, handles, support, w0=None):
    """The weight QP on fixed supports for all vertices as one block-sparse CasADi NLP.

    .. math:: \\min_{u} \\sum_i \\| V_i X_{S_i} u_i - y_i \\|^2
              \\quad \\text{s.t.} \\quad u_i \\ge 0,\\ 1^T u_i = 1

    Parameters
    ----------
    rest : (N, 3) float array
    poses : (P, N, 3) float array
    handles : (12P, H) float array
        Handle points ``X``.
    support : (N, K) int array
        Each vertex's handle indices (distinct, in ``0..H-1``).
    w0 : (N, K) float array, optional
        Initial weights on the support (default uniform).

    Returns
    -------
    Problem
        stage ``"sparse_weights"``; x = ``vec(U^T)`` (vertex-major, K per
        vertex: ``x[K i + a]`` is the weight of handle ``support[i, a]``);
        ``N`` equalities ``1^T u_i = 1``; bounds ``u >= 0``; objective
        ``sum_i e_i``; metrics give ``e_rms`` and the (N, H) ``weights``.
    """
    rest = np.asarray(rest, float)
    poses = np.asarray(poses, float)
    handles = np.asarray(handles, float)
    if poses.ndim != 3 or rest.ndim != 2 or poses.shape[1:] != rest.shape:
        raise ProblemError(f"sparse_weights: rest (N, 3) and poses (P, N, 3) expected, got "
                           f"{rest.shape} and {poses.shape}")
    P, N, _ = poses.shape
    if handles.ndim != 2 or handles.shape[0] != 12 * P:
        raise ProblemError(
            f"sparse_weights: handles must be (12P, H) = ({12 * P}, H), got {handles.shape}")
    H = handles.shape[1]
    support = np.asarray(support)
    if support.ndim != 2 or support.shape[0] != N or not np.issubdtype(support.dtype, np.integer):
        raise ProblemError(f"sparse_weights: support must be an (N, K) = ({N}, K) int array, "
                           f"got {support.shape} {support.dtype}")
    K = support.shape[1]
    if support.min() < 0 or support.max() >= H or K > H:
        raise ProblemError(f"sparse_weights: support indices must be in 0..{H - 1}, "
                           f"got {support.min()}..{support.max()}")
    if (np.diff(np.sort(support, axis=1), axis=1) == 0).any():
        raise ProblemError("sparse_weights: a vertex's support repeats a handle; give K "
                           "distinct handles per vertex")
    support = support.astype(np.int64)
    vb = homogeneous(rest)
    Y = stacked_positions(poses)
    G = vertex_matrices(handles, vb)
    Gs = np.take_along_axis(G, support[:, None, :], axis=2)  # (N, 3P, K)
    Qs = np.einsum("nrh,nrk->nhk", Gs, Gs)
    qs = np.einsum("nrh,nr->nh", Gs, Y)
    c = float((Y ** 2).sum())
    Qbd = sp.block_diag(list(Qs), format="csc")
    x = ca.MX.sym("u", N * K)
    Qdm = ca.DM(ca.Sparsity(N * K, N * K, Qbd.indptr.tolist(), Qbd.indices.tolist()), Qbd.data)
    f = ca.dot(x, ca.mtimes(Qdm, x)) - 2 * ca.dot(ca.DM(qs.ravel()), x) + c
    S = sp.kron(sp.identity(N), np.ones((1, K)), format="csc")
    Sdm = ca.DM(ca.Sparsity(N, N * K, S.indptr.tolist(), S.indices.tolist()), S.data)
    g = ca.mtimes(Sdm, x)
    w0 = np.full((N, K), 1.0 / K) if w0 is None else np.asarray(w0, float)
    if w0.shape != (N, K):
        raise ProblemError(f"sparse_weights: w0 must be ({N}, {K}), got {w0.shape}")

    def metrics(xv):
        from .closest_flat import _e_rms_normalised

        u = np.asarray(xv).reshape(N, K)
        rec = np.einsum("nrk,nk->nr", Gs, u).reshape(N, P, 3).transpose(1, 0, 2)
        return {"e_rms": _e_rms_normalised(poses, rec)}

    return Problem(
        stage="sparse_weights",
        x=x,
        f=f,
        g=g,
        lbx=np.zeros(N * K),
        ubx=np.full(N * K, np.inf),
        lbg=np.ones(N),
        ubg=np.ones(N),
        x0=w0.ravel(),
        blocks={"weights": Block(0, N * K, (K, N))},
        inputs={"rest": rest, "poses": poses, "handles": handles, "support": support,
                "w0": w0},
        options={},
        metrics=metrics,
        name=f"N={N},H={H},K={K}",
    )


def support_weights(support, u, n_handles):
    """Scatter support weights into a dense (N, H) matrix.

    Parameters
    ----------
    support : (N, K) int array
    u : (N, K) float array
    n_handles : int

    Returns
    -------
    (N, H) float array
    """
    w = np.zeros((support.shape[0], int(n_handles)))
    np.put_along_axis(w, np.asarray(support, np.intp), np.asarray(u, float), axis=1)
    return w
