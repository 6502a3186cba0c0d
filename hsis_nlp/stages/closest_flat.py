"""Stage 2: the closest (H-1)-flat, a CasADi NLP with z eliminated in closed form.

.. math::

    E(p, B) = \\sum_i \\min_z \\| V_i (p + B z) - y_i \\|^2
            = \\sum_i \\| (I - \\Pi_i)(V_i p - y_i) \\|^2,
    \\qquad \\Pi_i = M_i (M_i^T M_i)^{-1} M_i^T,\\; M_i = V_i B

(variable projection). The gauge (any change of basis of B, any shift of p
along B) is fixed by a linear chart of the Grassmannian: ``H-1`` rows ``J``
of ``B`` (the best-conditioned rows of the initial basis, by pivoted QR)
are pinned to the identity and ``p[J] = 0``; the decision vector is the
remaining entries ``[p_free, B_free]`` (column-major), ``(12P-H+1) H``
values, unconstrained. The per-vertex term is one SX Function summed over
the vertices, so the expression graph does not grow with N; where a C
compiler is found the sum and its gradient run as compiled C
(:func:`flat_objective`).
"""

import casadi as ca
import numpy as np
import scipy.linalg

from ..bilinear import flat_coordinates, orthonormal_gauge, reconstruct
from ..errors import ProblemError
from ..principal_directions import principal_directions
from ..problem import BilinearLSQ, Block, Problem
from .per_vertex import homogeneous, stacked_positions


def pca_flat(x, n_handles, weights=None, method="auto", block_bytes=None):
    r"""Initial flat from (weighted) PCA of the Stage-1 transformations.

    .. math:: p = \frac{\sum_i \omega_i x_i}{\sum_i \omega_i}, \qquad
              B = \text{leading } H-1 \text{ right singular vectors of }
              [\sqrt{\omega_i} (x_i - p)]_i

    computed by :func:`hsis_nlp.principal_directions.principal_directions`
    from the (12P, 12P) or (N, N) Gram matrix accumulated a block at a time,
    or on large data by block subspace iteration (no centred copy of ``x``,
    no full SVD).

    Parameters
    ----------
    x : (N, 12P) float array
        Per-vertex transformations.
    n_handles : int
        H; the flat has dimension H-1.
    weights : (N,) float array, optional
        Per-vertex confidence (e.g. the inverse ring residual); default equal.
    method : {"auto", "covariance", "gram", "subspace", "svd"}
        See :func:`~hsis_nlp.principal_directions.principal_directions`.
    block_bytes : int, optional
        Bytes of the centred block formed at a time.

    Returns
    -------
    (12P, H) float array
        ``[p, B]``.
    """
    mean, B = principal_directions(x, int(n_handles) - 1, weights=weights, method=method,
                                   block_bytes=block_bytes)
    return np.column_stack([mean, B])


#: floor of the ring residual in the PCA confidence, relative to the median residual:
#: keeps exactly fitted rings (r = 0) from taking all the weight (see TUNING.md)
CONFIDENCE_FLOOR = 1e-3


def initial_flat(per_vertex, n_handles, method="auto"):
    r"""The start of the closest flat: PCA weighted by how well each ring was fitted.

    .. math:: \omega_i = \frac{1}{r_i + 10^{-3}\,\mathrm{median}(r) + 10^{-15}}

    with ``r_i`` the RMS residual of vertex ``i``'s ring fit (Stage 1), then
    :func:`pca_flat` of the Stage-1 transformations with these weights. The
    pipeline and the recipes (:mod:`hsis_nlp.problem_file`) both start here.

    Parameters
    ----------
    per_vertex : PerVertexTransforms
        Stage 1's result (``x`` (N, 12P), ``residual`` (N,)).
    n_handles : int
        H.
    method : str
        :func:`pca_flat`'s method.

    Returns
    -------
    (12P, H) float array
        ``[p, B]``.
    """
    r = per_vertex.residual
    conf = 1.0 / (r + CONFIDENCE_FLOOR * float(np.median(r)) + 1e-15)
    return pca_flat(per_vertex.x, int(n_handles), weights=conf, method=method)


