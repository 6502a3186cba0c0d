"""Stage 3: the minimum-volume enclosing simplex (MVES) of the flat coordinates.

Unknowns ``A`` (k x k, k = H-1) and ``b`` (k,); barycentric coordinates

.. math:: w_i = (A z_i + b,\\; 1 - 1^T (A z_i + b)),

.. math:: \\min_{A, b} -\\log|\\det A| \\quad \\text{s.t.} \\quad w_i \\ge 0 \\;\\forall i

(Craig 1994; Chan et al. 2009): the simplex volume is proportional to
``1/|det A|``. ``log|det A|`` is a CasADi Callback evaluated by an LU
factorisation (numpy ``slogdet``) with its exact gradient ``A^{-T}`` and
Hessian ``-A^{-1}_{jk} A^{-1}_{li}``, so no symbolic determinant is ever
expanded. :func:`enclosing_simplex` solves it on a working set of points
that can be active and adds violated points until none remain.
"""

import time
from dataclasses import dataclass, field

import casadi as ca
import numpy as np
import scipy.sparse as sp

from ..errors import ProblemError
from ..problem import Block, Problem


class _LogAbsDetHess(ca.Callback):
    """(A, out, J) -> d vec(A^{-T}) / d vec(A) and a zero column for ``out``."""

    def __init__(self, n, name):
        ca.Callback.__init__(self)
        self.k = n
        self.construct(name, {})

    def get_n_in(self):
        return 3

    def get_n_out(self):
        return 2

    def get_sparsity_in(self, i):
        return [ca.Sparsity.dense(self.k, self.k), ca.Sparsity.dense(1, 1),
                ca.Sparsity.dense(1, self.k * self.k)][i]

    def get_sparsity_out(self, i):
        return [ca.Sparsity.dense(self.k * self.k, self.k * self.k),
                ca.Sparsity(self.k * self.k, 1)][i]

    def eval(self, arg):
        Ai = np.linalg.inv(np.asarray(arg[0]))
        # H[(i,j),(k,l)] = -Ai[j,k] Ai[l,i], column-major vec indices
        T = -np.einsum("jk,li->ijkl", Ai, Ai)
        return [T.reshape(self.k ** 2, self.k ** 2, order="F"), ca.DM(self.k * self.k, 1)]


class _LogAbsDetGrad(ca.Callback):
    """(A, out) -> vec(A^{-T})^T, the gradient of log|det A| (1, k*k)."""

    def __init__(self, n, name):
        ca.Callback.__init__(self)
        self.k = n
        self.construct(name, {})

    def get_n_in(self):
        return 2

    def get_n_out(self):
        return 1

    def get_sparsity_in(self, i):
        return [ca.Sparsity.dense(self.k, self.k), ca.Sparsity.dense(1, 1)][i]

    def get_sparsity_out(self, i):
        return ca.Sparsity.dense(1, self.k * self.k)

    def eval(self, arg):
        Ai = np.linalg.inv(np.asarray(arg[0]))
        return [Ai.T.reshape(1, -1, order="F")]

    def has_jacobian(self):
        return True

    def get_jacobian(self, name, inames, onames, opts):
        self._hess = _LogAbsDetHess(self.k, name + "_cb")
        A = ca.MX.sym("A", self.k, self.k)
        o = ca.MX.sym("o", 1, 1)
        J = ca.MX.sym("J", 1, self.k * self.k)
        out = self._hess(A, o, J)
        return ca.Function(name, [A, o, J], out, inames, onames, opts)


class LogAbsDet(ca.Callback):
    """CasADi function ``A (k, k) -> log|det A|`` with exact first and second derivatives."""

    def __init__(self, k, name="logabsdet"):
        ca.Callback.__init__(self)
        self.k = k
        self.construct(name, {})

    def get_n_in(self):
        return 1

    def get_n_out(self):
        return 1

    def get_sparsity_in(self, i):
        return ca.Sparsity.dense(self.k, self.k)

    def get_sparsity_out(self, i):
        return ca.Sparsity.dense(1, 1)

    def eval(self, arg):
        sign, val = np.linalg.slogdet(np.asarray(arg[0]))
        return [val if sign != 0 else -np.inf]

    def has_jacobian(self):
        return True

    def get_jacobian(self, name, inames, onames, opts):
        self._grad = _LogAbsDetGrad(self.k, name + "_cb")
        A = ca.MX.sym("A", self.k, self.k)
        o = ca.MX.sym("o", 1, 1)
        return ca.Function(name, [A, o], [self._grad(A, o)], inames, onames, opts)


