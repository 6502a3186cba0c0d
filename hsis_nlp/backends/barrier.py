"""A primal-dual barrier method for MVES problems that uses their block structure.

The MVES of :mod:`hsis_nlp.stages.mves` over the rows ``theta_h = [A_h, b_h]``
(h < k) of the simplex map, with ``zh_i = [z_i; 1]``:

.. math:: \\min_\\theta -\\log|\\det A| \\quad \\text{s.t.} \\quad
          w_{ih} = \\theta_h^T \\hat z_i \\ge 0 \\;(h < k), \\quad
          w_{ik} = 1 - \\textstyle\\sum_h \\theta_h^T \\hat z_i \\ge 0

for the (point, facet) pairs of the problem. Each Newton step of the barrier
problem (barrier parameter ``mu``, multipliers ``lam``) solves

.. math:: (\\nabla^2 f + J^T \\Sigma J + \\delta I)\\, d = -(\\nabla f - J^T \\mu / w),
          \\quad \\Sigma = \\mathrm{diag}(\\lambda / w),

and because every constraint touches one row of ``theta`` (or all rows with
the same coefficients), ``J^T Sigma J`` is ``blockdiag(S_h) + 1 1^T (x) S_k``
with ``S_h = sum_i Sigma_ih zh_i zh_i^T``: one (H, N) x (N, H^2) product,
then a dense (kH, kH) Cholesky. IPOPT on the same problem factorises a
sparse KKT system of ``n + 2m`` rows: an order of magnitude slower per
iteration on the pipeline's working sets (TUNING.md).

The method is IPOPT's monotone scheme without the filter: ``mu`` falls when
the barrier problem is solved to ``kappa mu``, steps stop at the fraction
``tau`` of the distance to the boundary, a backtracking (Armijo) search on
the barrier function, and ``delta`` grows until the matrix is positive
definite (``-log|det A|`` is not convex). The pipeline uses it for every
MVES working-set round and hands a final round to IPOPT only when it stops
short of ``tol``. ``Result.optimality`` is the KKT error of the point returned.
"""

import contextlib
import time
from typing import NamedTuple

import numpy as np
from scipy.linalg.lapack import dpotrf, dpotrs

from ..errors import SolverError
from ..problem import MvesPairs
from ..result import Result, Status
from ..threads import blas_threads
from .options import check_options as _check_options

#: every option and its default (see :func:`solve`)
DEFAULTS = {"tol": 1e-8, "mu_init": 1e-2, "kappa": 10.0, "max_iter": 200,
            "max_time": 600.0, "tau_min": 0.99, "mu_warm": False}
#: the option that limits the wall time (seconds)
TIME_OPTION = "max_time"

#: multipliers are kept within [mu / (CLIP w), CLIP mu / w] of the central path (IPOPT's
#: kappa_Sigma safeguard): a multiplier far off it makes the Newton matrix useless
MULTIPLIER_CLIP = 1e10
#: mu falls to max(mu_end, min(MU_FACTOR mu, mu ** MU_POWER)); a linear decrease (power 1):
#: IPOPT's superlinear 1.5 left final rounds crawling along the boundary (see TUNING.md)
MU_FACTOR, MU_POWER = 0.2, 1.0
#: the last mu is tol / max(MU_END_PAIRS, m): the objective is within ~ m mu of the KKT point
MU_END_PAIRS = 10.0
#: with ``mu_warm``, the first mu is the start's mean complementarity, within these bounds:
#: a warm start from a point further along the central path than mu_init need not climb
#: back (see TUNING.md)
WARM_MU_MIN, WARM_MU_MAX = 1e-7, 1e-4
#: Armijo constant of the backtracking search on the barrier function
ARMIJO = 1e-4
#: a step whose barrier function rises by at most ROUNDOFF |phi| passes the Armijo test: the
#: round-off of phi (~ 1e-16 |phi|); without it the final rounds of the pipeline's MVES
#: stalled at a KKT error of ~ 5e-10, halving steps to 1e-8 until the iteration limit
#: (TUNING.md)
ROUNDOFF = 10 * np.finfo(float).eps
#: the line search gives up below this step (numerical trouble)
MIN_STEP = 1e-14
#: LAPACK threads of the Newton matrix's Cholesky factorisation from this order on (the
#: rest of the stage runs BLAS on one thread; see TUNING.md)
FACTOR_THREADS, FACTOR_THREADS_MIN_N = 2, 300
#: most values of the arrays the pair Grams keep through a solve (_facet_rows,
#: _packed_products; 8 bytes each); above, each iteration gathers the rows again
FACET_ROWS_MAX = 8_000_000
#: the pair Grams by one product with the points' packed outer products
#: (:func:`_packed_products`) when at least this fraction of the (point, facet) pairs is in
#: the working set and the (N, H(H+1)/2) array has at most FACET_ROWS_MAX values; else a
#: product per facet over its pairs (TUNING.md)
PACKED_MIN_DENSITY = 0.3
#: inertia correction (IPOPT's): first delta, growth while small / large, decrease, bounds
DELTA_FIRST, DELTA_GROW_SMALL, DELTA_GROW, DELTA_SHRINK = 1e-4, 100.0, 8.0, 3.0
DELTA_MIN, DELTA_MAX = 1e-20, 1e20


