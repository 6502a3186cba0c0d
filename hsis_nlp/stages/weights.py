"""Stage 4: per-vertex weights for fixed handles, a batched convex QP.

.. math:: w_i = \\arg\\min_{w \\ge 0,\\ 1^T w = 1} \\| V_i X w - y_i \\|^2

:func:`solve_weights` solves all vertices at once with a vectorised primal
active-set method (every vertex takes one active-set step per sweep; each
step is one batched (H+1) x (H+1) KKT solve). :func:`weights_problem`
writes the same QP as one block-sparse CasADi NLP for the generic back-ends.
"""

import casadi as ca
import numpy as np
import scipy.sparse as sp

from ..bilinear import lbs_grams, vertex_blocks, vertex_matrices
from ..errors import ProblemError
from ..problem import Block, Problem
from . import kernels
from .per_vertex import homogeneous, stacked_positions


def project_to_simplex(w):
    """Euclidean projection of each row onto the probability simplex.

    Parameters
    ----------
    w : (N, H) float array

    Returns
    -------
    (N, H) float array
    """
    N, H = w.shape
    u = -np.sort(-w, axis=1)
    css = np.cumsum(u, axis=1) - 1.0
    idx = np.arange(1, H + 1)
    cond = u - css / idx > 0
    rho = H - 1 - np.argmax(cond[:, ::-1], axis=1)
    theta = css[np.arange(N), rho] / (rho + 1)
    return np.maximum(w - theta[:, None], 0.0)


def solve_weights(G, Y, w0=None, max_sweeps=None, tol=1e-12):
    """Batched simplex-constrained least squares.

    Parameters
    ----------
    G : (N, 3P, H) float array
        ``V_i X`` for every vertex.
    Y : (N, 3P) float array
        Targets ``y_i``.
    w0 : (N, H) float array, optional
        Warm start (projected onto the simplex); default uniform.
    max_sweeps : int, optional
        Default ``4 H + 10``.
    tol : float
        Relative tolerance on the KKT multipliers.

    Returns
    -------
    w : (N, H) float array
    sweeps : int
    converged : (N,) bool array
    """
    Q = np.einsum("nrh,nrk->nhk", G, G, optimize=True)
    q = np.einsum("nrh,nr->nh", G, Y, optimize=True)
    return solve_weights_gram(Q, q, w0=w0, max_sweeps=max_sweeps, tol=tol)


def solve_weights_lbs(X, vb, Y, w0=None, max_sweeps=None, tol=1e-12):
    """:func:`solve_weights` for ``G_i = V_i X``, a block of vertices at a time.

    The QP of each vertex needs only ``Q_i = G_i^T G_i`` and ``q_i = G_i^T
    y_i`` (:func:`hsis_nlp.bilinear.lbs_grams`), so no (N, 3P, H) array is
    formed and the memory is O(N H + block H^2).

    Parameters
    ----------
    X : (12P, H) float array
        Handle points.
    vb : (N, 4) float array
        Homogeneous rest positions.
    Y : (N, 3P) float array
    w0 : (N, H) float array, optional
    max_sweeps, tol
        As in :func:`solve_weights`.

    Returns
    -------
    w : (N, H) float array
    sweeps : int
        The most any block took.
    converged : (N,) bool array
    energy : float
        ``sum_i ||G_i w_i - y_i||^2`` from the Gram terms, ``w^T Q w - 2 q^T w + ||y||^2``.
    """
    N = vb.shape[0]
    H = X.shape[1]
    w = np.empty((N, H))
    conv = np.zeros(N, bool)
    sweeps, energy = 0, 0.0
    for b in vertex_blocks(N, 8 * 4 * H * H):
        Q, q, yy = lbs_grams(X, vb[b], Y[b])
        wb, s, cb, e = _solve_gram(Q, q, None if w0 is None else w0[b], max_sweeps, tol)
        w[b], conv[b], sweeps = wb, cb, max(sweeps, s)
        energy += (_gram_energy(Q, q, yy, wb) if e is None
                   else float(np.maximum(e + yy, 0.0).sum()))
    return w, sweeps, conv, energy


