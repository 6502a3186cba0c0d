"""Per-vertex simplex QPs on small supports, and support choice by them, compiled by numba.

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
(the best one-for-one exchange). numba caches the
compiled code beside this file (or in ``NUMBA_CACHE_DIR``).
"""

import numpy as np
import numba
from numba import njit, prange

#: relative ridge on the free block (as Stage 4's batched solver)
RIDGE = 1e-13
#: relative tolerance on the KKT multipliers
TOL = 1e-12
# numba's own thread pool: always available, no TBB or OpenMP library needed (a TBB too old
# for numba would otherwise print a warning on every run); the kernels never nest
numba.config.THREADING_LAYER = "workqueue"

#: the vertex loops run in this many chunks over numba's threads (each chunk with its own
#: work arrays)
CHUNKS = 64


@njit(cache=True)
def _project(u, k):
    """``u[:k]`` onto the probability simplex, in place (skipped when already on it)."""
    s = 0.0
    ok = True
    for j in range(k):
        if u[j] < 0.0:
            ok = False
        s += u[j]
    if ok and abs(s - 1.0) <= 1e-12:
        return
    srt = u[:k].copy()
    for a in range(1, k):  # insertion sort, descending (k is small)
        v = srt[a]
        b = a - 1
        while b >= 0 and srt[b] < v:
            srt[b + 1] = srt[b]
            b -= 1
        srt[b + 1] = v
    css = 0.0
    theta = 0.0
    for j in range(k):
        css += srt[j]
        t = (css - 1.0) / (j + 1)
        if srt[j] - t > 0.0:
            theta = t
    for j in range(k):
        u[j] = max(u[j] - theta, 0.0)


@njit(cache=True)
def _qp(Q, q, c, S, k, u, A, B, free):
    """Active-set QP of one vertex on ``S[:k]`` from ``u[:k]`` (overwritten); its error.

    ``A`` (k, k), ``B`` (2, k) and ``free`` (k,) are work arrays.
    """
    scale = 0.0
    for r in range(k):
        scale += Q[S[r], S[r]]
    scale = max(scale / k, 1e-300)
    if k == 1:
        u[0] = 1.0
    else:
        _project(u, k)
        for r in range(k):
            free[r] = u[r] > 0.0
        for _ in range(4 * k + 10):
            for r in range(k):
                for s in range(r + 1):
                    A[r, s] = Q[S[r], S[s]] if free[r] and free[s] else 0.0
                A[r, r] += RIDGE * scale if free[r] else 1.0
                B[0, r] = q[S[r]] if free[r] else 0.0
                B[1, r] = 1.0 if free[r] else 0.0
            for j in range(k):  # Cholesky, lower triangle
                d = A[j, j]
                for m in range(j):
                    d -= A[j, m] * A[j, m]
                d = np.sqrt(max(d, 1e-300))
                A[j, j] = d
                for r in range(j + 1, k):
                    v = A[r, j]
                    for m in range(j):
                        v -= A[r, m] * A[j, m]
                    A[r, j] = v / d
            for t in range(2):
                for j in range(k):  # L y = b
                    v = B[t, j]
                    for m in range(j):
                        v -= A[j, m] * B[t, m]
                    B[t, j] = v / A[j, j]
                for j in range(k - 1, -1, -1):  # L^T x = y
                    v = B[t, j]
                    for m in range(j + 1, k):
                        v -= A[m, j] * B[t, m]
                    B[t, j] = v / A[j, j]
            sa = 0.0
            sb = 0.0
            for r in range(k):
                sa += B[0, r]
                sb += B[1, r]
            nu = (sa - 1.0) / sb
            jb = -1
            ratio = np.inf
            for r in range(k):
                B[0, r] = B[0, r] - nu * B[1, r] if free[r] else 0.0  # the candidate
                if free[r] and B[0, r] < 0.0:
                    rr = u[r] / (u[r] - B[0, r])
                    if rr < ratio:
                        ratio, jb = rr, r
            if jb >= 0:
                # infeasible: step to the boundary, fix the blocking index
                alpha = min(max(ratio, 0.0), 1.0)
                tot = 0.0
                for r in range(k):
                    v = u[r] + alpha * (B[0, r] - u[r])
                    v = 0.0 if r == jb else max(v, 0.0)
                    u[r] = v
                    free[r] = free[r] and v > 0.0
                    tot += v
                for r in range(k):
                    u[r] /= tot
                continue
            nf = 0
            gf = 0.0
            for r in range(k):
                u[r] = B[0, r]
                if free[r]:
                    g = -q[S[r]]
                    for s in range(k):
                        g += Q[S[r], S[s]] * B[0, s]
                    gf += g
                    nf += 1
            gf /= nf
            jr = -1
            lam_min = -TOL * scale
            for r in range(k):
                if not free[r]:
                    g = -q[S[r]]
                    for s in range(k):
                        g += Q[S[r], S[s]] * u[s]
                    if g - gf < lam_min:
                        lam_min, jr = g - gf, r
            if jr < 0:
                break
            free[jr] = True
        for r in range(k):
            u[r] = max(u[r], 0.0)
    e = c
    for r in range(k):
        qu = 0.0
        for s in range(k):
            qu += Q[S[r], S[s]] * u[s]
        e += u[r] * (qu - 2.0 * q[S[r]])
    return e