class FlatChart:
    """Linear chart of the flats near an initial ``[p, B]``.

    Parameters
    ----------
    W0 : (12P, H) float array
        ``[p, B]`` of the flat the chart is centred on.
    """

    def __init__(self, W0):
        W0 = np.asarray(W0, dtype=float)
        self.n_rows, self.H = W0.shape
        k = self.H - 1
        _, _, piv = scipy.linalg.qr(W0[:, 1:].T, pivoting=True, mode="economic")
        self.pinned = np.sort(piv[:k])
        free = np.ones(self.n_rows, bool)
        free[self.pinned] = False
        self.free = np.where(free)[0]

    @property
    def n(self):
        """Number of chart coordinates, ``(12P - H + 1) H``."""
        return self.free.size * self.H

    def to_x(self, W):
        """Chart coordinates of the flat ``[p, B]`` (any gauge). (12P, H) -> (n,)."""
        W = np.asarray(W, dtype=float)
        B = W[:, 1:]
        BJ = B[self.pinned]
        if np.linalg.cond(BJ) > 1e12:
            raise ProblemError(
                "closest flat: the flat is outside the chart (its pinned rows are "
                "singular); rebuild the problem from this flat"
            )
        B2 = np.linalg.solve(BJ.T, B.T).T
        p2 = W[:, 0] - B2 @ W[self.pinned, 0]
        return np.column_stack([p2, B2])[self.free].ravel(order="F")

    def to_W(self, x):
        """``[p, B]`` (12P, H) of chart coordinates ``x`` (n,)."""
        W = np.zeros((self.n_rows, self.H))
        W[self.free] = np.asarray(x, dtype=float).reshape(self.free.size, self.H, order="F")
        W[self.pinned, 1:] = np.eye(self.H - 1)
        return W

    def to_W_symbolic(self, x):
        """The same map on a CasADi symbol (linear: a selection plus a constant)."""
        nf = self.free.size
        S = ca.DM(ca.Sparsity.triplet(self.n_rows, nf, list(self.free), list(range(nf))),
                  np.ones(nf))
        C = np.zeros((self.n_rows, self.H))
        C[self.pinned, 1:] = np.eye(self.H - 1)
        return ca.mtimes(S, ca.reshape(x, nf, self.H)) + ca.DM(C)


def _cholesky_solve(S, b):
    """``S^{-1} b`` for a symmetric positive definite SX matrix ``S`` (k, k), by Cholesky.

    Written out (``S = L L^T``, then two triangular solves): a third of the
    operations of CasADi's symbolic QR in ``ca.solve`` for k = 9 (TUNING.md).
    """
    k = S.shape[0]
    L = [[None] * k for _ in range(k)]
    for j in range(k):
        d = S[j, j]
        for m in range(j):
            d = d - L[j][m] * L[j][m]
        L[j][j] = ca.sqrt(d)
        for i in range(j + 1, k):
            t = S[i, j]
            for m in range(j):
                t = t - L[i][m] * L[j][m]
            L[i][j] = t / L[j][j]
    u = [None] * k
    for i in range(k):
        t = b[i]
        for m in range(i):
            t = t - L[i][m] * u[m]
        u[i] = t / L[i][i]
    z = [None] * k
    for i in reversed(range(k)):
        t = u[i]
        for m in range(i + 1, k):
            t = t - L[m][i] * z[m]
        z[i] = t / L[i][i]
    return ca.vertcat(*z)


def _vertex_term_of_g(P3, H, ridge):
    """SX Function: (g = vec(V_i W) (3P*H,), y_i (3P,)) -> squared distance to the flat.

    .. math::

        M = G_i[:, 1:], \\quad r = G_i[:, 0] - y_i, \\quad
        z = -(M^T M + \\rho\\,\\mathrm{tr}(M^T M) I)^{-1} M^T r, \\quad
        e_i = \\| r + M z \\|^2

    ``M^T M`` is formed once per pair of columns and solved by Cholesky.
    """
    g = ca.SX.sym("g", P3 * H)
    y = ca.SX.sym("y", P3)
    G = ca.reshape(g, P3, H)
    M = G[:, 1:]
    r = G[:, 0] - y
    k = H - 1
    S = ca.SX(k, k)
    for a in range(k):
        for b in range(a, k):
            v = ca.dot(M[:, a], M[:, b])
            S[a, b] = v
            S[b, a] = v
    Mtr = ca.mtimes(M.T, r)
    z = -_cholesky_solve(S + ridge * ca.trace(S) * ca.SX.eye(k), Mtr)
    res = r + ca.mtimes(M, z)
    return ca.Function("flat_term_g", [g, y], [ca.sumsqr(res)])