def lbs_energy(X, w, vb, Y):
    """``sum_i ||V_i X w_i - y_i||^2`` from the Gram terms of :func:`solve_weights_lbs`.

    Parameters
    ----------
    X : (12P, H) float array
    w : (N, H) float array
    vb : (N, 4) float array
    Y : (N, 3P) float array

    Returns
    -------
    float
    """
    H = X.shape[1]
    energy = 0.0
    for b in vertex_blocks(vb.shape[0], 8 * 4 * H * H):
        Q, q, yy = lbs_grams(X, vb[b], Y[b])
        energy += _gram_energy(Q, q, yy, w[b])
    return energy


def _gram_energy(Q, q, yy, w):
    e = np.einsum("nh,nhk,nk->n", w, Q, w) - 2 * np.einsum("nh,nh->n", q, w) + yy
    return float(np.maximum(e, 0.0).sum())


def _batched_cholesky_solve(A, B):
    """Solve ``A_n X_n = B_n`` for SPD ``A_n`` laid out batch-last, by Cholesky.

    One vector operation over the batch per matrix entry, no per-matrix
    call: for the small systems of the weight QPs (k <= ~30) this is
    several times faster than stacked LAPACK calls.

    Parameters
    ----------
    A : (k, k, n) float array
        Symmetric positive definite (only the lower triangle is read);
        overwritten with the factor.
    B : (k, m, n) float array
        Right-hand sides; overwritten with the solutions.

    Returns
    -------
    (k, m, n) float array
        ``B``, solved.
    """
    k = A.shape[0]
    for j in range(k):
        if j:
            A[j, j] -= np.einsum("ln,ln->n", A[j, :j], A[j, :j])
        np.sqrt(A[j, j], out=A[j, j])
        if j + 1 < k:
            if j:
                A[j + 1:, j] -= np.einsum("iln,ln->in", A[j + 1:, :j], A[j, :j])
            A[j + 1:, j] /= A[j, j]
    for j in range(k):  # L y = b
        if j:
            B[j] -= np.einsum("ln,lmn->mn", A[j, :j], B[:j])
        B[j] /= A[j, j]
    for j in range(k - 1, -1, -1):  # L^T x = y
        if j + 1 < k:
            B[j] -= np.einsum("ln,lmn->mn", A[j + 1:, j], B[j + 1:])
        B[j] /= A[j, j]
    return B


def solve_weights_gram(Q, q, w0=None, max_sweeps=None, tol=1e-12):
    """:func:`solve_weights` on the normal equations.

    .. math:: w_i = \\arg\\min_{w \\ge 0,\\ 1^T w = 1} w^T Q_i w - 2 q_i^T w

    A primal active-set method, one step per vertex and sweep for all
    vertices at once. On the free set ``F`` the equality-constrained
    minimiser is ``w_F = a - \\nu b`` with ``Q_FF a = q_F``, ``Q_FF b = 1``
    and ``\\nu = (1^T a - 1) / 1^T b`` (one batched Cholesky, two
    right-hand sides); an infeasible candidate steps to the boundary and
    fixes the blocking index, a feasible one releases the index of the most
    negative multiplier ``g_j - \\bar g_F`` (``g = Q w - q``) or is optimal.
    The compiled kernel (``stages/kernels.c``, eight vertices at a time) runs
    the same sweeps when it can be had; numpy's batched loop otherwise.

    Parameters
    ----------
    Q : (N, H, H) float array
        ``G_i^T G_i`` (symmetric positive semi-definite).
    q : (N, H) float array
        ``G_i^T y_i``.
    w0 : (N, H) float array, optional
        Warm start (projected onto the simplex); default uniform.
    max_sweeps : int, optional
        Default ``4 H + 10``.
    tol : float
        Relative tolerance on the KKT multipliers.

    Returns
    -------
    w : (N, H) float array
    sweeps : int
        Sweeps taken (the most any vertex needed).
    converged : (N,) bool array
    """
    return _solve_gram(Q, q, w0, max_sweeps, tol)[:3]


