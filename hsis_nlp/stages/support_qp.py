"""Per-vertex simplex QPs on small supports, and support choice by them, in compiled C.

Vertex ``i`` with normal equations ``Q_i`` (H x H), ``q_i``, ``c_i`` and a
support ``S`` (k handles) has the QP

.. math:: \\min_{u \\ge 0,\\ 1^T u = 1} e_i(u) = u^T Q_{SS} u - 2 q_S^T u + c_i

solved by a primal active-set method: on the free set ``F`` the
equality-constrained minimiser is ``u_F = a - \\nu b`` with ``Q_FF a = q_F``,
``Q_FF b = 1``, ``\\nu = (1^T a - 1) / 1^T b`` (one k x k Cholesky, two
right-hand sides); an infeasible candidate steps to the boundary and fixes
the blocking index, a feasible one releases the index of the most negative
multiplier ``g_j - \\bar g_F`` (``g = Q u - q``) or is optimal. It is the
method of :func:`~hsis_nlp.stages.weights.solve_weights_gram`, one vertex at
a time: the K-sparse loop solves many QPs of k <= ~8 unknowns, where
batched array code is bound by the per-call overhead of numpy.

The drivers loop over vertices (and candidate supports) in compiled code:
:func:`solve_supports` (QPs on given supports), :func:`screening_scores`
(the error a line search towards each handle removes), :func:`greedy`
(forward selection), :func:`swap` (one add-drop move) and :func:`exchange`
(the best one-for-one exchange). They are functions of ``kernels.c``
(:mod:`~hsis_nlp.stages.kernels` builds and loads it); these wrappers check
the arrays' types and layout and allocate the outputs. The active-set
method uses a relative ridge of 1e-13 on the free block and a relative
tolerance of 1e-12 on the multipliers.
"""

import ctypes

import numpy as np

from . import kernels


def _ptr(a):
    """The data pointer of ``a`` (already C-contiguous of the kernel's dtype)."""
    return ctypes.c_void_p(a.ctypes.data)


def _f64(a):
    return np.ascontiguousarray(a, dtype=np.float64)


def _checked(result, what):
    if result < 0:
        raise MemoryError(f"{what}: the kernel could not allocate its work arrays")
    return result


def _in_place(a, dtype, name):
    """``a`` itself, checked to be C-contiguous of ``dtype`` (the kernel writes into it)."""
    if not (isinstance(a, np.ndarray) and a.dtype == dtype and a.flags.c_contiguous
            and a.flags.writeable):
        raise TypeError(f"{name}: expected a writeable C-contiguous {np.dtype(dtype)} array")
    return a


def _inputs(QT, qT, c, what):
    """``QT`` (H, H, N), ``qT`` (H, N) and ``c`` (N,) (or None) as contiguous float64, their
    shapes checked (the kernels take H and N from them and index by them); H, N."""
    QT, qT = _f64(QT), _f64(qT)
    if qT.ndim != 2 or QT.shape != (qT.shape[0], *qT.shape):
        raise ValueError(f"{what}: expected QT (H, H, N) and qT (H, N) (batch-last), got "
                         f"{QT.shape} and {qT.shape}")
    H, N = qT.shape
    if c is not None:
        c = _f64(c)
        if c.shape != (N,):
            raise ValueError(f"{what}: expected c of shape ({N},), got {c.shape}")
    return QT, qT, c, H, N


def _supports(S, shape, H, what, in_place=False):
    """``S`` of ``shape`` (int64, C-contiguous; itself when ``in_place``), every entry a handle."""
    S = _in_place(S, np.int64, "S") if in_place else np.ascontiguousarray(S, dtype=np.int64)
    if S.shape != shape:
        raise ValueError(f"{what}: expected S of shape {shape}, got {S.shape}")
    if S.size and (S.min() < 0 or S.max() >= H):
        raise ValueError(f"{what}: S holds handles outside 0..{H - 1}")
    return S


def _shaped(a, shape, name, what):
    if a.shape != shape:
        raise ValueError(f"{what}: expected {name} of shape {shape}, got {a.shape}")
    return a


def _n_exact(n_exact, what):
    n_exact = int(n_exact)
    if n_exact < 1:
        raise ValueError(f"{what}: n_exact must be at least 1, got {n_exact}")
    return n_exact


def solve_supports(QT, qT, c, S, U):
    """QPs on the supports ``S`` (N, M, k) from ``U`` (N, M, k, overwritten); errors (N, M).

    Parameters
    ----------
    QT : (H, H, N) float array
        ``Q_i`` batch-last.
    qT : (H, N) float array
    c : (N,) float array
    S : (N, M, k) int array
        ``M`` supports of ``k`` distinct handles per vertex.
    U : (N, M, k) float64 array, C-contiguous
        Warm starts (projected onto the simplex); the solutions on return.

    Returns
    -------
    (N, M) float array
        ``e_i`` of each solution.
    """
    QT, qT, c, H, N = _inputs(QT, qT, c, "solve_supports")
    S = np.asarray(S)
    if S.ndim != 3:
        raise ValueError(f"solve_supports: expected S of shape (N, M, k), got {S.shape}")
    S = _supports(S, (N, *S.shape[1:]), H, "solve_supports")
    U = _shaped(_in_place(U, np.float64, "U"), S.shape, "U", "solve_supports")
    _, M, k = S.shape
    E = np.empty((N, M))
    _checked(kernels.load().hsis_solve_supports(
        _ptr(QT), _ptr(qT), _ptr(c), H, N, _ptr(S), _ptr(U), M, k, _ptr(E)),
        "solve_supports")
    return E