def accepts(problem, algorithm=None):
    """True for problems with an :class:`~hsis_nlp.problem.MvesPairs` structure (MVES)."""
    return isinstance(problem.structure, MvesPairs)


def check_options(options, algorithm=None):
    """:data:`DEFAULTS` under ``options``, checked: names, types and usable values."""
    if algorithm:
        raise SolverError(f"barrier takes no algorithm (got barrier:{algorithm})")
    opts = _check_options("barrier", options, DEFAULTS)
    tol, mu0, kappa, tau_min = opts["tol"], opts["mu_init"], opts["kappa"], opts["tau_min"]
    for name, v, ok, what in (("tol", tol, tol > 0, "a positive number"),
                              ("mu_init", mu0, 0 < mu0 < np.inf, "a positive number"),
                              ("kappa", kappa, kappa > 0, "a positive number"),
                              ("tau_min", tau_min, 0 < tau_min < 1, "in (0, 1)"),
                              ("max_iter", opts["max_iter"], opts["max_iter"] >= 0,
                               "a count >= 0")):
        if not ok:  # (NaN fails every comparison)
            raise SolverError(f"barrier: {name} must be {what}, got {v}")
    return opts


def _theta_from_x(x, H):
    """``vec(At)`` (column-major, H x H) -> ``theta`` (k, H), the first k rows of ``At``."""
    return np.asarray(x, dtype=float).reshape(H, H, order="F")[:-1].copy()


def _x_from_theta(theta):
    k, H = theta.shape
    At = np.vstack([theta, np.eye(H)[-1] - theta.sum(axis=0)])
    return At.ravel(order="F")