def _solve_gram(Q, q, w0=None, max_sweeps=None, tol=1e-12):
    """:func:`solve_weights_gram`, and each vertex's ``w^T Q w - 2 q^T w`` when the compiled
    kernel solved it (else None): (w, sweeps, converged, values)."""
    N, H = q.shape
    QT = np.ascontiguousarray(np.moveaxis(np.asarray(Q, float), 0, -1))  # (H, H, N)
    qT = np.ascontiguousarray(np.asarray(q, float).T)  # (H, N)
    scale = np.maximum(np.einsum("hhn->n", QT) / H, 1e-300)
    if w0 is None:
        w = np.full((N, H), 1.0 / H)
    else:
        w = np.asarray(w0, float)
        # a warm start is usually on the simplex already (the sort of the projection costs)
        if not ((w >= 0).all() and np.abs(w.sum(axis=1) - 1.0).max(initial=0.0) <= 1e-12):
            w = project_to_simplex(w)
    max_sweeps = max_sweeps or 4 * H + 10
    lib = kernels.available()
    if lib is not None:
        import ctypes

        U = np.array(w, dtype=np.float64, order="C", copy=True)
        steps = np.empty(N, np.int64)
        E = np.empty(N)
        if lib.hsis_simplex_qps(ctypes.c_void_p(QT.ctypes.data), ctypes.c_void_p(qT.ctypes.data),
                                H, N, int(max_sweeps), float(tol), ctypes.c_void_p(U.ctypes.data),
                                ctypes.c_void_p(steps.ctypes.data),
                                ctypes.c_void_p(E.ctypes.data)) < 0:
            raise MemoryError("weights: the kernel could not allocate its work arrays")
        return U, int(np.abs(steps).max(initial=0)), steps > 0, E
    wT = np.ascontiguousarray(w.T)
    freeT = wT > 0
    done = np.zeros(N, bool)
    diag = np.arange(H)
    sweeps = 0
    act = np.arange(N)
    for sweep in range(1, max_sweeps + 1):
        if act.size == 0:
            break
        sweeps = sweep
        full = act.size == N
        Qa = QT if full else QT[:, :, act]
        qa = qT if full else qT[:, act]
        fa = freeT if full else freeT[:, act]
        wa = wT if full else wT[:, act]
        n = act.size
        m = fa[:, None, :] & fa[None, :, :]
        A = np.where(m, Qa, 0.0)
        A[diag, diag] += np.where(fa, 1e-13 * scale[act], 1.0)
        B = np.empty((H, 2, n))
        B[:, 0] = np.where(fa, qa, 0.0)
        B[:, 1] = fa
        _batched_cholesky_solve(A, B)
        nu = (B[:, 0].sum(axis=0) - 1.0) / B[:, 1].sum(axis=0)
        cand = np.where(fa, B[:, 0] - nu * B[:, 1], 0.0)
        neg = fa & (cand < 0)
        blocked = neg.any(axis=0)
        wn, fn = wa.copy(), fa.copy()
        if blocked.any():
            # infeasible candidate: step to the boundary, fix the blocking index
            bi = np.nonzero(blocked)[0]
            wb, cb, nb = wa[:, bi], cand[:, bi], neg[:, bi]
            with np.errstate(divide="ignore", invalid="ignore"):
                ratio = np.where(nb, wb / (wb - cb), np.inf)
            j = np.argmin(ratio, axis=0)
            cols = np.arange(bi.size)
            alpha = np.clip(ratio[j, cols], 0.0, 1.0)
            wnb = wb + alpha * (cb - wb)
            wnb[j, cols] = 0.0
            np.maximum(wnb, 0.0, out=wnb)
            fn[:, bi] = fa[:, bi] & (wnb > 0)
            wn[:, bi] = wnb / wnb.sum(axis=0)
        ok = np.nonzero(~blocked)[0]
        finished = np.zeros(n, bool)
        if ok.size:
            # feasible candidate: take it, then check the multipliers
            wo = cand[:, ok]
            wn[:, ok] = wo
            g = np.einsum("hkn,kn->hn", Qa[:, :, ok], wo) - qa[:, ok]
            fo = fa[:, ok]
            gf = np.where(fo, g, 0.0).sum(axis=0) / fo.sum(axis=0)
            lam = np.where(fo, np.inf, g - gf)
            j = np.argmin(lam, axis=0)
            cols = np.arange(ok.size)
            release = lam[j, cols] < -tol * scale[act[ok]]
            fo[j[release], cols[release]] = True
            fn[:, ok] = fo
            finished[ok[~release]] = True
        if full:
            wT, freeT = wn, fn
        else:
            wT[:, act], freeT[:, act] = wn, fn
        done[act[finished]] = True
        act = act[~finished]
    return np.maximum(wT.T, 0.0), sweeps, done, None


