"""Variable projection for the closest flat: quasi-Newton or Gauss-Newton on the reduced problem.

The flat ``W = [p, B]`` (12P, H) is the only unknown; each vertex's
coordinates ``z_i`` are eliminated in closed form (variable projection,
Golub-Pereyra; Ruhe-Wedin; Okatani-Deguchi's damped Wiberg). With
``G = W.reshape(3P, 4H)`` and ``K_i = vbar_i (x) [1; z_i]`` (4H,), vertex
``i``'s residual is ``r_i = G K_i - y_i``, its Jacobian in ``z_i`` is
``M_i = V_i B`` (3P, H-1), and

.. math::

    E(W) = \\sum_i \\|r_i\\|^2, \\qquad \\tfrac12 \\nabla E = g = \\sum_i r_i K_i^T
         = G S - Y^T K^T, \\qquad S = \\sum_i K_i K_i^T \\; (4H \\times 4H),

the gradient by the envelope theorem (``z_i`` optimal). ``S`` is the ALS
normal matrix: an ALS handle half-step is ``G - g S^{-1}``, and it lowers
``E`` (at fixed ``z``) by exactly ``g \\cdot g S^{-1}``. Both methods here
use ``S`` as their metric:

- ``method="lbfgs"`` (default): limited-memory BFGS on the reduced
  function, the initial inverse Hessian of every two-loop recursion being
  ``S^{-1}`` (so its first step is an ALS step), with a backtracking Armijo
  line search; each iteration costs one flat solve per trial point (the
  gradient only at the accepted one). The default keeps one curvature pair
  (``memory=1``): ``S`` changes from point to point, and older pairs,
  measured in an older metric, slowed it down (TUNING.md).
- ``method="gauss-newton"``: Levenberg-Marquardt on the reduced problem.
  Eliminating ``z`` from the joint Gauss-Newton system leaves, on ``dG``,
  ``A(dG) = sum_i (I - Pi_i)(dG K_i) K_i^T``, ``Pi_i`` the projector on the
  columns of ``M_i``: 3P copies of ``S`` less a rank-(H-1) projection per
  vertex. Each step solves ``(A + lambda S)(dG) = -g`` by conjugate
  gradients preconditioned with ``(1 + lambda) S``, matrix-free (four
  (3P, 4H) x (4H, N) products per CG iteration).

The gauge (a change of basis of ``B``, a shift of ``p`` along ``B``) is the
null space of the reduced problem: ``W`` is held in the orthonormal gauge
(``B^T B = I``, ``B^T p = 0``), steps are kept in ``{dW : B^T dW = 0}`` and
``W`` is re-orthonormalised after each one.

Stopping rule, the optimality measure (``Result.optimality``):

.. math:: \\theta = \\frac{g \\cdot g S^{-1}}{E},

the relative decrease of ``E`` that one more ALS handle half-step would
give at the current coordinates (zero exactly at a stationary point,
invariant to the gauge and to the scale of the data). The solve succeeds
when ``theta < tol``, or when a line search fails where one more ALS
half-step would lower ``E`` by less than ``E``'s own rounding error. The
back-end starts with ALS sweeps on a subsample of the vertices
(``als_warmup_iter``, ``als_warmup_fraction``), which are cheap and cover
the first, steep part, then (L-BFGS only) up to ``sub_iter`` L-BFGS
iterations on the same subsample, each costing about that fraction of a
full one, and up to ``mid_iter`` on a subsample twice that size which
holds it, before the iterations on every vertex. Where that subsample holds
at least ``chunk_values`` values of the poses, up to ``chunk_iter`` L-BFGS
iterations on disjoint chunks of about ``chunk_fraction`` of the vertices
that together hold them all (fewer where a chunk would be too small), taken
in turn, replace those two phases: no fixed sample's own optimum pulls the
flat, so the samples can be smaller (:func:`chunk_count`). Every phase works on the
data's principal coordinates when some directions of the poses hold
almost none of the energy (``principal_rtol``,
:func:`~hsis_nlp.bilinear.principal_coordinates`), and the result is
judged, and if need be finished, on all the data.
"""

import time

import numpy as np

from ..bilinear import PRINCIPAL_ACCEPT, PRINCIPAL_RTOL, _augmented_gram, _flat_solve, \
    _kron_rows, _normal_terms, _packed_layout, _packed_schur_solve
from ..flat_data import MIN_PART_VERTICES, PARTS, FlatData, total_energy
from ..errors import SolverError
from ..problem import BilinearLSQ
from ..result import Result, Status
from .options import check_nonnegative, check_options as _check_options