def solve(problem, options=None, x0=None, algorithm=None, lam_g0=None, lam_x0=None):
    """Solve an MVES problem by the structured barrier method; returns a Result.

    Options: ``tol`` (KKT error at the end, and the bound ``m mu`` on the
    objective's distance to the KKT point for ``m`` pairs),
    ``mu_init``, ``kappa`` (a barrier problem counts as solved when its
    error is below ``kappa mu``), ``max_iter``, ``max_time`` (seconds),
    ``tau_min`` (least fraction to the boundary, in (0, 1)), ``mu_warm``
    (with ``lam_g0``: the first mu is the start's mean complementarity
    ``lam_ih w_ih`` over its pairs with a positive multiplier, clipped to
    [:data:`WARM_MU_MIN`, :data:`WARM_MU_MAX`], instead of ``mu_init``);
    values it cannot work with raise SolverError. ``lam_g0`` (m,) warm-starts the
    multipliers (CasADi's sign: ``-lam`` for the pairs, then the H equality
    multipliers, which are ignored). The Result's multipliers are in the
    same convention as IPOPT's, so either can warm-start the other.
    """
    if not accepts(problem):
        raise SolverError(
            f"barrier: the {problem.stage} problem is not an MVES problem; this back-end "
            "solves MVES problems only (use ipopt or nlopt)"
        )
    opts = check_options(options, algorithm)
    tol, mu0, kappa = opts["tol"], opts["mu_init"], opts["kappa"]
    max_iter, max_time, tau_min = opts["max_iter"], opts["max_time"], opts["tau_min"]
    z, mask = problem.structure.z, problem.structure.facets
    N, k = z.shape
    H = k + 1
    n = k * H
    x0 = problem.x0 if x0 is None else np.asarray(x0, dtype=float).ravel()
    if x0.size != problem.n:
        raise SolverError(f"barrier: x0 has {x0.size} entries, the problem has {problem.n} "
                          f"variables (vec(At), H = {H}); pass a point of this problem")
    if lam_g0 is not None:
        lam_g0 = np.asarray(lam_g0, dtype=float).ravel()
        if lam_g0.size != problem.m:
            raise SolverError(
                f"barrier: lam_g0 has {lam_g0.size} entries, the problem has {problem.m} "
                "constraints (its pairs, then the H equalities); pass this problem's "
                "multipliers or none")
        if not np.isfinite(lam_g0).all():
            raise SolverError("barrier: lam_g0 holds NaN or Inf; pass finite multipliers or none")
    theta = _theta_from_x(x0, H)
    Z = np.column_stack([z, np.ones(N)])
    # the parts of the pair Grams fixed through the solve: the points' packed outer
    # products when most pairs are in, else each facet's rows (unless either is large)
    facet_rows = None
    if mask.mean() >= PACKED_MIN_DENSITY and N * H * (H + 1) // 2 <= FACET_ROWS_MAX:
        facet_rows = _packed_products(Z)
    elif mask.sum() * H <= FACET_ROWS_MAX:
        facet_rows = _facet_rows(Z, mask)
    # every pair in and nothing kept: the sums over all rows, without gathering them
    gram_mask = None if facet_rows is None and mask.all() else mask
    t0 = time.perf_counter()
    pair_idx = np.flatnonzero(mask)  # the pairs' flat indices, in the order of W[mask]

    def at_pairs(v):
        # v[mask] of an (N, H) array: the same values in the same order, by flat indices,
        # which is many times faster than a boolean mask on these shapes (TUNING.md)
        return np.take(v, pair_idx)

    def weights(th):
        U = Z @ th.T
        return np.column_stack([U, 1.0 - U.sum(axis=1)])

    def jt(v):
        # J^T v for pair values v (N, H), zero off the mask: (k, H)
        return (v[:, :k] - v[:, k:]).T @ Z

    def log_barrier(W, wm=None):
        wm = at_pairs(W) if wm is None else wm
        return float(np.log(wm).sum()) if wm.size else 0.0

    def barrier(th, mu):
        # (barrier function, weights, log|det A|): the last two are kept for the next
        # iteration, which then only re-weighs the barrier term for its mu
        W = weights(th)
        wm = at_pairs(W)
        if wm.size and wm.min() <= 0:
            return np.inf, W, -np.inf
        sign, ld = np.linalg.slogdet(th[:, :k])
        if sign == 0 or not np.isfinite(ld):
            return np.inf, W, -np.inf
        return -ld - mu * log_barrier(W, wm), W, ld

    mu = mu0
    if opts["mu_warm"] and lam_g0 is not None:
        mu = _warm_mu(at_pairs(weights(theta)), -lam_g0[: pair_idx.size], mu0)
    phi, W, ld = barrier(theta, mu)
    if not np.isfinite(phi):
        return _result(problem, x0, Status.ERROR, "barrier: the start is not strictly inside "
                       "the constraints (or det A = 0)", 0, t0, opts, [], None)
    Wsafe = np.where(mask, W, 1.0)  # pairs left out may have w <= 0
    if lam_g0 is not None:
        lam = np.zeros((N, H))
        lam[mask] = np.maximum(-lam_g0[: int(mask.sum())], 0.0)
        lam = np.where(mask, np.clip(lam, mu / (MULTIPLIER_CLIP * Wsafe),
                                     MULTIPLIER_CLIP * mu / Wsafe), 0.0)
    else:
        lam = np.where(mask, mu / Wsafe, 0.0)
    # the objective is within sum(lam w) ~ m mu of the barrier problem's: end at m mu <= tol
    mu_end = tol / max(MU_END_PAIRS, float(mask.sum()))
    pattern = _metric_pattern(k, H)
    delta = 0.0
    hist = []
    status, message, it = Status.ITERATION_LIMIT, "iteration limit", 0
    for it in range(1, max_iter + 1):
        Ai = np.linalg.inv(theta[:, :k])
        gf = np.zeros((k, H))
        gf[:, :k] = -Ai.T
        rd = float(np.abs(gf - jt(lam)).max())

        def error(m):
            return max(rd, float(np.abs(at_pairs(lam * W) - m).max()) if pair_idx.size else 0.0)

        E = error(mu)
        while E <= kappa * mu and mu > mu_end:
            mu = max(mu_end, min(MU_FACTOR * mu, mu ** MU_POWER))
            E = error(mu)
        if mu <= mu_end and error(0.0) <= tol:
            status, message = Status.SUCCESS, f"KKT error {error(0.0):.1e} <= tol {tol:g}"
            it -= 1
            break
        if time.perf_counter() - t0 > max_time:
            status, message = Status.TIME_LIMIT, f"time limit {max_time:g} s"
            it -= 1
            break
        phi = -ld - mu * log_barrier(W)
        Wsafe = np.where(mask, W, 1.0)
        sig = np.where(mask, lam / Wsafe, 0.0)
        S = _pair_grams(sig, Z, gram_mask, facet_rows)
        K = _newton_matrix(S, Ai)

        def metric(Ai=Ai):
            # the regulariser ||A^{-1} dA||^2, only when K itself is not positive definite
            return _metric_entries(Ai, pattern)
        L, delta = _regularised_cholesky(K, delta, metric)
        if L is None:
            status, message = Status.NUMERICAL_TROUBLE, "Newton matrix could not be regularised"
            break
        gphi = gf - jt(np.where(mask, mu / Wsafe, 0.0))
        d = _cho_solve(L, -gphi.ravel()).reshape(k, H)
        dU = Z @ d.T
        dW = np.column_stack([dU, -dU.sum(axis=1)])
        dlam = np.where(mask, mu / Wsafe - lam - sig * dW, 0.0)
        tau = max(tau_min, 1.0 - mu)
        a_p = _max_step(at_pairs(W), at_pairs(dW), tau)
        a_d = _max_step(at_pairs(lam), at_pairs(dlam), tau)
        slope = float((gphi * d).sum())
        a = a_p
        while True:
            phi_n, W_n, ld_n = barrier(theta + a * d, mu)
            # Armijo, up to the round-off of phi: near the KKT point the decrease of a
            # Newton step falls below it and the search would halve the step forever
            if phi_n <= phi + ARMIJO * a * slope + ROUNDOFF * abs(phi):
                break
            a /= 2
            if a < MIN_STEP:
                break
        if a < MIN_STEP:
            status, message = Status.NUMERICAL_TROUBLE, "line search failed"
            break
        theta = theta + a * d
        W, ld = W_n, ld_n
        lam = lam + a_d * dlam
        Wsafe = np.where(mask, W, 1.0)
        lam = np.where(mask, np.clip(lam, mu / (MULTIPLIER_CLIP * Wsafe),
                                     MULTIPLIER_CLIP * mu / Wsafe), 0.0)
        hist.append((time.perf_counter() - t0, -ld))
    return _result(problem, _x_from_theta(theta), status, message, it, t0, opts, hist,
                   _multipliers(theta, lam, mask, Z), _kkt_error(theta, lam, mask, Z))