class MvesHessLag(ca.Callback):
    """Exact Hessian of the MVES Lagrangian, upper triangle (IPOPT's ``hess_lag``).

    The constraints are linear, so only the objective ``-log|det At|``
    contributes: ``lam_f A^{-1}_{jk} A^{-1}_{li}`` at ``((i,j), (k,l))``.
    Handing this to the solver avoids CasADi differentiating the
    ``log|det|`` callback twice, which measured 43 s to build and 11 s per
    evaluation for H = 20.
    """

    def __init__(self, H, m, name="mves_hess_lag"):
        ca.Callback.__init__(self)
        self.H, self.m = H, m
        self.construct(name, {})

    def get_n_in(self):
        return 4

    def get_n_out(self):
        return 1

    def get_name_in(self, i):
        return ["x", "p", "lam_f", "lam_g"][i]

    def get_name_out(self, i):
        return "triu_hess_gamma_x_x"

    def get_sparsity_in(self, i):
        return [ca.Sparsity.dense(self.H * self.H, 1), ca.Sparsity.dense(0, 1),
                ca.Sparsity.dense(1, 1), ca.Sparsity.dense(self.m, 1)][i]

    def get_sparsity_out(self, i):
        return ca.Sparsity.upper(self.H * self.H)

    def eval(self, arg):
        H = self.H
        Ai = np.linalg.inv(np.asarray(arg[0]).reshape(H, H, order="F"))
        T = float(arg[2]) * np.einsum("jk,li->ijkl", Ai, Ai).reshape(H * H, H * H, order="F")
        return [ca.triu(ca.DM(T))]


def barycentric(A, b, z):
    """Barycentric coordinates of points in the simplex ``(A, b)``.

    Parameters
    ----------
    A : (k, k) float array
    b : (k,) float array
    z : (N, k) float array

    Returns
    -------
    (N, k+1) float array
        ``w_i = (A z_i + b, 1 - 1^T (A z_i + b))``.
    """
    u = z @ A.T + b
    return np.column_stack([u, 1.0 - u.sum(axis=1)])


def simplex_vertices(A, b):
    """Simplex corners ``s_h`` (k+1, k): ``A s_h + b = e_h`` (h < k) and ``A s_k + b = 0``."""
    k = A.shape[0]
    E = np.column_stack([np.eye(k), np.zeros(k)]) - b[:, None]
    return np.linalg.solve(A, E).T


def initial_simplex(z, margin=0.05):
    """A simplex ``(A, b)`` that strictly encloses every point.

    Parameters
    ----------
    z : (N, k) float array

    Returns
    -------
    A : (k, k) float array
    b : (k,) float array
    """
    k = z.shape[1]
    c = z.mean(axis=0)
    d = z - c
    m = max(float(np.max(-d)), 0.0)
    M = max(float(np.max(d.sum(axis=1))), 0.0)
    s = (1 + margin) * (M + k * m) + 1e-12
    beta = (m / s) * (1 + margin / 2) + 1e-15
    A = np.eye(k) / s
    b = beta - A @ c
    return A, b


def _barycentric_map(z):
    """Sparse ``D`` with ``vec(W^T) = D vec(At)`` (point-major rows), ``At`` (H, H).

    ``At = [[A, b], [-1^T A, 1 - 1^T b]]`` maps ``[z_i; 1]`` to ``w_i``; each
    constraint row touches only the H entries of one row of ``At``.

    Parameters
    ----------
    z : (N, k) float array

    Returns
    -------
    (N H, H H) scipy CSC matrix
    """
    N, k = z.shape
    H = k + 1
    zh = np.column_stack([z, np.ones(N)])
    pts = np.arange(N)
    rows, cols, vals = [], [], []
    for h in range(H):
        for c in range(H):
            rows.append(pts * H + h)
            cols.append(np.full(N, h + H * c))  # At[h, c], column-major
            vals.append(zh[:, c])
    return sp.csc_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
                         shape=(N * H, H * H))


def _homogeneous(A, b):
    """``At`` (H, H) of ``(A, b)``."""
    k = A.shape[0]
    At = np.zeros((k + 1, k + 1))
    At[:k, :k], At[:k, k] = A, b
    At[k, :k] = -A.sum(axis=0)
    At[k, k] = 1.0 - b.sum()
    return At