def weights_problem(rest, poses, handles, w0=None):
    """The weights QP for all vertices as one block-sparse CasADi NLP.

    Parameters
    ----------
    rest : (N, 3) float array
    poses : (P, N, 3) float array
    handles : (12P, H) float array
        Handle points ``X``.
    w0 : (N, H) float array, optional
        Initial weights (default uniform).

    Returns
    -------
    Problem
        stage ``"weights"``; x = ``vec(W^T)`` (vertex-major, H per vertex);
        ``N`` equality constraints ``1^T w_i = 1``; bounds ``w >= 0``;
        objective ``sum_i ||V_i X w_i - y_i||^2``; metrics give ``e_rms``.
    """
    rest = np.asarray(rest, float)
    poses = np.asarray(poses, float)
    handles = np.asarray(handles, float)
    P, N, _ = poses.shape
    if handles.ndim != 2 or handles.shape[0] != 12 * P:
        raise ProblemError(f"weights: handles must be (12P, H) = ({12 * P}, H), got {handles.shape}")
    H = handles.shape[1]
    vb = homogeneous(rest)
    Y = stacked_positions(poses)
    G = vertex_matrices(handles, vb)
    Q = np.einsum("nrh,nrk->nhk", G, G)
    q = np.einsum("nrh,nr->nh", G, Y)
    c = float((Y ** 2).sum())
    Qbd = sp.block_diag(list(Q), format="csc")
    x = ca.MX.sym("w", N * H)
    Qdm = ca.DM(ca.Sparsity(N * H, N * H, Qbd.indptr.tolist(), Qbd.indices.tolist()), Qbd.data)
    f = ca.dot(x, ca.mtimes(Qdm, x)) - 2 * ca.dot(ca.DM(q.ravel()), x) + c
    S = sp.kron(sp.identity(N), np.ones((1, H)), format="csc")
    Sdm = ca.DM(ca.Sparsity(N, N * H, S.indptr.tolist(), S.indices.tolist()), S.data)
    g = ca.mtimes(Sdm, x)
    w0 = np.full((N, H), 1.0 / H) if w0 is None else np.asarray(w0, float)

    def metrics(xv):
        from .closest_flat import _e_rms_normalised

        rec = np.einsum("nrh,nh->nr", G, xv.reshape(N, H)).reshape(N, P, 3).transpose(1, 0, 2)
        return {"e_rms": _e_rms_normalised(poses, rec)}

    return Problem(
        stage="weights",
        x=x,
        f=f,
        g=g,
        lbx=np.zeros(N * H),
        ubx=np.full(N * H, np.inf),
        lbg=np.ones(N),
        ubg=np.ones(N),
        x0=w0.ravel(),
        blocks={"weights": Block(0, N * H, (H, N))},
        inputs={"rest": rest, "poses": poses, "handles": handles, "w0": w0},
        options={},
        metrics=metrics,
        name=f"N={N},H={H}",
    )