def _warm_mu(w, lam, default):
    """The first mu of a warm start: the mean of ``lam w`` over the pairs with ``lam > 0``
    and ``w > 0``, within [WARM_MU_MIN, WARM_MU_MAX] (``default`` when there are none).

    Parameters
    ----------
    w : (m,) float array
        The start's pair weights.
    lam : (m,) float array
        Their multipliers (the barrier's sign: >= 0).
    """
    c = lam * w
    c = c[(lam > 0) & (w > 0) & np.isfinite(c)]
    if not c.size:
        return default
    return float(np.clip(c.mean(), WARM_MU_MIN, WARM_MU_MAX))


def _newton_matrix(S, Ai):
    """``blockdiag(S_h) + 1 1^T (x) S_k`` plus the Hessian of ``-log|det A|`` (kH, kH).

    Parameters
    ----------
    S : (H, H, H) float array
        The pair Grams (:func:`_pair_grams`).
    Ai : (k, k) float array
        ``A^{-1}``.

    Returns
    -------
    (kH, kH) float array
        Rows and columns ``(h, c)`` of ``theta`` (row-major); the Hessian term
        is ``Ai[c, g] Ai[d, h]`` at ``((h, c), (g, d))`` for ``c, d < k``.
        Stored column-major, the order LAPACK takes, so that a factorisation needs
        no transposing copy.
    """
    k = Ai.shape[0]
    H = k + 1
    KT = np.empty((k * H, k * H))  # K's transpose row-major: K column-major
    T4 = KT.reshape(k, H, k, H)  # T4[g, d, h, c] = K[(h, c), (g, d)]
    # written in place (an einsum into the strided view), then the Grams added: half the
    # time of adding a (k, k, k, k) temporary to a broadcast copy (TUNING.md)
    np.einsum("cg,dh->gdhc", Ai, Ai, out=T4[:, :k, :, :k])
    T4[:, :, :, k] = 0.0
    T4[:, k, :, :k] = 0.0
    T4 += S[k].T[None, :, None, :]
    for h in range(k):
        T4[h, :, h, :] += S[h].T
    return KT.T


