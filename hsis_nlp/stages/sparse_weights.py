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

Every QP, and the choice of supports per vertex, runs in the compiled
kernels of :mod:`~hsis_nlp.stages.support_qp` (an active-set method per
vertex, the one of Stage 4's batched solver).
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
from . import support_qp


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


def handle_gram(handles, vb, Y):
    """Normal equations of the per-vertex weight problems (:func:`~hsis_nlp.bilinear.lbs_grams`).

    ``Q_i = G_i^T G_i``, ``q_i = G_i^T y_i``, ``c_i = ||y_i||^2`` for
    ``G_i = V_i X``, without forming ``G_i``.

    Parameters
    ----------
    handles : (12P, H) float array
    vb : (N, 4) float array
    Y : (N, 3P) float array

    Returns
    -------
    Q : (N, H, H) float array
    q : (N, H) float array
    c : (N,) float array
    """
    return lbs_grams(handles, vb, Y)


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
    return solve_on_support(*lbs_grams(handles, vb, Y), current.support, w0=current.weights)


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
        Warm start (its values on the support; default uniform).

    Returns
    -------
    SparseWeights
    """
    N, H = q.shape
    S = np.ascontiguousarray(support, dtype=np.int64)
    K = S.shape[1]
    U = (np.full((N, K), 1.0 / K) if w0 is None
         else np.take_along_axis(np.asarray(w0, float), S, axis=1))
    U = np.ascontiguousarray(U)[:, None, :]
    E = support_qp.solve_supports(*_kernel_inputs(Q, q, c), S[:, None, :], U)
    return SparseWeights(support_weights(S, U[:, 0], H), S, E[:, 0])


def _kernel_inputs(Q, q, c):
    """``Q``, ``q``, ``c`` as the compiled kernels take them: batch-last, contiguous.

    No copy for the views :func:`~hsis_nlp.bilinear.lbs_grams` returns.
    """
    return (np.ascontiguousarray(np.moveaxis(np.asarray(Q, dtype=float), 0, -1)),
            np.ascontiguousarray(np.asarray(q, dtype=float).T),
            np.ascontiguousarray(c, dtype=float))


def removal_scores(Q, q, w):
    """Error each handle would remove from each vertex by a line search towards it.

    :func:`~hsis_nlp.stages.support_qp.screening_scores` of dense weights:
    moving weight from ``w`` towards handle ``j``, ``w + t (e_j - w)``, ``t``
    in [0, 1], removes at best ``b_j^2 / a_j`` (``b_j = (Q w - q)^T (e_j -
    w)``, ``a_j = (e_j - w)^T Q (e_j - w)``), a lower bound on what adding
    ``j`` to the support and re-solving removes.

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
    N, H = q.shape
    Q, q, _ = _kernel_inputs(Q, q, np.zeros(N))
    S = np.ascontiguousarray(np.broadcast_to(np.arange(H, dtype=np.int64), (N, H)))
    return support_qp.screening_scores(Q, q, S, np.ascontiguousarray(w, dtype=float))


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
    S, U, E = support_qp.greedy(*_kernel_inputs(Q, q, c), K, int(n_exact))
    return SparseWeights(support_weights(S, U, H), S, E)


def swap_supports(Q, q, c, current, n_exact=2):
    """One add-drop move per vertex: add the best non-member, drop the weakest member.

    The support of K + 1 handles is solved (the best of the ``n_exact``
    best-screened non-members), the member with the least weight is
    dropped and the K-support QP re-solved; a vertex takes the new support
    only if its error is lower.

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
    if current.support.shape[1] >= q.shape[1]:
        return current
    return _moved(support_qp.swap, Q, q, c, current, n_exact)


def exchange_supports(Q, q, c, current, n_exact=1):
    """The best one-for-one exchange per vertex (:func:`~hsis_nlp.stages.support_qp.exchange`).

    Every member is tried as the one to leave; the ``n_exact`` best-screened
    non-members are solved exactly in its place.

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
    if not 2 <= current.support.shape[1] < q.shape[1]:
        return current
    return _moved(support_qp.exchange, Q, q, c, current, n_exact)


def _moved(kernel, Q, q, c, current, n_exact):
    """``current`` after a support move ``kernel`` of :mod:`~hsis_nlp.stages.support_qp`
    (:func:`~hsis_nlp.stages.support_qp.swap` or ``exchange``: in place, per vertex,
    kept where it lowers the error)."""
    H = q.shape[1]
    S = np.array(current.support, dtype=np.int64)
    U = np.ascontiguousarray(np.take_along_axis(current.weights, S, axis=1), dtype=float)
    E = np.array(current.energy, dtype=float)
    kernel(*_kernel_inputs(Q, q, c), S, U, E, int(n_exact))
    return SparseWeights(support_weights(S, U, H), S, E)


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
    Sc = np.ascontiguousarray(
        np.broadcast_to(S[:, None, :], (N, k, k))[:, keep].reshape(N, k, k - 1), dtype=np.int64)
    ws = np.take_along_axis(current.weights, S, axis=1)
    U = np.broadcast_to(ws[:, None, :], (N, k, k))[:, keep].reshape(N, k, k - 1)
    U = np.ascontiguousarray(np.where(U.sum(axis=2, keepdims=True) > 0, U, 1.0 / (k - 1)))
    E = support_qp.solve_supports(*_kernel_inputs(Q, q, c), Sc, U)
    best = np.argmin(E, axis=1)
    rows = np.arange(N)
    S2, w2 = Sc[rows, best], U[rows, best]
    return SparseWeights(support_weights(S2, w2, H), S2, E[rows, best])


def _best_of(a, b):
    """Per vertex, the lower-error of two SparseWeights."""
    take = b.energy < a.energy
    return SparseWeights(np.where(take[:, None], b.weights, a.weights),
                         np.where(take[:, None], b.support, a.support),
                         np.where(take, b.energy, a.energy))


def sparse_weights(Q, q, c, K, current=None, greedy=True, swaps=1, n_exact=2, exchange=False):
    """K-sparse weights for fixed handles: supports chosen by the error they remove.

    Parameters
    ----------
    Q : (N, H, H) float array
    q : (N, H) float array
    c : (N,) float array
        Normal equations (:func:`handle_gram`).
    K : int
        At most this many non-zero weights per vertex.
    current : SparseWeights, optional
        Supports (and warm-start weights) of the previous handles: re-solved
        and kept where no new support does better, so that the error per
        vertex is at most the one of ``current.support`` re-solved.
    greedy : bool
        Also try the greedy forward selection (:func:`greedy_supports`).
    swaps : int
        Rounds of :func:`swap_supports` (of :func:`exchange_supports` with
        ``exchange``).
    n_exact : int
        Candidates per step solved exactly after screening by
        :func:`removal_scores` (one per exchange with ``exchange``).
    exchange : bool
        Exchanges instead of add-drop swaps.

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
        nxt = (exchange_supports(Q, q, c, best, n_exact=1) if exchange
               else swap_supports(Q, q, c, best, n_exact=n_exact))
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