def _vertex_term(P3, H, ridge):
    """SX Function: (vb_i (4,), y_i (3P,), vec(W) (12P*H,)) -> squared distance to the flat.

    :func:`_vertex_term_of_g` of ``G_i = V_i W``,
    ``G_i[r, h] = sum_c W[4r + c, h] vb_i[c]``, formed inside the term so
    that ``W`` is one input shared by every vertex (the compiled sum).
    """
    vb = ca.SX.sym("vb", 4)
    y = ca.SX.sym("y", P3)
    w = ca.SX.sym("w", 4 * P3 * H)
    Wm = ca.reshape(w, 4 * P3, H)
    G = ca.vertcat(*[ca.mtimes(vb.T, Wm[4 * r:4 * r + 4, :]) for r in range(P3)])
    return ca.Function("flat_term", [vb, y, w], [_vertex_term_of_g(P3, H, ridge)(ca.vec(G), y)])


def flat_objective(w, vb, Y, n_handles, ridge, parallel="serial", compile=True):
    """The closest flat's objective :math:`E = \\sum_i e_i` as a CasADi expression of ``vec(W)``.

    Compiled to C where a compiler is found (:func:`hsis_nlp.compiled.summed_map`:
    the per-vertex term and its reverse derivative generated by CasADi, the
    sum over the vertices a C loop; cached under ``$HSIS_CACHE/compiled``),
    else the same term mapped by CasADi over the columns of ``G^T = (V_i W)_i``
    (the sum as the map's reduction), with a warning. Both evaluate the same
    SX term (:func:`_vertex_term_of_g`).

    Parameters
    ----------
    w : casadi.MX, (12P*H, 1)
        ``vec(W)``, column-major.
    vb : (N, 4) float array
    Y : (N, 3P) float array
    n_handles : int
    ridge : float
    parallel : str
        CasADi map parallelisation of the plain expression.
    compile : bool
        False: the plain expression, without a warning.

    Returns
    -------
    (casadi.MX, dict)
        The objective and how it is evaluated (``evaluation``:
        ``"compiled"`` or ``"plain"``, and why).
    """
    import warnings

    from .. import compiled

    N, P3 = Y.shape
    H = int(n_handles)
    info = {"evaluation": "plain", "reason": "compilation not asked for"}
    if compile:
        summed, info = compiled.summed_map(_vertex_term(P3, H, ridge), N, [2], "hsis_flat")
        if summed is not None:
            return summed(w, ca.DM(np.ascontiguousarray(vb).ravel()),
                          ca.DM(np.ascontiguousarray(Y).ravel())), info
        warnings.warn(
            f"closest flat: the CasADi objective is not compiled ({info['reason']}); IPOPT "
            "and nlopt evaluate it through CasADi's virtual machine, several times slower "
            "(set HSIS_CC to a C compiler)", stacklevel=2)
    # G_all^T (3P*H, N): column i is vec(V_i W) (column-major over (r, h)); CasADi's map
    # with W shared (reduce_in) would copy W once per vertex and build slowly (TUNING.md)
    GT = ca.mtimes(ca.reshape(w, 4, P3 * H).T, ca.DM(vb.T))
    mapped = _vertex_term_of_g(P3, H, ridge).map("flat_terms", parallel, N, [], [0])
    return mapped(GT, ca.DM(Y.T)), info


#: estimated seconds of the exact-Hessian build (:func:`exact_hessian_seconds`) from which
#: the problem recommends IPOPT's limited-memory Hessian, and an exact one asked for
#: anyway is announced by a warning (TUNING.md)
EXACT_HESSIAN_SLOW_SECONDS = 5.0
#: coefficients of :func:`exact_hessian_seconds`, fitted to benchmarks/flat_exact_hessian.py
#: (results/flat-exact-hessian.md; TUNING.md)
EXACT_HESSIAN_COST = (1.7e-7, 6.0e-7)