DEFAULTS = {"method": "lbfgs", "max_iter": 3000, "tol": 1e-6, "max_time": 600.0,
            "memory": 1, "als_warmup_iter": 50, "als_warmup_fraction": 0.25,
            "warmup_min_vertices": 1000, "seed": 0, "sub_iter": 400, "mid_iter": 0,
            "chunk_values": 0, "chunk_fraction": 0.1, "chunk_every": 50, "chunk_iter": 1200,
            "cg_max_iter": 50,
            "cg_tol": 0.1,
            "lambda_init": 1e-3, "principal_rtol": PRINCIPAL_RTOL}
#: the option that limits the wall time (seconds)
TIME_OPTION = "max_time"
METHODS = ("lbfgs", "gauss-newton")
#: relative ridge on each M_i^T M_i (as the closest-flat problem's)
RIDGE = 1e-12
#: a failed line search where one more ALS half-step would lower E by at most
#: ROUNDING x sum ||y_i||^2 is convergence: E's rounding error (each vertex's energy a
#: Schur complement, a difference of terms of size ||y_i||^2) hides any decrease left
ROUNDING = 1e3 * np.finfo(float).eps
#: Armijo constant and the smallest step of the backtracking line search
ARMIJO, MIN_STEP = 1e-4, 1e-10


def accepts(problem, algorithm=None):
    """True for problems with a :class:`~hsis_nlp.problem.BilinearLSQ` structure (closest flats)."""
    return isinstance(problem.structure, BilinearLSQ)


def check_options(options, algorithm=None):
    """The options merged over :data:`DEFAULTS`, each checked; SolverError names a bad one.

    Names and types by the back-ends' common rule
    (:func:`~hsis_nlp.backends.options.check_options`: command-line text
    converted, an integral float such as ``1.3e6`` taken as an integer),
    then the ranges.
    """
    opts = _check_options("varpro", options, DEFAULTS)
    check_nonnegative("varpro", opts, DEFAULTS)
    if opts["method"] not in METHODS:
        raise SolverError(f"varpro: method must be one of {', '.join(METHODS)}, "
                          f"got {opts['method']!r}")
    if not 0.0 <= opts["als_warmup_fraction"] <= 1.0:
        raise SolverError("varpro: als_warmup_fraction must be in [0, 1], got "
                          f"{opts['als_warmup_fraction']!r}")
    if not 0.0 < opts["chunk_fraction"] < 1.0:
        raise SolverError("varpro: chunk_fraction must be in (0, 1), got "
                          f"{opts['chunk_fraction']!r}")
    if opts["chunk_every"] < 1:
        raise SolverError(f"varpro: chunk_every must be >= 1, got {opts['chunk_every']!r}")
    if opts["method"] == "lbfgs" and opts["memory"] < 1:
        raise SolverError(f"varpro: memory must be >= 1 for lbfgs, got {opts['memory']!r}")
    return opts


def orthonormal_flat(W):
    """The same flat as ``W = [p, B]`` (12P, H) with ``B^T B = I``, ``B^T p = 0``.

    ``B = Q R`` with ``diag(R) > 0``, so nearby flats get nearby bases (no
    sign flips); ``p`` loses its component along ``Q``. (12P, H) float array.
    """
    Q, R = np.linalg.qr(W[:, 1:])
    sign = np.where(np.diag(R) < 0, -1.0, 1.0)
    Q = Q * sign
    return np.column_stack([W[:, 0] - Q @ (Q.T @ W[:, 0]), Q])