def _metric_pattern(k, H):
    """Where the metric of :func:`_metric_entries` has entries: ``((h, c), (g, c))`` for
    ``h, g, c < k`` (``c`` fastest), then the diagonal of the rows of ``b``; (k^3 + k,) rows
    and columns of the Newton matrix."""
    hh, gg, cc = np.meshgrid(np.arange(k), np.arange(k), np.arange(k), indexing="ij")
    b_rows = np.arange(k) * H + k
    return (np.concatenate([(hh * H + cc).ravel(), b_rows]),
            np.concatenate([(gg * H + cc).ravel(), b_rows]))


def _metric_entries(Ai, pattern):
    """The metric ``||A^{-1} dA||^2`` of :func:`_regularised_cholesky` by its entries:
    ``(A^{-T} A^{-1})[h, g]`` at ``((h, c), (g, c))`` for ``h, g, c < k``, and zeros on the
    rest of the diagonal (the rows of ``b``).

    Parameters
    ----------
    Ai : (k, k) float array
        ``A^{-1}``.
    pattern : tuple
        :func:`_metric_pattern` of ``k`` and ``H``.

    Returns
    -------
    rows, cols, values : (k^3 + k,) arrays
        Every diagonal entry once.
    """
    k = Ai.shape[0]
    return pattern[0], pattern[1], np.concatenate([np.repeat((Ai.T @ Ai).ravel(), k),
                                                   np.zeros(k)])


def _facet_rows(Z, mask):
    """Per facet ``h``, the rows of its pairs and ``Z`` at them: the parts of
    :func:`_pair_grams` that stay fixed through a solve (the mask does).

    Parameters
    ----------
    Z : (N, H) float array
    mask : (N, H) bool array

    Returns
    -------
    list of (rows (n_h,) int array, Z[rows] (n_h, H) float array), one per facet
    """
    return [(rows, Z[rows]) for rows in (np.flatnonzero(mask[:, h]) for h in range(Z.shape[1]))]


class _PackedProducts(NamedTuple):
    """The upper triangles of every ``zh_i zh_i^T``: ``P[i, t] = zh_i[r_t] zh_i[c_t]``."""

    P: np.ndarray  # (N, H(H+1)/2)
    r: np.ndarray  # (H(H+1)/2,) row of each entry
    c: np.ndarray  # (H(H+1)/2,) column