def screening_scores(QT, qT, S, U):
    """Error each handle would remove by a line search towards it, per vertex.

    Moving weight from ``w`` towards handle ``j``, ``w + t (e_j - w)``, ``t``
    in [0, 1], changes the error by ``2 t b_j + t^2 a_j`` with
    ``b_j = (Q w - q)^T (e_j - w)`` and ``a_j = (e_j - w)^T Q (e_j - w)``;
    the best step removes ``b_j^2 / a_j`` (``t = -b_j / a_j`` when that is
    at most 1, else ``-2 b_j - a_j``), or nothing when ``b_j >= 0``: a lower
    bound on what adding ``j`` to the support and re-solving removes.

    Parameters
    ----------
    QT : (H, H, N) float array
        ``Q_i`` batch-last.
    qT : (H, N) float array
    S : (N, k) int array
    U : (N, k) float array
        Weights on the supports (on the simplex).

    Returns
    -------
    (N, H) float array
        Non-negative.
    """
    QT, qT, _, H, N = _inputs(QT, qT, None, "screening_scores")
    S = np.asarray(S)
    if S.ndim != 2:
        raise ValueError(f"screening_scores: expected S of shape (N, k), got {S.shape}")
    S = _supports(S, (N, S.shape[1]), H, "screening_scores")
    U = _shaped(_f64(U), S.shape, "U", "screening_scores")
    out = np.empty((N, H))
    _checked(kernels.load().hsis_screening_scores(
        _ptr(QT), _ptr(qT), H, N, _ptr(S), _ptr(U), S.shape[1], _ptr(out)), "screening_scores")
    return out


def greedy(QT, qT, c, K, n_exact):
    """Forward selection: from the best single handle, add the one whose QP removes most.

    The candidates of each step are screened by :func:`screening_scores`;
    the ``n_exact`` best are solved exactly (``n_exact >= H``: every
    non-member).

    Parameters
    ----------
    QT : (H, H, N) float array
        ``Q_i`` batch-last.
    qT : (H, N) float array
    c : (N,) float array
    K : int
        Support size (1 <= K <= H).
    n_exact : int

    Returns
    -------
    S : (N, K) int array
    U : (N, K) float array
    E : (N,) float array
    """
    QT, qT, c, H, N = _inputs(QT, qT, c, "greedy")
    K = int(K)
    if not 1 <= K <= H:
        raise ValueError(f"greedy: K must be in 1..{H}, got {K}")
    n_exact = _n_exact(n_exact, "greedy")
    S = np.empty((N, K), np.int64)
    U = np.empty((N, K))
    E = np.empty(N)
    _checked(kernels.load().hsis_greedy(_ptr(QT), _ptr(qT), _ptr(c), H, N, K, n_exact,
                                        _ptr(S), _ptr(U), _ptr(E)), "greedy")
    return S, U, E


def _move(name, QT, qT, c, S, U, E, n_exact):
    what = name[5:]
    QT, qT, c, H, N = _inputs(QT, qT, c, what)
    S = np.asarray(S)
    if S.ndim != 2:
        raise ValueError(f"{what}: expected S of shape (N, K), got {S.shape}")
    S = _supports(S, (N, S.shape[1]), H, what, in_place=True)
    U = _shaped(_in_place(U, np.float64, "U"), S.shape, "U", what)
    E = _shaped(_in_place(E, np.float64, "E"), (N,), "E", what)
    n_exact = _n_exact(n_exact, what)
    return int(_checked(getattr(kernels.load(), name)(
        _ptr(QT), _ptr(qT), _ptr(c), H, N, S.shape[1], n_exact, _ptr(S), _ptr(U),
        _ptr(E)), what))


def swap(QT, qT, c, S, U, E, n_exact):
    """One add-drop move per vertex, kept where it lowers the error (in place).

    The best non-member is added (as in :func:`greedy`), the member with the
    least weight dropped and the K-support QP re-solved.

    Parameters
    ----------
    QT : (H, H, N) float array
        ``Q_i`` batch-last.
    qT : (H, N) float array
    c : (N,) float array
    S : (N, K) int64 array, C-contiguous
    U : (N, K) float64 array, C-contiguous
    E : (N,) float64 array
        Errors of ``U``; all three updated where the move helps.
    n_exact : int

    Returns
    -------
    int
        How many vertices changed support.
    """
    return _move("hsis_swap", QT, qT, c, S, U, E, n_exact)


def exchange(QT, qT, c, S, U, E, n_exact):
    """The best one-for-one exchange per vertex, kept where it lowers the error (in place).

    For each member ``r``: the QP on the support without it, then the
    ``n_exact`` non-members that :func:`screening_scores` ranks best from that
    solution added back (``r`` itself excluded) and solved exactly:
    ``K (1 + n_exact)`` QPs per vertex. Unlike :func:`swap`, the member that
    leaves is not fixed in advance (the least-weight one) but chosen by the
    error of the exchange.

    Parameters
    ----------
    QT : (H, H, N) float array
        ``Q_i`` batch-last.
    qT : (H, N) float array
    c : (N,) float array
    S : (N, K) int64 array, C-contiguous
    U : (N, K) float64 array, C-contiguous
    E : (N,) float64 array
        Errors of ``U``; all three updated where an exchange helps.
    n_exact : int

    Returns
    -------
    int
        How many vertices changed support.
    """
    return _move("hsis_exchange", QT, qT, c, S, U, E, n_exact)