class _Point:
    """The reduced problem at one flat ``W`` (orthonormal gauge): E, g, S and the GN operator.

    Parameters
    ----------
    W : (12P, H) float array
    data : FlatData
        The rest and deformed positions (in parts: :mod:`hsis_nlp.flat_data`).
    hessian : bool
        Keep what the Gauss-Newton operator needs (the per-vertex ``M_i^T M_i``).
    solved : tuple, optional
        :func:`_solved` at ``W`` when already computed.
    tail : float
        Energy added to ``E`` (the part principal coordinates leave out).
    """

    def __init__(self, W, data, hessian=False, solved=None, tail=0.0):
        self.W = W
        self.tail = tail
        H = W.shape[1]
        self.H, self.k = H, H - 1
        self.G = W.reshape(-1, 4 * H)
        self.B = W[:, 1:]
        self.vbT = data.cst.vbT
        if solved is None or (hessian and self.k):
            solved = _solved(W, data, hessian, tail)
        rows, energy, Minv = solved
        self.energy = energy
        if hessian:  # the Gauss-Newton operator needs K itself (4H, N)
            if self.k:
                self.Minv = Minv
            CT = np.concatenate([r[:H] for r in rows], axis=1)  # (H, N): rows [1, z]
            self.K = _kron_rows(self.vbT, CT)
            self.S, KY = _normal_terms(self.K, data.Y)
        else:  # each part's share side by side
            self.S, KY = data.normal_terms(rows)
        # sum_i r_i K_i^T = G S - Y^T K^T, r_i = G K_i - y_i, without the (3P, N) residuals
        # (cancellation grows as g -> 0, harmless down to tiny optimality: see TUNING.md)
        self.g = self.project(self.G @ self.S - KY.T)
        S = self.S
        self.Sinv = np.linalg.inv(S + (1e-14 * np.trace(S) / S.shape[0]) * np.eye(S.shape[0]))

    def project(self, dG):
        """The part of ``dG`` (3P, 4H) orthogonal to the gauge orbit, ``dW - B (B^T dW)``."""
        dW = dG.reshape(-1, self.H)
        return (dW - self.B @ (self.B.T @ dW)).reshape(dG.shape)

    def precondition(self, dG):
        """``dG S^{-1}``, projected (the ALS step of a gradient)."""
        return self.project(dG @ self.Sinv)

    @property
    def optimality(self):
        """``theta = g . g S^{-1} / E``: the relative decrease of one more ALS half-step."""
        return float(np.vdot(self.g, self.g @ self.Sinv)) / max(self.energy, 1e-300)

    def gauss_newton(self, dG):
        """``A(dG)`` (3P, 4H): the reduced Gauss-Newton operator, projected."""
        H = self.H
        U = dG @ self.K  # (3P, N): dG K_i
        T = (self.G.T @ U).reshape(4, H, -1)
        t = np.einsum("chn,cn->hn", T[:, 1:], self.vbT)  # M_i^T dG K_i
        s = np.einsum("nij,jn->in", self.Minv, t)
        Ls = np.zeros((4, H, U.shape[1]))
        Ls[:, 1:] = self.vbT[:, None, :] * s[None]
        U -= self.G @ Ls.reshape(4 * H, -1)  # (I - Pi_i) dG K_i
        return self.project(U @ self.K.T)


def _solved(W, data, hessian=False, tail=0.0):
    """The flat solve at ``W`` on ``data`` (FlatData): each part's rows ``[1, z, 1]``
    (H+1, N_j), the energy ``E`` (plus ``tail``) and, with ``hessian``, the inverses of
    the ridged ``M_i^T M_i`` (N, H-1, H-1) (else None; with it, one part: all vertices)."""
    H = W.shape[1]
    k = H - 1
    if not (hessian and k):  # (a point, H = 1: no M_i^T M_i to invert)
        rows, energies = data.solve(W, RIDGE)
        return rows, total_energy(energies, tail), None
    vb, Y, cst = data.vb, data.Y, data.cst
    N = vb.shape[0]
    Ap = _augmented_gram(W, vb, Y, cst)
    delta = RIDGE * Ap[-1] + 1e-300
    # the inverses before the Schur solve, which works in place on Ap
    off, rows, cols = _packed_layout(H)
    inner = rows < k
    MtM = np.zeros((N, k, k))
    MtM[:, rows[inner], cols[inner]] = Ap[:off[H]][inner].T
    MtM[:, cols[inner], rows[inner]] = Ap[:off[H]][inner].T
    MtM[:, np.arange(k), np.arange(k)] += delta[:, None]
    Minv = np.linalg.inv(MtM)
    ones_z_one, energy = _packed_schur_solve(Ap[:-1], H, delta)
    return [ones_z_one], total_energy([energy], tail), Minv


def _pcg(pt, lam, max_iter, rtol):
    """``(A + lam S) d = -g`` on the gauge's complement by CG preconditioned with ``(1+lam) S``.

    Returns the step (3P, 4H) and the CG iterations used.
    """
    def op(v):
        return pt.gauss_newton(v) + lam * pt.project(v @ pt.S)

    r = -pt.g
    d = np.zeros_like(r)
    zz = pt.precondition(r) / (1.0 + lam)
    q = zz.copy()
    rz = rz0 = float(np.vdot(r, zz))
    it = 0
    for it in range(1, max_iter + 1):
        Aq = op(q)
        qAq = float(np.vdot(q, Aq))
        if qAq <= 0:
            break
        a = rz / qAq
        d += a * q
        r -= a * Aq
        zz = pt.precondition(r) / (1.0 + lam)
        rz_new = float(np.vdot(r, zz))
        if rz_new <= rtol ** 2 * rz0:
            break
        q = zz + (rz_new / rz) * q
        rz = rz_new
    return d, it