def mves_problem(z, A0=None, b0=None):
    """The MVES NLP on the points ``z``.

    Parameters
    ----------
    z : (N, k) float array
        Points (flat coordinates of the vertices), k = H-1 >= 1.
    A0 : (k, k) float array, optional
    b0 : (k,) float array, optional
        Initial simplex (default: :func:`initial_simplex`).

    Returns
    -------
    Problem
        stage ``"mves"``; x = ``vec(At)`` (column-major, H x H) with
        ``At = [[A, b], [-1^T A, 1 - 1^T b]]``, so that ``w_i = At [z_i; 1]``
        and ``det At = det A``; constraints: ``w_i >= 0`` (N H rows,
        point-major) and ``1^T At = e_H^T`` (H equalities, weights sum to
        one). Metrics give the log volume factor and the most negative weight.
    """
    z = np.asarray(z, dtype=float)
    if z.ndim != 2 or z.shape[1] < 1:
        raise ProblemError(f"mves: z must be (N, k) with k >= 1, got shape {z.shape}")
    if not np.isfinite(z).all():
        raise ProblemError("mves: z holds NaN or Inf; the flat stage failed")
    N, k = z.shape
    H = k + 1
    if N < H:
        raise ProblemError(f"mves: {N} points cannot span a {k}-simplex; need at least {H}")
    if A0 is None or b0 is None:
        A0, b0 = initial_simplex(z)
    x = ca.MX.sym("x", H * H)
    At = ca.reshape(x, H, H)
    lad = LogAbsDet(H, f"logabsdet{H}")
    D = _barycentric_map(z)
    Dm = ca.DM(ca.Sparsity(D.shape[0], D.shape[1], D.indptr.tolist(), D.indices.tolist()),
               D.data)
    g = ca.vertcat(ca.mtimes(Dm, x), ca.sum1(At).T)
    e = np.zeros(H)
    e[-1] = 1.0
    lbg = np.concatenate([np.zeros(N * H), e])
    ubg = np.concatenate([np.full(N * H, np.inf), e])

    def unpack(xv):
        Av = xv.reshape(H, H, order="F")
        return Av[:k, :k], Av[:k, k]

    prob = Problem(
        stage="mves",
        x=x,
        f=-lad(At),
        g=g,
        lbx=None,
        ubx=None,
        lbg=lbg,
        ubg=ubg,
        x0=_homogeneous(np.asarray(A0, float), np.asarray(b0, float)).ravel(order="F"),
        blocks={"At": Block(0, H * H, (H, H))},
        inputs={"z": z},
        options={},
        metrics=lambda xv: {
            "log_volume": float(-np.linalg.slogdet(unpack(xv)[0])[1]),
            "min_weight": float(barycentric(*unpack(xv), z).min()),
        },
        name=f"N={N},k={k}",
    )
    prob.simplex = unpack
    prob.hess_lag = MvesHessLag(H, prob.m)
    prob._callbacks = [lad, prob.hess_lag]  # keep the Python callbacks alive
    return prob


@dataclass
class SimplexResult:
    """Outcome of :func:`enclosing_simplex`.

    Attributes
    ----------
    A : (k, k) float array
    b : (k,) float array
    corners : (k+1, k) float array
        Simplex vertices in flat coordinates.
    weights : (N, k+1) float array
        Barycentric coordinates of every point.
    results : list of Result
        One per working-set solve.
    working_set : (m,) int array
    excluded : (e,) int array
        Points discarded as outliers (robust variant).
    """

    A: np.ndarray
    b: np.ndarray
    corners: np.ndarray
    weights: np.ndarray
    results: list = field(default_factory=list)
    working_set: np.ndarray = None
    excluded: np.ndarray = None
    seconds: float = 0.0


def _extreme_points(z, n_dirs, rng):
    k = z.shape[1]
    dirs = np.vstack([np.eye(k), -np.eye(k), np.ones((1, k)), -np.ones((1, k)),
                      rng.standard_normal((n_dirs, k))])
    proj = z @ dirs.T
    return np.unique(np.concatenate([proj.argmax(axis=0), proj.argmin(axis=0)]))