def _packed_products(Z):
    """:class:`_PackedProducts` of the rows of ``Z`` (N, H), for :func:`_pair_grams`."""
    r, c = np.triu_indices(Z.shape[1])
    P = Z[:, r]
    P *= Z[:, c]  # in place: one (N, H(H+1)/2) array at a time
    return _PackedProducts(P, r, c)


def _pair_grams(sig, Z, mask=None, facet_rows=None):
    """``S_h = sum_i sig_ih zh_i zh_i^T`` (H, H, H), a product per facet or one in all.

    Parameters
    ----------
    sig : (N, H) float array
        Zero outside ``mask``.
    Z : (N, H) float array
        ``zh_i = [z_i; 1]``.
    mask : (N, H) bool array, optional
        The pairs with ``sig_ih != 0``: each sum runs over its facet's pairs
        only (a working-set point brings the pairs of a few facets).
    facet_rows : list or _PackedProducts, optional
        :func:`_facet_rows` of ``Z`` and ``mask``, or :func:`_packed_products` of ``Z``
        (then every facet's Gram comes from one product, ``sig^T P``, whatever the
        mask), when already computed.
    """
    H = sig.shape[1]
    S = np.empty((H, H, H))
    if isinstance(facet_rows, _PackedProducts):
        upper = sig.T @ facet_rows.P  # (H, H(H+1)/2)
        S[:, facet_rows.r, facet_rows.c] = upper
        S[:, facet_rows.c, facet_rows.r] = upper
        return S
    if mask is None:
        for h in range(H):
            np.dot(Z.T * sig[:, h], Z, out=S[h])
        return S
    for h, (rows, Zr) in enumerate(facet_rows or _facet_rows(Z, mask)):
        np.dot(Zr.T * sig[rows, h], Zr, out=S[h])
    return S


def _metric_with_shift(G, n):
    """``(rows, cols, values)`` of the metric ``G`` (dense (n, n) or already by entries, with
    every diagonal entry), its diagonal shifted by ``1e-12 max |diag G|``: the same values as
    shifting the dense matrix, without (n, n) temporaries."""
    if isinstance(G, tuple):
        rows, cols, values = np.asarray(G[0]), np.asarray(G[1]), np.array(G[2], dtype=float)
    else:
        G = np.asarray(G, dtype=float)
        off = G != 0
        np.fill_diagonal(off, False)
        r, c = np.nonzero(off)
        diag = np.arange(n)
        rows, cols = np.concatenate([r, diag]), np.concatenate([c, diag])
        values = np.concatenate([G[r, c], np.diag(G)])
    on_diag = rows == cols
    shift = 1e-12 * max(float(np.abs(values[on_diag]).max()) if on_diag.any() else 0.0,
                        1e-300)
    values[on_diag] += shift
    return rows, cols, values