def _lbfgs_direction(pt, memory):
    """``-H g`` by the two-loop recursion, ``H_0 = gamma S^{-1}``, pairs transported by projection."""
    q = pt.g.copy()
    alphas = []
    for s, y, rho in reversed(memory):
        a = rho * float(np.vdot(s, q))
        alphas.append(a)
        q -= a * y
    r = pt.precondition(q)
    if memory:
        s, y, _ = memory[-1]
        r *= float(np.vdot(s, y)) / max(float(np.vdot(y, pt.precondition(y))), 1e-300)
    for (s, y, rho), a in zip(memory, reversed(alphas)):
        r += (a - rho * float(np.vdot(y, r))) * s
    return -r


class _Stop(Exception):
    pass


class _Run:
    """The iterations of :func:`solve` on every vertex, resumable on other data.

    Holds the point, the counters, the memory and damping and why the last
    :meth:`iterate` stopped; appends to ``hist`` and calls ``callback``.
    """

    def __init__(self, opts, deadline, callback, hist, t0):
        self.opts, self.deadline, self.callback, self.hist, self.t0 = \
            opts, deadline, callback, hist, t0
        self.gn = opts["method"] == "gauss-newton"
        self.pt = None
        self.it, self.nfe, self.ncg = 0, 1, 0
        self.lam, self.nu = float(opts["lambda_init"]), 2.0
        self.status, self.message = Status.ITERATION_LIMIT, "iteration limit"

    def iterate(self, pt, data, yy, floor=0.0):
        """Iterate from ``pt`` on ``data`` (FlatData; ``yy`` the full data's ``sum
        ||y_i||^2``) until a stop, the iteration budget runs out or the energy is at
        most ``floor`` (then the status stays ITERATION_LIMIT)."""
        opts = self.opts
        tol, size = float(opts["tol"]), data.Y.size
        memory = []
        self.pt = pt
        self.status, self.message = Status.ITERATION_LIMIT, "iteration limit"
        theta = pt.optimality
        try:
            while True:
                if theta < tol:
                    self.status, self.message = Status.SUCCESS, \
                        f"optimality {theta:.2e} < tol {tol:g}"
                    break
                if pt.energy <= 1e-30 * size:
                    self.status, self.message = Status.SUCCESS, "exact fit"
                    break
                if self.it >= int(opts["max_iter"]) or pt.energy <= floor:
                    break
                if time.perf_counter() > self.deadline:
                    self.status, self.message = Status.TIME_LIMIT, \
                        f"time limit {opts['max_time']:g} s"
                    break
                if self.gn:
                    pt, self.lam, self.nu, used = _gauss_newton_step(pt, data, self.lam,
                                                                     self.nu, opts)
                    self.ncg += used
                    self.nfe += 1
                else:
                    pt, memory, trials = _lbfgs_step(pt, data, memory, int(opts["memory"]))
                    self.nfe += trials
                self.it += 1
                self.pt = pt
                theta = pt.optimality
                self.hist.append((time.perf_counter() - self.t0, pt.energy))
                if self.callback is not None:
                    self.callback(self.it, pt.energy)
                if not np.isfinite(pt.energy):
                    self.status, self.message = Status.NUMERICAL_TROUBLE, "energy not finite"
                    break
        except _Stop as stop:  # the iteration whose line search failed took no step
            if theta * pt.energy <= ROUNDING * yy:
                # the decrease one more ALS half-step would give is below what E's own
                # evaluation (a difference of Gram terms) can show: converged to rounding
                self.status, self.message = \
                    Status.SUCCESS, "no decrease left above the rounding level of E"
            else:
                self.status, self.message = Status.NUMERICAL_TROUBLE, str(stop)