def exact_hessian_seconds(n, n_vertices):
    r"""A rough estimate of the seconds CasADi takes to build the flat's exact Hessian.

    .. math:: t \approx a\, n^3 + b\, n^2 N

    with ``(a, b)`` = :data:`EXACT_HESSIAN_COST`, a fit of the build times
    measured on synthetic flats (``benchmarks/flat_exact_hessian.py``): the
    cost grows faster than ``n^2`` with the variables and about linearly
    with the vertex count ``N``.

    Parameters
    ----------
    n : int
        Variables of the problem.
    n_vertices : int
        N.

    Returns
    -------
    float
    """
    a, b = EXACT_HESSIAN_COST
    return a * float(n) ** 3 + b * float(n) ** 2 * float(n_vertices)


def recommended_options(n, n_vertices):
    """The back-end options a closest-flat problem of this size recommends.

    IPOPT's ``hessian_approximation=limited-memory`` where CasADi's exact
    Hessian would be slow to build (:func:`exact_hessian_seconds` at least
    :data:`EXACT_HESSIAN_SLOW_SECONDS`); below that, nothing: IPOPT's exact
    Hessian then costs little to build and converges in far fewer
    iterations than its limited-memory one (TUNING.md).

    Parameters
    ----------
    n : int
        Variables of the problem.
    n_vertices : int
        N.

    Returns
    -------
    dict
        ``{"ipopt": {"hessian_approximation": "limited-memory"}}`` or ``{}``.
    """
    if exact_hessian_seconds(n, n_vertices) >= EXACT_HESSIAN_SLOW_SECONDS:
        return {"ipopt": {"hessian_approximation": "limited-memory"}}
    return {}


def warn_slow_exact_hessian(n, n_vertices):
    """Warn, before the build starts, when the exact Hessian of this flat is slow to build.

    The build is native CasADi code before IPOPT's first iteration: IPOPT's
    ``max_wall_time`` (``--time-limit``) does not bound it; Ctrl-C stops it.
    """
    import warnings

    est = exact_hessian_seconds(n, n_vertices)
    if est < EXACT_HESSIAN_SLOW_SECONDS:
        return
    warnings.warn(
        f"closest flat: building CasADi's exact Hessian of this problem ({n} variables, "
        f"{n_vertices} vertices) takes about {_duration(est)} (estimated), before IPOPT "
        "starts and not bounded by its time limit (max_wall_time, --time-limit); Ctrl-C "
        "stops it. hessian_approximation=limited-memory, the option this problem recommends, "
        "needs no Hessian", stacklevel=3)


def _duration(seconds):
    if seconds < 120:
        return f"{seconds:.0f} s"
    if seconds < 7200:
        return f"{seconds / 60:.0f} minutes"
    return f"{seconds / 3600:.0f} hours"