def _regularised_cholesky(K, delta, G=None):
    r"""Cholesky factor of ``K + delta G`` with the least ``delta`` tried.

    ``G`` is the metric ``||A^{-1} dA||^2`` of the simplex map: with ``M =
    A^{-1} dA`` the Hessian of ``-log|det A|`` is ``tr(M M)`` and ``tr(M M) +
    tr(M^T M) = ||M + M^T||^2 / 2 >= 0``, so ``K + G`` is positive definite
    whenever the constraint part of ``K`` is and ``delta`` never needs to
    exceed 1 (a few factorisations at most). Without ``G`` the identity is
    used (IPOPT's inertia rule, DELTA_*). ``delta`` starts at a third of the
    last one.

    Parameters
    ----------
    K : (n, n) float array
    delta : float
        The last iteration's ``delta``.
    G : (n, n) float array, ``(rows, cols, values)`` of its nonzero entries with every
        diagonal entry once, or a callable returning either, optional
        A callable is called only when ``K`` itself is not positive definite.

    Returns
    -------
    L : (n, n) float array or None
        Lower triangular; None when ``K`` is not finite or no ``delta`` worked.
    delta : float
    """
    n = K.shape[0]
    if not np.isfinite(K).all():  # a Cholesky routine may return NaN for NaN without failing
        return None, delta
    identity = G is None
    if identity:
        top = DELTA_MAX * max(float(np.abs(np.diag(K)).max()), 1.0)
    else:
        top = 1.0 + 1e-9  # K + G is positive definite (see above) up to round-off
    Gm = None  # (rows, cols, values) of the metric, its diagonal shifted
    d = delta / DELTA_SHRINK if delta >= 3e-8 else 0.0
    while True:
        if d > 0 and Gm is None:
            if identity:
                diag = np.arange(n)
                Gm = (diag, diag, np.ones(n))
            else:
                Gm = _metric_with_shift(G() if callable(G) else G, n)
            at = Gm[1] * n + Gm[0]  # flat indices of the entries in column-major order
        if d > 0:
            # K + d G in the column-major order LAPACK takes (the same values as the dense
            # sum, without its temporaries and the copy the wrapper would make of it)
            Kd = np.array(K, order="F")
            Kd.T.reshape(-1)[at] += d * Gm[2]
        with (blas_threads(FACTOR_THREADS) if n >= FACTOR_THREADS_MIN_N
              else contextlib.nullcontext()):
            if d > 0:
                L, info = dpotrf(Kd, lower=1, clean=1, overwrite_a=1)
            else:
                L, info = dpotrf(K, lower=1, clean=1)
        if info == 0 and np.isfinite(np.diag(L)).all():
            return L, d
        if d >= top:
            break
        d = min(max(30.0 * d, DELTA_FIRST), top)
    if identity:
        return None, delta
    # round-off at delta = 1: the identity rule as the last resort
    KG = K.copy()
    KG[Gm[0], Gm[1]] += Gm[2]
    return _regularised_cholesky(KG, 0.0, None)


def _cho_solve(L, r):
    """``x`` with ``L L^T x = r`` for the lower Cholesky factor ``L`` (n, n), ``r`` (n,)."""
    x, info = dpotrs(L, r, lower=1)
    assert info == 0, info  # only an argument error sets it
    return x


def _max_step(v, dv, tau):
    """Largest ``a <= 1`` with ``v + a dv >= (1 - tau) v``."""
    neg = dv < 0
    if not neg.any():
        return 1.0
    return min(1.0, tau * float((-v[neg] / dv[neg]).min()))


def _multipliers(theta, lam, mask, Z):
    """IPOPT-convention ``lam_g``: ``-lam`` of the pairs, then the equality multipliers.

    Stationarity in ``At`` with ``L = f + lam_g^T g``: the multiplier of
    ``sum_r At[r, c] = e_c`` is ``nu_c = (sum_i lam_ir zh_i)_c + [At^{-T}]_{rc}``
    for any row ``r``; the last row is used.
    """
    k, H = theta.shape
    At = np.vstack([theta, np.eye(H)[-1] - theta.sum(axis=0)])
    G = -np.linalg.inv(At).T
    nu = (lam.T @ Z)[k] - G[k]
    return {"lam_g": np.concatenate([-lam[mask], nu]), "lam_x": np.zeros(H * H)}


def _kkt_error(theta, lam, mask, Z):
    """KKT error at ``(theta, lam)``: ``max(|grad f - J^T lam|, |lam w|)``, the stopping test's."""
    k, H = theta.shape
    Ai = np.linalg.inv(theta[:, :k])
    gf = np.zeros((k, H))
    gf[:, :k] = -Ai.T
    U = Z @ theta.T
    W = np.column_stack([U, 1.0 - U.sum(axis=1)])
    rd = float(np.abs(gf - (lam[:, :k] - lam[:, k:]).T @ Z).max())
    return max(rd, float(np.abs((lam * W)[mask]).max()) if mask.any() else 0.0)


def _result(problem, x, status, message, it, t0, opts, hist, multipliers, optimality=None):
    return Result.at(
        problem, x, status, "barrier",
        native_status=status.value,
        message=message,
        iterations=it,
        evaluations=it,
        gradient_evaluations=it,
        seconds=time.perf_counter() - t0,
        options=opts,
        history=hist,
        multipliers=multipliers or {},
        optimality=optimality,
    )