def solve(problem, options=None, x0=None, algorithm=None, callback=None, phase_callback=None):
    """Variable projection on a problem with the ``flat_bilinear_lsq`` structure.

    Options (:data:`DEFAULTS`): ``method`` (``"lbfgs"`` or
    ``"gauss-newton"``), ``max_iter`` (iterations on every vertex),
    ``tol`` (stop when the optimality ``theta`` of the module docstring is
    below it), ``max_time`` (seconds, the ALS start included), ``memory``
    (L-BFGS pairs), ``als_warmup_iter`` / ``als_warmup_fraction`` /
    ``warmup_min_vertices`` / ``seed`` (the ALS start, as the alternating
    back-end's ``warmup_*``; 0 sweeps for no ALS start), ``sub_iter``
    (L-BFGS iterations on that subsample before the full ones, on a
    subsample of at least ``warmup_min_vertices`` and 4H vertices; 0 for
    none: with ``als_warmup_iter=0`` too the iterations start at ``x0``),
    ``mid_iter`` (L-BFGS iterations after those on twice as many vertices,
    the subsample among them, when that is fewer than all: see
    :func:`mid_size`),
    ``chunk_values`` / ``chunk_fraction`` / ``chunk_every`` / ``chunk_iter``
    (when the subsample holds at least ``chunk_values`` values of the poses,
    vertices x 3P, instead of those two phases: up to ``chunk_iter`` L-BFGS
    iterations on disjoint chunks of about ``chunk_fraction`` of the vertices
    that together hold them all, ``chunk_every`` on each in turn; see
    :func:`chunk_count`; ``chunk_values=0`` or ``chunk_iter=0`` for never),
    ``cg_max_iter``, ``cg_tol``, ``lambda_init`` (Gauss-Newton),
    ``principal_rtol`` (every phase on the data's principal coordinates,
    :func:`~hsis_nlp.bilinear.principal_coordinates`, dropping directions
    that hold at most this fraction of the start's energy; the iterations
    go on with all the data once that energy is more than
    :data:`~hsis_nlp.bilinear.PRINCIPAL_ACCEPT` of the energy reached, and
    the result is judged there; 0 for none).
    ``callback(iteration, energy)`` after every iteration on all vertices;
    ``phase_callback(done, total, energy, where)`` after every L-BFGS
    iteration of the subsample or chunk phases before them: ``done`` of at
    most ``total`` iterations, the sample's energy scaled to all the
    vertices (times N / its vertices: an estimate) and what they run on.
    """
    if not accepts(problem):
        raise SolverError(
            f"varpro: the {problem.stage} problem has no bilinear least-squares "
            "structure; this back-end solves closest-flat problems only (use ipopt or nlopt)"
        )
    if algorithm:
        raise SolverError(f"varpro: takes no algorithm, got {algorithm!r} (set method= instead)")
    opts = check_options(options)
    st = problem.structure
    vb, Y, to_W, to_x = st.vb, st.Y, st.to_W, st.to_x
    x0 = problem.x0 if x0 is None else np.asarray(x0, dtype=float).ravel()
    if x0.shape != (problem.n,) or not np.isfinite(x0).all():
        raise SolverError(f"varpro: x0 must be {problem.n} finite values, got shape {x0.shape}")
    t0 = time.perf_counter()
    deadline = t0 + float(opts["max_time"])
    hist = [(0.0, problem.evaluate(x0))]
    W = to_W(x0)
    als_note = "no ALS start"
    if int(opts["als_warmup_iter"]) > 0:
        from . import alternating

        frac = float(opts["als_warmup_fraction"])
        r = alternating.solve(problem, {
            "max_iter": 0 if 0 < frac < 1 else int(opts["als_warmup_iter"]), "tol": 0.0,
            "warmup_fraction": frac, "warmup_iter": int(opts["als_warmup_iter"]),
            "warmup_min_vertices": int(opts["warmup_min_vertices"]),
            "max_time": float(opts["max_time"]), "seed": int(opts["seed"]),
            "principal_rtol": float(opts["principal_rtol"])}, x0=x0)
        if r.objective < hist[0][1]:
            W = to_W(r.x)
            hist.append((time.perf_counter() - t0, r.objective))
        als_note = f"an ALS start ({r.message})"
    gn = opts["method"] == "gauss-newton"
    # the iterations on the data's principal coordinates (E gets what they leave out)
    pc = st.principal_coordinates(float(opts["principal_rtol"]) * hist[0][1])
    full = FlatData(vb, Y)
    if pc is None:
        work, tail = full, 0.0
    else:
        work, tail = FlatData(vb, pc.Y), pc.tail
        W = pc.reduce(W)
    W = orthonormal_flat(W)
    start = None  # the flat solve at W, when the subsample phase compared it
    sub_note = ""
    if not gn:
        Ws, n_sub_it, sub_note = _subsample_phase(W, vb, work.Y, opts, deadline, tail,
                                                  columns=Y.shape[1], report=phase_callback)
        if n_sub_it:  # kept only if it helped the whole problem
            Ws = orthonormal_flat(Ws)
            at_sub, start = _solved(Ws, work, tail=tail), _solved(W, work, tail=tail)
            if at_sub[1] < start[1]:
                W, start = Ws, at_sub
                hist.append((time.perf_counter() - t0, at_sub[1]))
            else:
                sub_note += " (not kept: no lower on all vertices)"
    pt = _Point(W, work, hessian=gn, solved=start, tail=tail)
    run = _Run(opts, deadline, callback, hist, t0)
    yy = float(full.cst.yy.sum())
    # on principal coordinates until the energy they leave out would matter
    run.iterate(pt, work, yy, floor=tail / PRINCIPAL_ACCEPT)
    pc_note, W = "", run.pt.W
    if pc is not None:
        n_reduced = run.it
        W = pc.lift(W)
        if run.status is not Status.NUMERICAL_TROUBLE:
            # judged (and, when not converged by the full measure, finished) on all the data
            run.iterate(_Point(orthonormal_flat(W), full, hessian=gn), full, yy)
            W = run.pt.W
        pc_note = (f"; {n_reduced} iterations on {pc.U.shape[1]} of {Y.shape[1]} principal "
                   f"coordinates of the data, {run.it - n_reduced} on all")
    it, nfe, ncg, lam, theta = run.it, run.nfe, run.ncg, run.lam, run.pt.optimality
    status, message = run.status, run.message
    extra = f"; {ncg} CG iterations, lambda {lam:.1e}" if gn else ""
    message += f" (optimality {theta:.2e}, after {als_note}{sub_note}{extra}{pc_note})"
    seconds = time.perf_counter() - t0
    try:
        x = to_x(W)
    except Exception as exc:  # the flat left the chart: report, keep the start
        return Result(x=x0, objective=problem.evaluate(x0),
                      constraint_violation=problem.constraint_violation(x0),
                      status=Status.ERROR, solver="varpro", native_status="error",
                      message=str(exc), iterations=it, evaluations=nfe, seconds=seconds,
                      options=opts, history=hist)
    objective = problem.evaluate(x)
    if pc is not None and objective > hist[0][1]:
        # the start's part in the dropped directions helped more than the iterations did
        x, objective = x0, hist[0][1]
        message += "; the start kept (no lower after the iterations)"
    return Result(
        x=x,
        objective=objective,
        constraint_violation=problem.constraint_violation(x),
        status=status,
        solver="varpro",
        native_status=status.value,
        message=message,
        iterations=it,
        evaluations=nfe,
        gradient_evaluations=nfe,
        seconds=seconds,
        options=opts,
        history=hist,
        optimality=theta,
    )