@njit(cache=True, parallel=True)
def solve_supports(QT, qT, c, S, U):
    """QPs on the supports ``S`` (N, M, k) from ``U`` (N, M, k, overwritten); errors (N, M).

    Parameters
    ----------
    QT : (H, H, N) float array
        ``Q_i`` batch-last (contiguous).
    qT : (H, N) float array
    c : (N,) float array
    S : (N, M, k) int array
        ``M`` supports of ``k`` distinct handles per vertex.
    U : (N, M, k) float array
        Warm starts (projected onto the simplex); the solutions on return.

    Returns
    -------
    (N, M) float array
        ``e_i`` of each solution.
    """
    N, M, k = S.shape
    E = np.empty((N, M))
    nb = min(N, CHUNKS)
    for b in prange(nb):
        A = np.empty((k, k))
        B = np.empty((2, k))
        free = np.empty(k, np.bool_)
        for i in range(b * N // nb, (b + 1) * N // nb):
            for m in range(M):
                E[i, m] = _qp(QT[:, :, i], qT[:, i], c[i], S[i, m], k, U[i, m], A, B, free)
    return E


@njit(cache=True)
def _scores(Q, q, S, u, k, out):
    """:func:`screening_scores` of one vertex with weights ``u[:k]`` on ``S[:k]``."""
    H = q.shape[0]
    wQw = 0.0
    Qw = np.zeros(H)
    for h in range(H):
        for r in range(k):
            Qw[h] += Q[h, S[r]] * u[r]
    for r in range(k):
        wQw += u[r] * Qw[S[r]]
    gw = 0.0
    for r in range(k):
        gw += (Qw[S[r]] - q[S[r]]) * u[r]
    for h in range(H):
        b = Qw[h] - q[h] - gw
        a = max(Q[h, h] - 2.0 * Qw[h] + wQw, 1e-300)
        t = min(max(-b / a, 0.0), 1.0)
        out[h] = max(-(2.0 * t * b + t * t * a), 0.0)


@njit(cache=True)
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
        ``Q_i`` batch-last (contiguous).
    qT : (H, N) float array
    S : (N, k) int array
    U : (N, k) float array
        Weights on the supports (on the simplex).

    Returns
    -------
    (N, H) float array
        Non-negative.
    """
    H, N = qT.shape
    k = S.shape[1]
    out = np.empty((N, H))
    for i in range(N):
        _scores(QT[:, :, i], qT[:, i], S[i], U[i], k, out[i])
    return out


@njit(cache=True)
def _add_best(Q, q, c, S, u, k, n_exact, score, member, order, Sk, uk, ub, A, B, free,
              exclude=-1):
    """Add to ``S[:k]`` the best of its ``n_exact`` best-scored non-members; new error.

    A handle ``exclude`` (>= 0) is never added.

    On return ``S[:k+1]`` and ``u[:k+1]`` hold the best support and its weights.
    """
    H = q.shape[0]
    _scores(Q, q, S, u, k, score)
    member[:] = False
    for r in range(k):
        member[S[r]] = True
    if exclude >= 0:
        member[exclude] = True
    n = 0
    for h in range(H):
        if not member[h]:
            order[n] = h
            n += 1
    if n_exact < n:
        # the n_exact best scores first (insertion sort, stable: ties keep handle order)
        for a in range(1, n):
            h = order[a]
            b = a - 1
            while b >= 0 and score[order[b]] < score[h]:
                order[b + 1] = order[b]
                b -= 1
            order[b + 1] = h
        n = n_exact
    best = np.inf
    jb = -1
    for a in range(n):
        for r in range(k):
            Sk[r] = S[r]
            uk[r] = u[r]
        Sk[k] = order[a]
        uk[k] = 0.0
        e = _qp(Q, q, c, Sk, k + 1, uk, A, B, free)
        if e < best:
            best = e
            jb = order[a]
            for r in range(k + 1):
                ub[r] = uk[r]
    S[k] = jb
    for r in range(k + 1):
        u[r] = ub[r]
    return best


@njit(cache=True)
def _add_work(H, K):
    """Work arrays of :func:`_add_best` for supports of up to ``K`` (+ 1) handles out of H."""
    return (np.empty(H), np.empty(H, np.bool_), np.empty(H, np.int64),
            np.empty(K + 1, np.int64), np.empty(K + 1), np.empty(K + 1),
            np.empty((K + 1, K + 1)), np.empty((2, K + 1)), np.empty(K + 1, np.bool_))


@njit(cache=True, parallel=True)
def greedy(QT, qT, c, K, n_exact):
    """Forward selection: from the best single handle, add the one whose QP removes most.

    The candidates of each step are screened by :func:`screening_scores`;
    the ``n_exact`` best are solved exactly (``n_exact >= H``: every
    non-member).

    Parameters
    ----------
    QT : (H, H, N) float array
        ``Q_i`` batch-last (contiguous).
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
    H, N = qT.shape
    S = np.empty((N, K), np.int64)
    U = np.zeros((N, K))
    E = np.empty(N)
    nb = min(N, CHUNKS)
    for b in prange(nb):
        score, member, order, Sk, uk, ub, A, B, free = _add_work(H, K)
        for i in range(b * N // nb, (b + 1) * N // nb):
            jb = 0
            eb = np.inf
            for h in range(H):
                e1 = QT[h, h, i] - 2.0 * qT[h, i] + c[i]
                if e1 < eb:
                    eb, jb = e1, h
            S[i, 0] = jb
            U[i, 0] = 1.0
            for k in range(1, K):
                eb = _add_best(QT[:, :, i], qT[:, i], c[i], S[i], U[i], k, n_exact, score,
                               member, order, Sk, uk, ub, A, B, free)
            E[i] = eb
    return S, U, E


@njit(cache=True, parallel=True)
def swap(QT, qT, c, S, U, E, n_exact):
    """One add-drop move per vertex, kept where it lowers the error (in place).

    The best non-member is added (as in :func:`greedy`), the member with the
    least weight dropped and the K-support QP re-solved.

    Parameters
    ----------
    QT : (H, H, N) float array
        ``Q_i`` batch-last (contiguous).
    qT : (H, N) float array
    c : (N,) float array
    S : (N, K) int array
    U : (N, K) float array
    E : (N,) float array
        Errors of ``U``; all three updated where the move helps.

    Returns
    -------
    int
        How many vertices changed support.
    """
    H, N = qT.shape
    K = S.shape[1]
    if K >= H:
        return 0
    nb = min(N, CHUNKS)
    changed = np.zeros(nb, np.int64)
    for b in prange(nb):
        score, member, order, Sk, uk, ub, A, B, free = _add_work(H, K)
        S1 = np.empty(K + 1, np.int64)
        u1 = np.empty(K + 1)
        S2 = np.empty(K, np.int64)
        u2 = np.empty(K)
        for i in range(b * N // nb, (b + 1) * N // nb):
            for r in range(K):
                S1[r] = S[i, r]
                u1[r] = U[i, r]
            _add_best(QT[:, :, i], qT[:, i], c[i], S1, u1, K, n_exact, score, member, order,
                      Sk, uk, ub, A, B, free)
            drop = 0
            for r in range(1, K + 1):
                if u1[r] < u1[drop]:
                    drop = r
            m = 0
            tot = 0.0
            for r in range(K + 1):
                if r != drop:
                    S2[m] = S1[r]
                    u2[m] = u1[r]
                    tot += u1[r]
                    m += 1
            if not tot > 0.0:
                for r in range(K):
                    u2[r] = 1.0 / K
            e2 = _qp(QT[:, :, i], qT[:, i], c[i], S2, K, u2, A, B, free)
            if e2 < E[i]:
                for r in range(K):
                    S[i, r] = S2[r]
                    U[i, r] = u2[r]
                E[i] = e2
                changed[b] += 1
    return changed.sum()


@njit(cache=True, parallel=True)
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
        ``Q_i`` batch-last (contiguous).
    qT : (H, N) float array
    c : (N,) float array
    S : (N, K) int array
    U : (N, K) float array
    E : (N,) float array
        Errors of ``U``; all three updated where an exchange helps.
    n_exact : int

    Returns
    -------
    int
        How many vertices changed support.
    """
    H, N = qT.shape
    K = S.shape[1]
    if K >= H or K < 2:
        return 0
    nb = min(N, CHUNKS)
    changed = np.zeros(nb, np.int64)
    for b in prange(nb):
        score, member, order, Sk, uk, ub, A, B, free = _add_work(H, K)
        S1 = np.empty(K, np.int64)
        u1 = np.empty(K)
        Sb = np.empty(K, np.int64)
        wb = np.empty(K)
        for i in range(b * N // nb, (b + 1) * N // nb):
            Q = QT[:, :, i]
            q = qT[:, i]
            eb = E[i]
            found = False
            for r in range(K):
                m = 0
                tot = 0.0
                for a in range(K):
                    if a != r:
                        S1[m] = S[i, a]
                        u1[m] = U[i, a]
                        tot += U[i, a]
                        m += 1
                if not tot > 0.0:
                    for a in range(K - 1):
                        u1[a] = 1.0 / (K - 1)
                _qp(Q, q, c[i], S1, K - 1, u1, A, B, free)
                # the member that left is not added back (that would be the current support)
                e = _add_best(Q, q, c[i], S1, u1, K - 1, n_exact, score, member, order,
                              Sk, uk, ub, A, B, free, S[i, r])
                if e < eb:
                    eb = e
                    found = True
                    for a in range(K):
                        Sb[a] = S1[a]
                        wb[a] = u1[a]
            if found:
                for a in range(K):
                    S[i, a] = Sb[a]
                    U[i, a] = wb[a]
                E[i] = eb
                changed[b] += 1
    return changed.sum()


def warm():
    """Load (the first time: compile) every kernel, on a problem of two vertices.

    :func:`hsis_nlp.stages.kernels.load` calls it before the K-sparse stage's
    iterations.
    """
    H, N, k = 3, 2, 2
    rng = np.random.default_rng(0)
    G = rng.normal(size=(N, 6, H))
    QT = np.ascontiguousarray(np.einsum("nrh,nrk->hkn", G, G))
    qT = np.ascontiguousarray(rng.normal(size=(H, N)))
    c = np.full(N, 10.0)
    S = np.tile(np.arange(k, dtype=np.int64), (N, 1))
    solve_supports(QT, qT, c, S[:, None, :].copy(), np.full((N, 1, k), 0.5))
    screening_scores(QT, qT, S, np.full((N, k), 0.5))
    S, U, E = greedy(QT, qT, c, k, 2)
    swap(QT, qT, c, S, U, E, 2)
    exchange(QT, qT, c, S, U, E, 1)