def enclosing_simplex(z, solve, options=None, outlier_fraction=0.0, tol=1e-9,
                      max_rounds=30, add_per_round=None, seed=0, progress=None):
    """Minimum-volume simplex enclosing ``z``, by a growing working set.

    Parameters
    ----------
    z : (N, k) float array
        Flat coordinates.
    solve : callable
        ``solve(problem, x0, loose, lam_g0) -> Result`` (a back-end, e.g.
        IPOPT); ``loose`` is True while the working set grows (a looser
        tolerance is enough there) and False for the final solves;
        ``lam_g0`` is None in the first round, then the previous round's
        constraint multipliers (zero for new points) for a warm start.
    outlier_fraction : float
        Robust variant: discard this fraction of the points farthest (in
        Mahalanobis distance) from their mean before enclosing; 0 = hard MVES.
    tol : float
        A point is violated when a weight is below ``-tol``.
    add_per_round : int, optional
        Most violated points added per round (default ``max(50, 5 k)``).
    progress : callable, optional
        ``progress(message)``.

    Returns
    -------
    SimplexResult
    """
    t0 = time.perf_counter()
    z = np.asarray(z, dtype=float)
    N, k = z.shape
    # condition the points: centre and whiten (the MVES is affine invariant:
    # with zc = L^{-1} (z - mu), A zc + b = (A L^{-1}) z + (b - A L^{-1} mu))
    mu = z.mean(axis=0)
    C = np.cov((z - mu).T).reshape(k, k)
    C += 1e-12 * max(np.trace(C), 1e-300) * np.eye(k)
    Linv = np.linalg.inv(np.linalg.cholesky(C))
    zc = (z - mu) @ Linv.T
    keep = np.arange(N)
    excluded = np.zeros(0, dtype=int)
    if outlier_fraction > 0:
        md = (zc ** 2).sum(axis=1)  # Mahalanobis distance: zc is whitened
        n_out = int(np.floor(outlier_fraction * N))
        order = np.argsort(md)
        keep, excluded = np.sort(order[: N - n_out]), np.sort(order[N - n_out:])
    zk = zc[keep]
    rng = np.random.default_rng(seed)
    ws = _extreme_points(zk, max(4 * k, 32), rng)
    # a few random points too, so the working set always spans the flat
    ws = np.union1d(ws, rng.choice(zk.shape[0], min(zk.shape[0], 4 * (k + 1)), replace=False))
    add = add_per_round or max(50, 5 * k)
    A, b = initial_simplex(zk)
    results = []
    loose = True  # grow the working set with loose solves, finish with a strict one
    lam = {}  # point index -> its (H,) multipliers from the last solve (warm start)
    lam_eq = None
    for rnd in range(max_rounds):
        prob = mves_problem(zk[ws], A, b)
        lam_g0 = None
        if lam_eq is not None:
            lam_g0 = np.concatenate([np.concatenate([lam.get(i, np.zeros(k + 1)) for i in ws]),
                                     lam_eq])
        res = solve(prob, prob.x0, loose, lam_g0)
        results.append(res)
        lg = res.multipliers.get("lam_g") if res.multipliers else None
        if lg is not None and lg.size == prob.m:
            per = lg[: ws.size * (k + 1)].reshape(ws.size, k + 1)
            lam = {int(i): per[j] for j, i in enumerate(ws)}
            lam_eq = lg[ws.size * (k + 1):]
        A_new, b_new = prob.simplex(res.x)
        if np.isfinite(A_new).all() and abs(np.linalg.det(A_new)) > 0:
            A, b = A_new, b_new
        w = barycentric(A, b, zk)
        viol = -w.min(axis=1)
        bad = np.where(viol > tol)[0]
        bad = bad[~np.isin(bad, ws)] if bad.size else bad
        if progress:
            progress(f"MVES round {rnd + 1}: {ws.size} points, {res.status.value}"
                     f"{' (loose)' if loose else ''}, log volume "
                     f"{-np.linalg.slogdet(A)[1]:.4f}, {bad.size} outside")
        if bad.size == 0:
            if loose:
                loose = False
                continue
            break
        # the most violating points of every facet, so that all facets move at once
        per_facet = max(1, add // (k + 1))
        worst = [bad[np.argsort(w[bad, h])[:per_facet]] for h in range(k + 1)]
        worst = np.concatenate(worst + [bad[np.argsort(-viol[bad])[:per_facet]]])
        ws = np.union1d(ws, worst[w[worst].min(axis=1) < -tol])
    # undo the conditioning
    A_out = A @ Linv
    b_out = b - A_out @ mu
    corners = simplex_vertices(A_out, b_out)
    weights = barycentric(A_out, b_out, z)
    return SimplexResult(A_out, b_out, corners, weights, results, keep[ws], excluded,
                         time.perf_counter() - t0)