def closest_flat_problem(rest, poses, n_handles, W0, ridge=1e-12, parallel="serial",
                         compile=True):
    """Build the closest-flat NLP.

    Parameters
    ----------
    rest : (N, 3) float array
        Rest positions (normalised).
    poses : (P, N, 3) float array
        Deformed positions (normalised the same way).
    n_handles : int
        H >= 2; the flat has dimension H-1.
    W0 : (12P, H) float array
        Initial flat ``[p, B]`` (e.g. :func:`pca_flat`); also centres the chart.
    ridge : float
        Relative ridge on each ``M_i^T M_i`` (keeps degenerate vertices finite).
    parallel : str
        CasADi map parallelisation of the plain objective, ``"serial"`` or ``"thread"``.
    compile : bool
        Compile the CasADi objective to C (:func:`flat_objective`) where a
        compiler is found; False: CasADi's own evaluation. Not stored in
        saved problems (it changes how, not what, is evaluated).

    Returns
    -------
    Problem
        stage ``"closest_flat"``; ``x`` = chart coordinates; blocks ``p_free``,
        ``B_free``; metrics give ``e_rms`` (normalised units, as the
        evaluator) and ``energy``. ``problem.structure`` is its
        :class:`~hsis_nlp.problem.BilinearLSQ` form (the alternating
        back-end's), whose ``to_W`` converts a point to ``[p, B]``.
        ``recommended_options`` (:func:`recommended_options`) give IPOPT a
        limited-memory Hessian where the exact one is slow to build; an
        exact Hessian is CasADi's own, built on first use, with a warning
        first where that is slow (:func:`warn_slow_exact_hessian`).
    """
    rest = np.asarray(rest, dtype=float)
    poses = np.asarray(poses, dtype=float)
    P, N, _ = poses.shape
    H = int(n_handles)
    W0 = np.asarray(W0, dtype=float)
    if W0.shape != (12 * P, H):
        raise ProblemError(
            f"closest flat: W0 must be (12P, H) = ({12 * P}, {H}), got {W0.shape}"
        )
    if H < 2:
        raise ProblemError(f"closest flat: n_handles must be >= 2, got {H}")
    if isinstance(ridge, bool) or not isinstance(ridge, (int, float, np.number)) \
            or not 0 <= ridge < np.inf:
        raise ProblemError(f"closest flat: ridge must be a finite number >= 0 (default 1e-12), "
                           f"got {ridge!r}")
    if parallel not in ("serial", "thread"):
        raise ProblemError(f"closest flat: parallel must be 'serial' or 'thread', "
                           f"got {parallel!r}")
    vb = homogeneous(rest)
    Y = stacked_positions(poses)
    P3 = 3 * P
    chart = FlatChart(W0)
    x = ca.MX.sym("x", chart.n)

    def objective():
        f, info = flat_objective(ca.vec(chart.to_W_symbolic(x)), vb, Y, H, ridge, parallel,
                                 compile=compile)
        prob.evaluation = info
        return f

    def hess_lag():
        # CasADi's own Hessian of the plain expression of the same term (the compiled
        # objective has first derivatives only); IPOPT asks for it with an exact Hessian
        warn_slow_exact_hessian(chart.n, N)
        fp, _ = flat_objective(ca.vec(chart.to_W_symbolic(x)), vb, Y, H, ridge, parallel,
                               compile=False)
        lam_f, lam_g, p = ca.MX.sym("lam_f"), ca.MX.sym("lam_g", 0), ca.MX.sym("p", 0)
        return ca.Function("flat_hess_lag", [x, p, lam_f, lam_g],
                           [ca.triu(ca.hessian(lam_f * fp, x)[0])],
                           ["x", "p", "lam_f", "lam_g"], ["triu_hess_gamma_x_x"])
    nf = chart.free.size
    blocks = {
        "p_free": Block(0, nf, (nf,)),
        "B_free": Block(nf, chart.n, (nf, H - 1)),
    }

    def metrics(xv):
        Wv = chart.to_W(xv)
        z, _ = flat_coordinates(Wv, vb, Y)
        C = np.column_stack([np.ones(N), z])
        rec = reconstruct(Wv, C, vb)
        return {"energy": float(((rec - Y) ** 2).sum()),
                "e_rms": _e_rms_normalised(poses, rec.reshape(N, P, 3).transpose(1, 0, 2))}

    prob = Problem(
        stage="closest_flat",
        x=x,
        f=objective,  # built on first use
        g=None,
        lbx=None,
        ubx=None,
        lbg=None,
        ubg=None,
        x0=chart.to_x(W0),
        blocks=blocks,
        inputs={"rest": rest, "poses": poses, "W0": W0},
        options={"n_handles": H, "ridge": ridge},
        metrics=metrics,
        name=f"H={H}",
        numeric_f=lambda xv: _energy(chart.to_W(xv), vb, Y, ridge),
        hess_lag=hess_lag,
        structure=BilinearLSQ(vb=vb, Y=Y, n_handles=H, chart=chart),
        recommended_options=recommended_options(chart.n, N),
    )
    return prob


def _energy(W, vb, Y, ridge):
    """``E(p, B)`` from explicit residuals (the Gram-matrix energies of the ALS kernels
    lose about 1e-9 of it), in the flat's orthonormal gauge (timings in TUNING.md)."""
    Wq = orthonormal_gauge(W)[0]
    z, _ = flat_coordinates(Wq, vb, Y, ridge=ridge)
    rec = reconstruct(Wq, np.column_stack([np.ones(len(z)), z]), vb)
    return float(((rec - Y) ** 2).sum())


def _e_rms_normalised(gt, rec):
    """E_RMS of positions already in normalised units (per-pose centring, x1000)."""
    a = gt - gt.mean(axis=1, keepdims=True)
    b = rec - rec.mean(axis=1, keepdims=True)
    return float(1000.0 * np.linalg.norm(a - b) / np.sqrt(a.size))