def subsample_size(N, H, opts):
    """Vertices of the subsample the L-BFGS subsample phase runs on, 0 when it does not run.

    The ALS warm-up's fraction of the ``N`` vertices, at least
    ``warmup_min_vertices`` and 4H (below that the ALS matrix S of the
    subsample is singular); 0 for Gauss-Newton or ``sub_iter=0``.
    """
    frac = float(opts["als_warmup_fraction"])
    n_sub = int(round(frac * N))
    if (opts["method"] != "lbfgs" or int(opts["sub_iter"]) <= 0 or not 0 < frac < 1
            or n_sub < max(int(opts["warmup_min_vertices"]), 4 * H)):
        return 0
    return n_sub


def mid_size(N, H, opts):
    """Vertices of the second subsample (twice :func:`subsample_size`), 0 when none runs.

    0 without a first subsample, with ``mid_iter=0`` or when twice the
    subsample is not fewer than the ``N`` vertices.
    """
    n_sub = subsample_size(N, H, opts)
    if not n_sub or int(opts["mid_iter"]) <= 0 or 2 * n_sub >= N:
        return 0
    return 2 * n_sub


def chunk_count(N, H, columns, opts):
    """How many chunks the rotating subsample phase splits the vertices into, 0 when it
    does not run.

    It runs instead of the phases on the subsample and on twice as many
    vertices when the subsample (:func:`subsample_size`: L-BFGS with
    ``sub_iter > 0``) holds at least ``chunk_values`` values of the poses
    (its vertices x ``columns``, the data's 3P), and ``chunk_iter > 0``:
    there a point's products, not its fixed costs, take the time, so
    smaller samples make cheaper iterations. The ``N`` vertices split into
    ``round(1 / chunk_fraction)`` chunks of (nearly) equal size, fewer where
    a chunk would have fewer than ``warmup_min_vertices`` or 4H; at least two.
    """
    n_sub = subsample_size(N, H, opts)
    limit = int(opts["chunk_values"])
    if not n_sub or limit <= 0 or int(opts["chunk_iter"]) <= 0 or n_sub * columns < limit:
        return 0
    count = min(int(round(1.0 / float(opts["chunk_fraction"]))),
                N // max(int(opts["warmup_min_vertices"]), 4 * H, 1))
    return count if count >= 2 else 0


def _subsample_phase(W, vb, Y, opts, deadline, tail, columns, report=None):
    """L-BFGS on the ALS warm-up's vertex subsample from ``W``, then on one twice its size:
    the flat (12P, H), the iterations done and a note for the message ("" when the phase
    did not run).

    The same random subsample (``als_warmup_fraction``, ``seed``) as the ALS
    start, of :func:`subsample_size` vertices (skipped at 0); ``sub_iter``
    iterations at most, fewer if its own optimality falls below ``tol`` or
    the time runs out (``tail``: the energy principal coordinates leave
    out of all the vertices). Its iterations cost about the fraction of
    the full ones and cover the long, flat valley that the full iterations
    would otherwise crawl along. Then up to ``mid_iter`` iterations on the
    first :func:`mid_size` vertices of the same random order (the
    subsample among them): the subsample's own optimum is not the whole
    problem's, and a larger sample moves towards it at half the cost of
    the full iterations (TUNING.md).

    With :func:`chunk_count` of ``columns`` (the data's 3P, whatever columns
    ``Y`` has) above 0, the iterations go to :func:`_chunk_phase` instead.
    ``report``: the ``phase_callback`` of :func:`solve`.
    """
    N = vb.shape[0]
    H = W.shape[1]
    n_sub = subsample_size(N, H, opts)
    if not n_sub:
        return W, 0, ""
    order = np.random.default_rng(int(opts["seed"])).permutation(N)
    count = chunk_count(N, H, columns, opts)
    if count:
        return _chunk_phase(W, vb, Y, opts, deadline, tail, np.array_split(order, count),
                            report)
    done, notes = 0, []
    phases = [(n, budget) for n, budget in ((n_sub, int(opts["sub_iter"])),
                                            (mid_size(N, H, opts), int(opts["mid_iter"])))
              if n]
    total = sum(budget for _, budget in phases)
    for n, budget in phases:
        idx = np.sort(order[:n])
        sub = FlatData(vb[idx], Y[idx])
        step = None if report is None else (
            lambda k, pt, n=n, before=done: report(before + k, total, pt.energy * N / n,
                                                   f"on {n} of {N} vertices"))
        pt, it, _ = _lbfgs_run(_Point(orthonormal_flat(W), sub, tail=tail * n / N), sub,
                               budget, opts, deadline, step)
        W, done = pt.W, done + it
        notes.append(f"{it} L-BFGS iterations on {n} of {N} vertices")
    return W, done, ", " + ", then ".join(notes)


def _chunk_phase(W, vb, Y, opts, deadline, tail, chunks, report=None):
    """L-BFGS on the ``chunks`` of the vertices (index arrays that cover them once) in
    turn, ``chunk_every`` iterations on each, up to ``chunk_iter`` in all: the flat
    (12P, H), the iterations done and a note for the message.

    A fixed subsample pulls the flat towards its own optimum, which on long
    sequences the iterations on all vertices could not undo (TUNING.md);
    chunks taken in turn do not favour any, so they can be smaller. The
    L-BFGS memory starts afresh on each chunk (its curvature pairs were
    measured on another one). A chunk of at least
    :data:`~hsis_nlp.flat_data.PARTS` x ``MIN_PART_VERTICES`` vertices runs
    its products in that many parts, below the size from which the vertices
    of a flat problem are split otherwise: there they gained (TUNING.md). The
    phase ends early as the subsample's does: its optimality below ``tol``,
    the time limit, or a line search that fails. ``report``: the
    ``phase_callback`` of :func:`solve`.
    """
    N = vb.shape[0]
    every, budget = int(opts["chunk_every"]), int(opts["chunk_iter"])
    W = orthonormal_flat(W)
    it = turn = 0
    stop = False
    visited = set()
    sizes = sorted({c.size for c in chunks})
    size = str(sizes[0]) if len(sizes) == 1 else f"{sizes[0]}-{sizes[-1]}"
    where = f"on chunks of {size} of {N} vertices in turn"
    while it < budget and not stop:
        idx = np.sort(chunks[turn % len(chunks)])
        parts = PARTS if idx.size >= PARTS * MIN_PART_VERTICES else None
        sub = FlatData(vb[idx], Y[idx], parts=parts)
        step = None if report is None else (
            lambda k, pt, before=it, n=idx.size: report(before + k, budget,
                                                        pt.energy * N / n, where))
        pt, done, stop = _lbfgs_run(_Point(W, sub, tail=tail * idx.size / N), sub,
                                    min(every, budget - it), opts, deadline, step)
        it += done
        if done:
            visited.add(turn % len(chunks))
        turn += 1
        W = pt.W
    return W, it, (f", {it} L-BFGS iterations on {len(visited)} of {len(chunks)} chunks of "
                   f"{size} of {N} vertices in turn (at most {every} on each)")


def _lbfgs_run(pt, data, budget, opts, deadline, step=None):
    """Up to ``budget`` L-BFGS iterations from ``pt`` on ``data`` (FlatData), the memory
    starting empty: the last point, the iterations done and whether the run ended early
    (its optimality below ``tol``, the time limit, or a line search that failed);
    ``step(done, point)`` after each iteration."""
    memory, done = [], 0
    for _ in range(budget):
        if pt.optimality < float(opts["tol"]) or time.perf_counter() > deadline:
            return pt, done, True
        try:
            pt, memory, _ = _lbfgs_step(pt, data, memory, int(opts["memory"]))
        except _Stop:
            return pt, done, True
        done += 1
        if step is not None:
            step(done, pt)
    return pt, done, False


def _lbfgs_step(pt, data, memory, m):
    """One L-BFGS iteration with backtracking; the new point, memory and flat solves used."""
    d = _lbfgs_direction(pt, memory)
    gd = float(np.vdot(pt.g, d))
    if not gd < 0:  # not a descent direction: restart from the ALS step
        memory = []
        d = -pt.precondition(pt.g)
        gd = float(np.vdot(pt.g, d))
    step, trials = 1.0, 0
    while True:
        trials += 1
        Wt = orthonormal_flat(pt.W + step * d.reshape(pt.W.shape))
        # the energy first: a rejected trial needs no gradient
        solved = _solved(Wt, data, tail=pt.tail)
        # E = sum ||r||^2 has gradient 2 g
        if solved[1] <= pt.energy + ARMIJO * 2.0 * step * gd:
            new = _Point(Wt, data, solved=solved, tail=pt.tail)
            break
        step *= 0.5
        if step < MIN_STEP:
            if memory:  # drop the curvature pairs, try the ALS step
                return _lbfgs_step(pt, data, [], m)
            raise _Stop("line search failed along the ALS step")
    s = new.project(new.G - pt.G)
    y = new.g - new.project(pt.g)
    sy = float(np.vdot(s, y))
    keep = sy > 1e-12 * np.sqrt(float(np.vdot(s, s)) * float(np.vdot(y, y)))
    # the old pairs that stay (m - 1 of them beside a new one), transported to the new point
    old = memory[max(len(memory) - (m - 1), 0):] if keep else memory
    memory = [(new.project(a), new.project(b), c) for a, b, c in old]
    if keep:
        memory.append((s, y, 1.0 / sy))
    return new, memory, trials


def _gauss_newton_step(pt, data, lam, nu, opts):
    """One Levenberg-Marquardt iteration (Nielsen's damping update)."""
    d, used = _pcg(pt, lam, int(opts["cg_max_iter"]), float(opts["cg_tol"]))
    pred = -(2.0 * float(np.vdot(pt.g, d)) + float(np.vdot(d, pt.gauss_newton(d))))
    Wt = pt.W + d.reshape(pt.W.shape)
    Et = float(_flat_solve(Wt, data.vb, data.Y, RIDGE, data.cst)[1].sum()) + pt.tail
    rho = (pt.energy - Et) / pred if pred > 0 else -1.0
    if rho > 1e-4 and np.isfinite(Et):
        pt = _Point(orthonormal_flat(Wt), data, hessian=True, tail=pt.tail)
        lam *= max(1.0 / 3.0, 1.0 - (2.0 * rho - 1.0) ** 3)
        nu = 2.0
    else:
        lam *= nu
        nu *= 2.0
        if lam > 1e16:
            raise _Stop("Levenberg-Marquardt damping above 1e16: no descent")
    return pt, lam, nu, used
