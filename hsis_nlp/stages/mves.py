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
from ..problem import Block, MvesPairs, Problem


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


def log_abs_det(M):
    """``log|det M|`` of a square float array, ``-inf`` when ``M`` is singular."""
    sign, val = np.linalg.slogdet(np.asarray(M, dtype=float))
    return float(val) if sign != 0 else -np.inf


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
        return [log_abs_det(arg[0])]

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
    ``log|det|`` callback twice, which is very slow to build and to evaluate
    (TUNING.md).
    """

    def __init__(self, H, m, name="mves_hess_lag"):
        ca.Callback.__init__(self)
        self.H, self.m = H, m
        # upper triangle in CasADi's column-major order: for column b, rows a <= b
        # (the lower-triangle indices of the transpose, row-major, are exactly that)
        cols, rows = np.tril_indices(H * H)
        self._sp = ca.Sparsity.upper(H * H)
        # vec index a = i + H j (column-major): entry ((i,j),(k,l)) = Ai[j,k] Ai[l,i]
        self._jk = ((rows // H) * H + cols % H).astype(np.int64)  # flat index of Ai[j, k]
        self._li = ((cols // H) * H + rows % H).astype(np.int64)  # flat index of Ai[l, i]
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
        return self._sp

    def has_eval_buffer(self):
        # write straight into IPOPT's buffer: converting the triangle (405k entries at
        # H = 30) to a DM costs more than the rest of the evaluation (TUNING.md)
        return True

    def eval_buffer(self, arg, res):
        H = self.H
        A = np.frombuffer(arg[0], dtype=np.float64).reshape(H, H, order="F")
        lam_f = float(np.frombuffer(arg[2], dtype=np.float64)[0])
        Ai = np.linalg.inv(A).ravel()  # row-major
        out = np.frombuffer(res[0], dtype=np.float64)
        np.multiply(Ai[self._jk], Ai[self._li], out=out)
        out *= lam_f
        return 0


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


#: relative margin by which a start simplex encloses its points strictly (interior start)
START_MARGIN = 0.05
#: margin of the enlargement that encloses every point after the rounds stop early
FINAL_MARGIN = 1e-6
#: a point is outside the simplex when one of its weights is below -ENCLOSURE_TOL
ENCLOSURE_TOL = 1e-9
#: the first working set: the extreme points along max(EXTREME_PER_DIM k, EXTREME_MIN)
#: directions (besides the axes and the diagonal), and RANDOM_PER_HANDLE H random points
EXTREME_PER_DIM, EXTREME_MIN, RANDOM_PER_HANDLE = 4, 32, 4
#: points added per facet and round: max(PER_FACET_MIN, PER_ROUND // H) (TUNING.md)
PER_FACET_MIN, PER_ROUND = 5, 100
#: a point added brings the pairs of the facets with w_ih < NEAR / H
NEAR = 0.5
#: least outward move of a facet whose pairs hold with w_ih = 0 exactly (_facets_pushed)
PUSH_FLOOR = 1e-12


def initial_simplex(z, margin=START_MARGIN):
    r"""A regular simplex about the mean that strictly encloses every point.

    With unit facet normals ``n_h`` of a regular simplex (``sum_h n_h = 0``,
    ``n_h . n_g = -1/k``), centre ``c`` and inradius ``r``,

    .. math:: w_h(z) = \frac{1}{H} - \frac{n_h^T (z - c)}{H r},

    which sums to one and vanishes on facet ``h``; every point is inside
    when ``r >= max_{i,h} n_h^T (z_i - c)``. On whitened points this is a
    better start for the MVES than an axis-aligned corner simplex (fewer
    first-round iterations, TUNING.md).

    Parameters
    ----------
    z : (N, k) float array

    Returns
    -------
    A : (k, k) float array
    b : (k,) float array
    """
    z = np.asarray(z, dtype=float)
    k = z.shape[1]
    H = k + 1
    # orthonormal basis of the plane 1^T x = 0 in R^H: its rows are the H normals
    Q = np.linalg.svd(np.eye(H) - 1.0 / H, full_matrices=False)[0][:, :k]  # (H, k)
    n = Q / np.linalg.norm(Q, axis=1, keepdims=True)
    c = z.mean(axis=0)
    r = (1 + margin) * max(float((( z - c) @ n.T).max()), 0.0) + 1e-12
    A = -n[:k] / (H * r)
    b = 1.0 / H + n[:k] @ c / (H * r)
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


def mves_problem(z, A0=None, b0=None, facets=None):
    """The MVES NLP on the points ``z``.

    Parameters
    ----------
    z : (N, k) float array
        Points (flat coordinates of the vertices), k = H-1 >= 1.
    A0 : (k, k) float array, optional
    b0 : (k,) float array, optional
        Initial simplex (default: :func:`initial_simplex`).
    facets : (N, k+1) bool array, optional
        Which constraints ``w_ih >= 0`` to impose (default all): a point
        near one facet of the simplex needs only that facet's constraint,
        which keeps the KKT system of a working set small.

    Returns
    -------
    Problem
        stage ``"mves"``; x = ``vec(At)`` (column-major, H x H) with
        ``At = [[A, b], [-1^T A, 1 - 1^T b]]``, so that ``w_i = At [z_i; 1]``
        and ``det At = det A``; constraints: ``w_i >= 0`` (N H rows,
        point-major; only the ``facets`` rows when given) and
        ``1^T At = e_H^T`` (H equalities, weights sum to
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
    rows = None
    if facets is not None:
        facets = np.asarray(facets, dtype=bool)
        if facets.shape != (N, H):
            raise ProblemError(f"mves: facets must be ({N}, {H}), got {facets.shape}")
        rows = np.flatnonzero(facets.ravel())
    n_in = N * H if rows is None else rows.size
    zh = np.column_stack([z, np.ones(N)])

    def g():
        # the constraint matrix as a CasADi DM: built only for a back-end that asks for the
        # expression (IPOPT, nlopt); the barrier rounds use numeric_g (TUNING.md)
        D = _barycentric_map(z)
        if rows is not None:
            D = D[rows]
        Dm = ca.DM(ca.Sparsity(D.shape[0], D.shape[1], D.indptr.tolist(),
                               D.indices.tolist()), D.data)
        return ca.vertcat(ca.mtimes(Dm, x), ca.sum1(At).T)

    def numeric_g(xv):
        Atv = np.asarray(xv, dtype=float).reshape(H, H, order="F")
        w = (zh @ Atv.T).ravel()  # point-major: row i H + h is w_ih
        return np.concatenate([w if rows is None else w[rows], Atv.sum(axis=0)])

    def numeric_f(xv):  # -lad(At), as the expression f
        return -log_abs_det(np.asarray(xv, dtype=float).reshape(H, H, order="F"))
    e = np.zeros(H)
    e[-1] = 1.0
    lbg = np.concatenate([np.zeros(n_in), e])
    ubg = np.concatenate([np.full(n_in, np.inf), e])

    structure = MvesPairs(z=z, facets=np.ones((N, H), bool) if facets is None else facets)
    unpack = structure.simplex
    hess_lag = MvesHessLag(H, n_in + H)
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
        inputs={"z": z} if facets is None else {"z": z, "facets": facets},
        options={},
        metrics=lambda xv: {
            "log_volume": float(-np.linalg.slogdet(unpack(xv)[0])[1]),
            "min_weight": float(barycentric(*unpack(xv), z).min()),
        },
        name=f"N={N},k={k}",
        hess_lag=hess_lag,
        numeric_f=numeric_f,
        numeric_g=numeric_g,
        structure=structure,
        callbacks=[lad, hess_lag],
    )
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
        The points of the last working set solved.
    constraints : int
        Its (point, facet) pairs.
    excluded : (e,) int array
        Points discarded as outliers (robust variant).
    complete : bool
        False when the rounds stopped (``max_rounds`` or ``max_time``) before a
        strict round left every point inside: the last simplex was then
        enlarged about its centroid until it encloses every point, which keeps
        the weights exact barycentric coordinates but is not the minimum volume
        (``message`` says whether points were outside).
    message : str
    """

    A: np.ndarray
    b: np.ndarray
    corners: np.ndarray
    weights: np.ndarray
    results: list = field(default_factory=list)
    working_set: np.ndarray = None
    excluded: np.ndarray = None
    seconds: float = 0.0
    complete: bool = True
    message: str = ""
    constraints: int = 0


def _strictly_enclosing(A, b, z, facets, margin=START_MARGIN):
    r"""The simplex ``(A, b)`` enlarged about its centroid until the pairs hold strictly.

    With barycentric ``w`` and scale ``s >= 1``, ``w' = w / s + (1 - 1/s) / H``
    keeps the centroid; the pairs hold when ``s > 1 - H \min w``. An
    interior-point solve started inside converges in far fewer iterations
    than one started outside the new constraints.

    Parameters
    ----------
    A : (k, k) float array
    b : (k,) float array
    z : (n, k) float array
    facets : (n, k+1) bool array
        Constraints that must hold.

    Returns
    -------
    A : (k, k) float array
    b : (k,) float array
    """
    k = A.shape[0]
    H = k + 1
    w = barycentric(A, b, z)
    wmin = float(w[facets].min()) if facets.any() else 1.0
    if wmin >= margin / H:
        return A, b
    s = (1.0 - H * wmin) * (1.0 + margin)
    return A / s, b / s + (1.0 - 1.0 / s) / H


def _facets_pushed(A, b, z, facets, margin=START_MARGIN):
    r"""The simplex ``(A, b)`` with only its violated facets moved out until the pairs hold.

    With barycentric ``w`` and ``c >= 0`` (H,), ``w' = (w + c) / (1 + 1^T c)``
    (``At' = T At`` with ``T = (I + c 1^T) / (1 + 1^T c)``) is again
    barycentric: facet ``h`` moves out by ``c_h`` and a facet with
    ``c_g = 0`` stays where it was, its points as close to it as before
    (relatively). ``c_h = (1 + margin) (-\min_i w_ih)`` for a facet whose
    pairs do not all hold strictly, so a round that adds a few points starts
    from the last solve's point on every other facet instead of a simplex
    enlarged about its centroid (:func:`_strictly_enclosing`), which took the
    barrier far from its last solution (TUNING.md).

    Parameters
    ----------
    A : (k, k) float array
    b : (k,) float array
    z : (n, k) float array
    facets : (n, k+1) bool array
        Constraints that must hold strictly.
    margin : float

    Returns
    -------
    A : (k, k) float array
    b : (k,) float array
    """
    k = A.shape[0]
    H = k + 1
    w = np.where(facets, barycentric(A, b, z), np.inf)
    wmin = w.min(axis=0)  # (H,), inf for a facet without pairs
    c = np.where(wmin <= 0, (1.0 + margin) * -np.minimum(wmin, 0.0) + PUSH_FLOOR, 0.0)
    if not c.any():
        return A, b
    T = (np.eye(H) + np.outer(c, np.ones(H))) / (1.0 + c.sum())
    At = T @ _homogeneous(A, b)
    return At[:k, :k], At[:k, k]


def _extreme_points(z, n_dirs, rng):
    k = z.shape[1]
    dirs = np.vstack([np.eye(k), -np.eye(k), np.ones((1, k)), -np.ones((1, k)),
                      rng.standard_normal((n_dirs, k))])
    proj = z @ dirs.T
    return np.unique(np.concatenate([proj.argmax(axis=0), proj.argmin(axis=0)]))


def enclosing_simplex(z, solve, options=None, outlier_fraction=0.0, tol=ENCLOSURE_TOL,
                      max_rounds=100, add_per_facet=None, near=NEAR, whole_points=False,
                      max_time=None, seed=0, progress=None):
    """Minimum-volume simplex enclosing ``z``, by a growing working set of constraints.

    The working set holds (point, facet) pairs: the constraint
    ``w_ih >= 0`` of point ``i`` and facet ``h``. It starts with every
    facet of a few extreme points; each round solves the MVES on it and adds,
    for every facet, the points that violate that facet most, each with the
    constraints of the facets it violates or is near (``w_ih < near / H``);
    its other constraints are far from active and stay out of the KKT
    system. A point that later leaves through another facet gets that pair
    then. The rounds stop when no point is outside; the result encloses
    every point to ``tol`` whatever the working set. The rounds are loose
    until no point is outside, then strict; a strict round that leaves points
    outside is followed by loose ones again. Each round starts from
    the last simplex with the facets that new pairs violate moved out until
    they hold strictly (:func:`_facets_pushed`: an interior start that keeps
    the other facets where the last solve left them).

    Rounds and times of both round solvers on the benchmark animations are
    in TUNING.md.

    Parameters
    ----------
    z : (N, k) float array
        Flat coordinates.
    solve : callable
        ``solve(problem, x0, loose, lam_g0) -> Result`` (a back-end, e.g.
        IPOPT); ``loose`` is True while the working set grows (a looser
        tolerance is enough there) and False for a strict solve, one that
        may be the last;
        ``lam_g0`` is None in the first round, then the previous round's
        constraint multipliers (zero for new pairs) for a warm start.
    outlier_fraction : float
        Robust variant: discard this fraction of the points farthest (in
        Mahalanobis distance) from their mean before enclosing; 0 = hard MVES.
    tol : float
        A point is outside when a weight is below ``-tol``.
    max_rounds : int
    max_time : float, optional
        Seconds after which no new round starts; with points still outside,
        the simplex is enlarged to enclose them (see ``complete``).
    add_per_facet : int, optional
        Most violating points added per facet and round (default
        ``max(PER_FACET_MIN, PER_ROUND // (k + 1))``).
    near : float
        A point added brings the pairs of every facet with ``w_ih < near / H``
        (and every facet it violates).
    whole_points : bool
        Add every facet of a point instead (the plain point working set):
        more constraints per round, fewer rounds. The pipeline's barrier
        rounds use it, whose iterations cost mostly the Newton matrix's
        factorisation, of a size fixed by H; IPOPT's rounds pay per
        constraint and use the pairs (TUNING.md).
    progress : callable, optional
        ``progress(message)``.

    Returns
    -------
    SimplexResult
    """
    t0 = time.perf_counter()
    z = np.asarray(z, dtype=float)
    N, k = z.shape
    H = k + 1
    # condition the points: centre and whiten (the MVES is affine invariant:
    # with zc = L^{-1} (z - mu), A zc + b = (A L^{-1}) z + (b - A L^{-1} mu))
    mu = z.mean(axis=0)
    C = np.cov((z - mu).T).reshape(k, k)
    C += 1e-12 * max(np.trace(C), 1e-300) * np.eye(k)
    Linv = np.linalg.inv(np.linalg.cholesky(C))
    zc = (z - mu) @ Linv.T
    # the simplex of z is A @ Linv: its log volume is the conditioned one less this
    logdet_linv = float(np.linalg.slogdet(Linv)[1])
    keep = np.arange(N)
    excluded = np.zeros(0, dtype=int)
    if outlier_fraction > 0:
        md = (zc ** 2).sum(axis=1)  # Mahalanobis distance: zc is whitened
        n_out = int(np.floor(outlier_fraction * N))
        order = np.argsort(md)
        keep, excluded = np.sort(order[: N - n_out]), np.sort(order[N - n_out:])
    zk = zc[keep]
    rng = np.random.default_rng(seed)
    first = _extreme_points(zk, max(EXTREME_PER_DIM * k, EXTREME_MIN), rng)
    # a few random points too, so the working set always spans the flat
    first = np.union1d(first, rng.choice(zk.shape[0], min(zk.shape[0], RANDOM_PER_HANDLE * H),
                                           replace=False))
    pairs = np.zeros((zk.shape[0], H), dtype=bool)
    pairs[first] = True
    per_facet = add_per_facet or max(PER_FACET_MIN, PER_ROUND // H)
    A, b = initial_simplex(zk)
    results = []
    loose = True  # grow the working set with loose solves, finish with a strict one
    lam = np.zeros((zk.shape[0], H))  # multipliers of the last solve, per pair (warm start)
    lam_eq = None
    complete, message, n_out = False, f"{max_rounds} rounds", N
    solved_ws, solved_pairs = np.zeros(0, dtype=int), 0
    for rnd in range(max_rounds):
        ws = np.flatnonzero(pairs.any(axis=1))
        sub = pairs[ws]
        A0, b0 = _facets_pushed(A, b, zk[ws], sub)
        prob = mves_problem(zk[ws], A0, b0, facets=sub)
        n_in = int(sub.sum())
        solved_ws, solved_pairs = ws, n_in  # what the report states, whatever comes next
        lam_g0 = None
        if lam_eq is not None:
            lam_g0 = np.concatenate([lam[ws][sub], lam_eq])
        res = solve(prob, prob.x0, loose, lam_g0)
        results.append(res)
        lg = res.multipliers.get("lam_g") if res.multipliers else None
        if lg is not None and lg.size == prob.m:
            lam[:] = 0.0
            rows = np.zeros((ws.size, H))
            rows[sub] = lg[:n_in]
            lam[ws] = rows
            lam_eq = lg[n_in:]
        A_new, b_new = prob.structure.simplex(res.x)
        if np.isfinite(A_new).all() and abs(np.linalg.det(A_new)) > 0:
            A, b = A_new, b_new
        w = barycentric(A, b, zk)
        out = (w < -tol) & ~pairs
        n_out = int(out.any(axis=1).sum())
        if progress:
            progress(f"MVES round {rnd + 1}: {ws.size} points, {n_in} constraints, "
                     f"{res.solver} {res.iterations} iterations"
                     f"{' (a growing round: capped by design)' if loose else ''}, log volume {-np.linalg.slogdet(A)[1] - logdet_linv:.4f}, "
                     f"{n_out} points outside")
        if n_out == 0:
            if loose:
                loose = False
                continue
            complete, message = True, f"every point enclosed after {rnd + 1} rounds"
            break
        if max_time is not None and time.perf_counter() - t0 > max_time:
            message = f"time limit {max_time:g} s"
            break
        # a strict round that left points outside: what it gained on the old working set
        # is lost once they join, so grow again with loose rounds (TUNING.md)
        loose = True
        # the points farthest outside each facet, so that all facets move at once
        for h in range(H):
            cand = np.flatnonzero(out[:, h])
            if cand.size:
                pick = cand[np.argsort(w[cand, h])[:per_facet]]
                if whole_points:
                    pairs[pick] = True
                else:
                    pairs[pick] |= w[pick] < float(near) / H
    if not complete:
        A, b = _strictly_enclosing(A, b, zk, np.ones((zk.shape[0], H), bool),
                                  margin=FINAL_MARGIN)
        if n_out:
            message += (f" with {n_out} points outside: the simplex was enlarged to enclose "
                        "them (not the minimum volume)")
        else:  # the last round grew the set and left no point outside: no strict one ran
            message += (" with every point inside after a growing round, but the strict "
                        "round did not run (not the minimum volume to tol)")
        if progress:
            progress(f"MVES stopped: {message}")
    # undo the conditioning
    A_out = A @ Linv
    b_out = b - A_out @ mu
    corners = simplex_vertices(A_out, b_out)
    weights = barycentric(A_out, b_out, z)
    return SimplexResult(A_out, b_out, corners, weights, results, keep[solved_ws], excluded,
                         time.perf_counter() - t0, complete, message, solved_pairs)
