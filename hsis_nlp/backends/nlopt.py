"""nlopt back-end: gradient-based local algorithms on the Problem's own CasADi functions.

The objective, its gradient, the constraints and their Jacobian come from
``Function.factory`` on the Problem's expressions (``grad:f:x``,
``jac:g:x``): there is no second copy of any derivative. They are called
through CasADi's ``buffer()`` interface (about 1 us of overhead per call
against 50-80 us for a plain call), writing straight into nlopt's arrays.

CasADi's two-sided constraints ``lbg <= g(x) <= ubg`` become nlopt's
one-sided form ``c(x) <= 0``:

.. math::

    h(x) = g_E(x) - lbg_E = 0 \\quad (lbg = ubg),\\qquad
    c(x) = \\begin{bmatrix} g_U(x) - ubg_U \\\\ lbg_L - g_L(x) \\end{bmatrix} \\le 0,

``U`` the constraints with a finite upper bound, ``L`` those with a finite
lower bound (a constraint with both is two rows of ``c``; one with neither is
dropped). nlopt's Jacobians are dense (rows x n doubles): a problem whose
Jacobian would exceed ``max_dense_bytes`` is refused with its size.

Algorithms (``nlopt:NAME``):

========================  ===========  =============  =====================
name                      bounds       inequalities   equalities
========================  ===========  =============  =====================
LD_SLSQP                  yes          yes            yes
LD_MMA, LD_CCSAQ          yes          yes            no
LD_LBFGS, LD_TNEWTON...   yes          no             no
AUGLAG[:LOCAL]            yes          yes (penalty)  yes (penalty)
AUGLAG_EQ[:LOCAL]         yes          yes (local)    yes (penalty)
========================  ===========  =============  =====================

``nlopt:AUGLAG`` uses ``LD_LBFGS`` as its local optimiser (``LD_MMA`` for
``AUGLAG_EQ`` when the problem has inequalities); ``nlopt:AUGLAG:LD_MMA``
picks another one.

nlopt has no iteration counter: ``iterations`` counts the objective
evaluations that asked for a gradient, ``evaluations`` every objective
evaluation. ``history`` has ``(seconds, f)`` for every objective evaluation
(the running minimum on problems without constraints, where every point
nlopt evaluates is feasible).
"""

import time

import casadi as ca
import numpy as np

from .. import interrupt
from ..errors import SolverError
from ..result import Result, Status, point_values
from .options import check_options as _check_options

try:  # pragma: no cover - depends on the install
    import nlopt as _nlopt
except ImportError:  # pragma: no cover
    _nlopt = None

#: capabilities of each supported algorithm: (inequalities, equalities)
ALGORITHMS = {
    "LD_SLSQP": (True, True),
    "LD_MMA": (True, False),
    "LD_CCSAQ": (True, False),
    "LD_LBFGS": (False, False),
    "LD_TNEWTON": (False, False),
    "LD_TNEWTON_PRECOND": (False, False),
    "LD_TNEWTON_PRECOND_RESTART": (False, False),
    "LD_TNEWTON_RESTART": (False, False),
    "LD_VAR1": (False, False),
    "LD_VAR2": (False, False),
    "AUGLAG": (True, True),
    "AUGLAG_EQ": (True, True),
}
_WRAPPERS = ("AUGLAG", "AUGLAG_EQ")

#: defaults; every option can be overridden (values may be strings, as from the CLI)
DEFAULTS = {
    "maxeval": 5000,
    "maxtime": 600.0,
    "ftol_rel": 1e-12,
    "ftol_abs": 0.0,
    "xtol_rel": 1e-10,
    "xtol_abs": 0.0,
    "constraint_tol": 1e-9,
    "feasibility_tol": 1e-6,
    "max_dense_bytes": 2 * 1024 ** 3,
    "vector_storage": 0,
    "local_maxeval": 0,
    "local_ftol_rel": 1e-10,
    "local_xtol_rel": 1e-10,
}
#: the least seconds a Result reports (nlopt can return before the clock moves)
MIN_SECONDS = 1e-9
#: options without a default: name -> type
OPTIONAL = {"stopval": float, "local": str}
#: the option that limits the wall time (seconds)
TIME_OPTION = "maxtime"
#: nlopt's callbacks are the Problem's own CasADi functions (hsis_nlp.compare says which)
USES_PROBLEM_FUNCTIONS = True

_CODE_NAMES = {
    1: "SUCCESS",
    2: "STOPVAL_REACHED",
    3: "FTOL_REACHED",
    4: "XTOL_REACHED",
    5: "MAXEVAL_REACHED",
    6: "MAXTIME_REACHED",
    -1: "FAILURE",
    -2: "INVALID_ARGS",
    -3: "OUT_OF_MEMORY",
    -4: "ROUNDOFF_LIMITED",
    -5: "FORCED_STOP",
}
_STATUS = {
    1: Status.SUCCESS,
    2: Status.SUCCESS,
    3: Status.SUCCESS,
    4: Status.SUCCESS,
    5: Status.ITERATION_LIMIT,
    6: Status.TIME_LIMIT,
    -1: Status.NUMERICAL_TROUBLE,
    -2: Status.ERROR,
    -3: Status.ERROR,
    -4: Status.NUMERICAL_TROUBLE,
    -5: Status.ERROR,
}


def parse_algorithm(algorithm):
    """Split ``"AUGLAG:LD_MMA"`` into ``("AUGLAG", "LD_MMA")`` and check both names.

    Parameters
    ----------
    algorithm : str or None
        What follows ``nlopt:`` in the solver name.

    Returns
    -------
    (str, str or None)
        The algorithm and the local algorithm of a wrapper (None if not given).
    """
    if not algorithm:
        raise SolverError(
            "nlopt: no algorithm given; name one, e.g. nlopt:LD_SLSQP (choices: "
            + ", ".join(ALGORITHMS) + ")"
        )
    name, _, local = str(algorithm).upper().partition(":")
    if name.startswith("NLOPT_"):
        name = name[len("NLOPT_"):]
    if name not in ALGORITHMS:
        raise SolverError(
            f"nlopt: unknown or unsupported algorithm {algorithm!r}; choose one of "
            + ", ".join(ALGORITHMS) + " (AUGLAG takes a local one: nlopt:AUGLAG:LD_MMA)"
        )
    local = local or None
    if local is not None:
        if name not in _WRAPPERS:
            raise SolverError(
                f"nlopt: {name} takes no local algorithm (got nlopt:{algorithm}); only "
                "AUGLAG and AUGLAG_EQ do"
            )
        if local not in ALGORITHMS or local in _WRAPPERS:
            raise SolverError(
                f"nlopt: unknown local algorithm {local!r} for {name}; use a gradient "
                "method such as LD_LBFGS, LD_MMA or LD_SLSQP"
            )
    return name, local


class _Split:
    """Indices that turn ``lbg <= g <= ubg`` into ``h = 0`` and ``c <= 0``."""

    def __init__(self, lbg, ubg):
        eq = (lbg == ubg) & np.isfinite(lbg)
        self.eq = np.where(eq)[0]
        self.up = np.where(~eq & np.isfinite(ubg))[0]
        self.lo = np.where(~eq & np.isfinite(lbg))[0]
        self.eq_rhs = lbg[self.eq]
        self.up_rhs = ubg[self.up]
        self.lo_rhs = lbg[self.lo]

    @property
    def m_eq(self):
        return self.eq.size

    @property
    def m_in(self):
        """Rows of ``c`` (a two-sided constraint is two rows)."""
        return self.up.size + self.lo.size

    @property
    def n_inequalities(self):
        """Inequality constraints of the Problem (each counted once)."""
        return np.union1d(self.up, self.lo).size


class _Evaluator:
    """Buffered CasADi evaluations of one Problem, writing into numpy arrays.

    ``fg`` gives ``(f, grad_f)`` and ``gj`` gives ``(g, jac_g)``, made by
    ``Function.factory`` from the Problem's expressions; the plain ``f`` and
    ``g`` are the Problem's own ``function("f")`` and ``function("g")``.
    Sparse outputs are written as non-zeros and scattered into dense arrays.
    """

    def __init__(self, problem):
        n, m = problem.n, problem.m
        self.n, self.m = n, m
        self.x = np.zeros(n)
        self.p = np.ascontiguousarray(problem.p_value, dtype=float)
        base = ca.Function(
            "nlp", [problem.x, problem.p], [problem.f, problem.g], ["x", "p"], ["f", "g"]
        )
        self.f_val = np.zeros(1)
        self.grad_nz, self.grad = None, np.zeros(n)
        self.g_nz, self.g = None, np.zeros(m)
        self.jac_nz, self.jac = None, np.zeros((m, n)) if m else None
        self._f = self._make(problem.function("f"), [self.f_val])
        fg = base.factory("f_grad", ["x", "p"], ["f", "grad:f:x"])
        self.grad_nz, self._grad_idx = self._nz_buffer(fg.sparsity_out(1), n)
        self._fg = self._make(fg, [self.f_val, self.grad_nz])
        if m:
            gfun = problem.function("g")
            self.g_nz, self._g_idx = self._nz_buffer(gfun.sparsity_out(0), m)
            self._g = self._make(gfun, [self.g_nz])
            gj = base.factory("g_jac", ["x", "p"], ["g", "jac:g:x"])
            sp = gj.sparsity_out(1)
            rows, cols = sp.get_triplet()
            self._jac_rows = np.asarray(rows, dtype=np.intp)
            self._jac_cols = np.asarray(cols, dtype=np.intp)
            self.jac_nz = np.zeros(sp.nnz())
            self._gj = self._make(gj, [self.g_nz, self.jac_nz])
        self.n_f = self.n_grad = self.n_g = self.n_jac = 0

    @staticmethod
    def _nz_buffer(sp, size):
        if sp.nnz() == size:
            return np.zeros(size), None
        # column vector or row vector: the linear index of every non-zero
        rows, cols = sp.get_triplet()
        idx = np.asarray(rows if sp.size2() == 1 else cols, dtype=np.intp)
        return np.zeros(sp.nnz()), idx

    def _make(self, fun, outs):
        buf, trigger = fun.buffer()
        buf.set_arg(0, memoryview(self.x))
        buf.set_arg(1, memoryview(self.p))
        for k, arr in enumerate(outs):
            buf.set_res(k, memoryview(arr))
        # keep the buffer object alive with its trigger
        return buf, trigger

    @staticmethod
    def _scatter(dense, nz, idx):
        if idx is None:
            dense[:] = nz
        else:
            dense[:] = 0.0
            dense[idx] = nz

    def objective(self, x, want_grad):
        """``f(x)`` and, if asked, the gradient in ``self.grad`` (n,)."""
        self.x[:] = x
        self.n_f += 1
        if want_grad:
            self._fg[1]()
            self.n_grad += 1
            self._scatter(self.grad, self.grad_nz, self._grad_idx)
        else:
            self._f[1]()
        return float(self.f_val[0])

    def constraints(self, x, want_jac):
        """``g(x)`` in ``self.g`` (m,) and, if asked, the Jacobian in ``self.jac`` (m, n)."""
        self.x[:] = x
        if want_jac:
            self._gj[1]()
            self.n_jac += 1
            self.jac[:] = 0.0
            self.jac[self._jac_rows, self._jac_cols] = self.jac_nz
        else:
            self._g[1]()
            self.n_g += 1
        self._scatter(self.g, self.g_nz, self._g_idx)


def _error_result(problem, x0, solver, message, opts, seconds=0.0, native="INVALID_ARGS"):
    return Result.at(problem, x0, Status.ERROR, solver, native_status=native, message=message,
                     seconds=max(seconds, MIN_SECONDS), options=opts)


def _diagnose(problem, x0, split):
    """Why nlopt would reject the arguments, as a sentence (None if nothing found)."""
    if not np.isfinite(x0).all():
        k = int(np.where(~np.isfinite(x0))[0][0])
        return f"x0[{k}] = {x0[k]} is not finite; give a finite initial point"
    if np.isnan(problem.lbx).any() or np.isnan(problem.ubx).any():
        return "a bound is NaN; use -inf/inf for a free variable"
    bad = np.where(problem.lbx > problem.ubx)[0]
    if bad.size:
        k = int(bad[0])
        return (
            f"lbx[{k}] = {problem.lbx[k]} > ubx[{k}] = {problem.ubx[k]} "
            f"({bad.size} variables with empty bounds); fix the bounds"
        )
    bad = np.where(problem.lbg > problem.ubg)[0]
    if bad.size:
        k = int(bad[0])
        return (
            f"lbg[{k}] = {problem.lbg[k]} > ubg[{k}] = {problem.ubg[k]} "
            f"({bad.size} constraints with an empty range); fix the constraint bounds"
        )
    if np.isnan(problem.lbg).any() or np.isnan(problem.ubg).any():
        return "a constraint bound is NaN; use -inf/inf for a free side"
    return None


def accepts(problem, algorithm=None):
    """True when ``nlopt:algorithm`` can take the problem's constraints (see the table above)."""
    try:
        name, local = parse_algorithm(algorithm)
        split = _Split(problem.lbg, problem.ubg)
        _check_capabilities(problem, name, local, split, f"nlopt:{algorithm}")
        _local_algorithm(name, local, split)
    except SolverError:
        return False
    return True


def check_options(options, algorithm=None):
    """:data:`DEFAULTS` under ``options``, checked (SolverError naming a bad option)."""
    return _check_options(f"nlopt:{algorithm}" if algorithm else "nlopt", options, DEFAULTS,
                          OPTIONAL)


def _check_capabilities(problem, name, local, split, solver):
    ineq, eq = ALGORITHMS[name]
    if split.m_eq and not eq:
        raise SolverError(
            f"{solver}: the {problem.stage} problem has {split.m_eq} equality constraints "
            f"and {name} takes none; use nlopt:LD_SLSQP, or nlopt:AUGLAG (equalities as "
            "an augmented-Lagrangian penalty)"
        )
    if split.m_in and not ineq:
        raise SolverError(
            f"{solver}: the {problem.stage} problem has {split.n_inequalities} inequality "
            "constraints "
            f"and {name} handles bounds only; use nlopt:LD_SLSQP, nlopt:LD_MMA, "
            "nlopt:LD_CCSAQ or nlopt:AUGLAG"
        )


def _memory_estimate(name, local, n, rows):
    """Bytes of the dense arrays nlopt will hold, and a description of them.

    The constraint Jacobian is ``rows x n``; SLSQP (also as AUGLAG's local
    algorithm) adds its quasi-Newton matrix and least-squares work arrays,
    about ``(3n + rows)(n + 1) + (n + rows) n + n(n + 1)/2`` doubles.
    """
    jac = 8 * rows * n
    what = f"constraint Jacobian {rows} rows x {n} variables x 8 bytes"
    if "LD_SLSQP" in (name, local):
        work = 8 * ((3 * n + rows) * (n + 1) + (n + rows) * n + n * (n + 1) // 2)
        what += f", plus {work / 2 ** 20:.1f} MB of SLSQP work arrays ({n} variables)"
        jac += work
    return jac, what


def _local_algorithm(name, local, split):
    if name not in _WRAPPERS:
        return None
    if local is None:
        return "LD_MMA" if (name == "AUGLAG_EQ" and split.m_in) else "LD_LBFGS"
    lin, leq = ALGORITHMS[local]
    if name == "AUGLAG_EQ" and split.m_in and not lin:
        raise SolverError(
            f"nlopt:AUGLAG_EQ passes the inequalities to its local algorithm and {local} "
            "takes none; use AUGLAG_EQ:LD_MMA, AUGLAG_EQ:LD_SLSQP or plain AUGLAG"
        )
    return local


def solve(problem, options=None, x0=None, algorithm=None):
    """Solve ``problem`` with an nlopt algorithm.

    Parameters
    ----------
    problem : Problem
    options : dict, optional
        ``maxeval`` (5000), ``maxtime`` (600 s), ``ftol_rel``, ``ftol_abs``,
        ``xtol_rel``, ``xtol_abs``, ``stopval``, ``constraint_tol``
        (nlopt's tolerance on each constraint, 1e-9), ``feasibility_tol``
        (a "success" whose violation exceeds it is reported as numerical
        trouble, 1e-6), ``max_dense_bytes`` (2 GiB), ``vector_storage``
        (L-BFGS memory, 0 = nlopt's default), ``local``,
        ``local_maxeval``, ``local_ftol_rel``, ``local_xtol_rel`` (the
        local algorithm of AUGLAG). Values may be strings.
    x0 : (n,) float array, optional
        Initial point (default ``problem.x0``); moved into the bounds if
        outside them.
    algorithm : str
        ``"LD_SLSQP"``, ``"LD_MMA"``, ``"AUGLAG:LD_MMA"`` ...

    Returns
    -------
    Result
        Never raises for non-convergence, a NaN objective, an exception in a
        callback or arguments nlopt rejects: those are Results with a status.

    Raises
    ------
    SolverError
        nlopt missing, an unknown algorithm or option, an algorithm that
        cannot take the problem's constraints, or a dense Jacobian larger
        than ``max_dense_bytes``.
    """
    if _nlopt is None:  # pragma: no cover
        raise SolverError("nlopt: the nlopt package is not installed (pip install nlopt)")
    name, local = parse_algorithm(algorithm)
    solver = f"nlopt:{name}" + (f":{local}" if local else "")
    opts = _check_options(solver, options, DEFAULTS, OPTIONAL)
    if opts.get("local"):
        if local is not None and str(opts["local"]).upper() != local:
            raise SolverError(f"{solver}: local={opts['local']} contradicts the name {solver}")
        _, local = parse_algorithm(f"{name}:{opts['local']}")
        solver = f"nlopt:{name}:{local}"
    n = problem.n
    split = _Split(problem.lbg, problem.ubg)
    _check_capabilities(problem, name, local, split, solver)
    local = _local_algorithm(name, local, split)
    if local is not None:
        opts["local"] = local
    rows = split.m_eq + split.m_in
    dense, what = _memory_estimate(name, local, n, rows)
    if dense > float(opts["max_dense_bytes"]):
        raise SolverError(
            f"{solver}: the {problem.stage} problem would need {dense / 2 ** 20:.1f} MB of "
            f"dense arrays ({what}), more than max_dense_bytes = "
            f"{float(opts['max_dense_bytes']) / 2 ** 20:.1f} MB; nlopt's Jacobians are "
            "dense: use ipopt (sparse), or raise max_dense_bytes if the memory is there"
        )
    if int(opts["maxeval"]) <= 0 and float(opts["maxtime"]) <= 0:
        raise SolverError(
            f"{solver}: set maxeval or maxtime > 0 (nlopt never stops on a NaN objective "
            "otherwise)"
        )
    x0 = problem.x0 if x0 is None else np.asarray(x0, dtype=float).ravel()
    if x0.size != n:
        raise SolverError(f"{solver}: x0 has {x0.size} entries, the problem has {n} variables")
    x0 = x0.astype(float).copy()
    why = _diagnose(problem, x0, split)
    if why is not None:
        return _error_result(problem, x0, solver, f"{solver}: invalid arguments: {why}", opts)
    notes = []
    outside = (x0 < problem.lbx) | (x0 > problem.ubx)
    if outside.any():
        x0 = np.clip(x0, problem.lbx, problem.ubx)
        notes.append(f"x0 moved into the bounds at {int(outside.sum())} entries")

    t_build = time.perf_counter()
    ev = _Evaluator(problem)
    opt = _nlopt.opt(getattr(_nlopt, name), n)
    opt.set_exceptions_enabled(False)
    build_seconds = time.perf_counter() - t_build

    state = {"error": None, "best_f": np.inf, "best_x": None, "t0": None}
    history = []
    constrained = rows > 0
    last_f = {"x": None, "f": None}

    def _fail(exc):
        if state["error"] is None:
            state["error"] = f"{type(exc).__name__}: {exc}"
        opt.force_stop()

    def objective(x, grad):
        try:
            f = ev.objective(x, grad.size > 0)
            if grad.size > 0:
                grad[:] = ev.grad
            t = time.perf_counter() - state["t0"]
            if not constrained:
                if np.isfinite(f) and f < state["best_f"]:
                    state["best_f"], state["best_x"] = f, np.array(x)
                history.append((t, min(f, state["best_f"]) if np.isfinite(f) else f))
            else:
                last_f["x"], last_f["f"] = np.array(x), f
                history.append((t, f))
            return f
        except Exception as exc:  # noqa: BLE001 - nlopt cannot carry Python exceptions
            _fail(exc)
            return float("nan")

    def _track_feasible(x, viol):
        # constrained problems: remember the best point known to be feasible
        if last_f["x"] is not None and np.array_equal(last_f["x"], x):
            f = last_f["f"]
            if viol <= float(opts["feasibility_tol"]) and np.isfinite(f) and f < state["best_f"]:
                state["best_f"], state["best_x"] = f, np.array(x)

    cache = {"x": None, "jac": False}

    def _eval_g(x, want):
        if cache["x"] is not None and (cache["jac"] or not want) and np.array_equal(cache["x"], x):
            return
        ev.constraints(x, want)
        cache["x"], cache["jac"] = np.array(x), want
        viol = 0.0
        if split.m_eq:
            viol = max(viol, float(np.max(np.abs(ev.g[split.eq] - split.eq_rhs))))
        if split.up.size:
            viol = max(viol, float(np.max(ev.g[split.up] - split.up_rhs, initial=0.0)))
        if split.lo.size:
            viol = max(viol, float(np.max(split.lo_rhs - ev.g[split.lo], initial=0.0)))
        _track_feasible(x, viol)

    def eq_constraints(result, x, grad):
        try:
            _eval_g(x, grad.size > 0)
            result[:] = ev.g[split.eq] - split.eq_rhs
            if grad.size > 0:
                grad[:] = ev.jac[split.eq]
        except Exception as exc:  # noqa: BLE001
            _fail(exc)
            result[:] = np.nan

    nu = split.up.size

    def in_constraints(result, x, grad):
        try:
            _eval_g(x, grad.size > 0)
            result[:nu] = ev.g[split.up] - split.up_rhs
            result[nu:] = split.lo_rhs - ev.g[split.lo]
            if grad.size > 0:
                grad[:nu] = ev.jac[split.up]
                grad[nu:] = -ev.jac[split.lo]
        except Exception as exc:  # noqa: BLE001
            _fail(exc)
            result[:] = np.nan

    try:
        opt.set_min_objective(objective)
        opt.set_lower_bounds(problem.lbx)
        opt.set_upper_bounds(problem.ubx)
        ctol = float(opts["constraint_tol"])
        if split.m_eq:
            opt.add_equality_mconstraint(eq_constraints, np.full(split.m_eq, ctol))
        if split.m_in:
            opt.add_inequality_mconstraint(in_constraints, np.full(split.m_in, ctol))
        if int(opts["maxeval"]) > 0:
            opt.set_maxeval(int(opts["maxeval"]))
        if float(opts["maxtime"]) > 0:
            opt.set_maxtime(float(opts["maxtime"]))
        opt.set_ftol_rel(float(opts["ftol_rel"]))
        opt.set_ftol_abs(float(opts["ftol_abs"]))
        opt.set_xtol_rel(float(opts["xtol_rel"]))
        if float(opts["xtol_abs"]) > 0:
            opt.set_xtol_abs(float(opts["xtol_abs"]))
        if opts.get("stopval") is not None:
            opt.set_stopval(float(opts["stopval"]))
        if int(opts["vector_storage"]) > 0:
            opt.set_vector_storage(int(opts["vector_storage"]))
        if local is not None:
            lopt = _nlopt.opt(getattr(_nlopt, local), n)
            lopt.set_ftol_rel(float(opts["local_ftol_rel"]))
            lopt.set_xtol_rel(float(opts["local_xtol_rel"]))
            if int(opts["local_maxeval"]) > 0:
                lopt.set_maxeval(int(opts["local_maxeval"]))
            if int(opts["vector_storage"]) > 0:
                lopt.set_vector_storage(int(opts["vector_storage"]))
            opt.set_local_optimizer(lopt)
    except (ValueError, TypeError, RuntimeError) as exc:
        msg = str(exc) or opt.get_errmsg() or "nlopt rejected an argument"
        why = _diagnose(problem, x0, split)
        return _error_result(
            problem, x0, solver,
            f"{solver}: nlopt rejected the set-up ({type(exc).__name__}: {msg})"
            + (f": {why}" if why else ""),
            opts, seconds=time.perf_counter() - t_build,
        )

    state["t0"] = time.perf_counter()
    # nlopt makes a Ctrl-C in a callback into a SystemError: watch() raises it again
    with interrupt.watch():
        try:
            x = np.asarray(opt.optimize(x0), dtype=float).ravel()
            code = int(opt.last_optimize_result())
        except Exception as exc:  # noqa: BLE001 - keep the best point, report
            x, code = x0.copy(), -1
            state["error"] = state["error"] or f"{type(exc).__name__}: {exc or 'no message'}"
    seconds = time.perf_counter() - state["t0"]

    native = _CODE_NAMES.get(code, str(code))
    status = _STATUS.get(code, Status.ERROR)
    message = native
    errmsg = opt.get_errmsg()
    if code == -2:
        why = _diagnose(problem, x0, split)
        message = (
            f"{solver}: nlopt reported invalid arguments"
            + (f" ({errmsg})" if errmsg else " (nlopt gave no message)")
            + (f": {why}" if why else
               f"; n={n}, {split.m_eq} equalities, {split.m_in} inequalities, "
               f"algorithm {name}" + (f" with local {local}" if local else ""))
        )
    elif errmsg:
        message += f": {errmsg}"
    if state["error"] is not None:
        status = Status.ERROR
        message = f"{native}: exception in a callback: {state['error']}"
    if code == -4:
        message += " (roundoff limited progress; the last point is kept)"

    # never hand back a worse point than the best one seen
    if not np.isfinite(x).all():
        x = state["best_x"] if state["best_x"] is not None else x0.copy()
        message += " (nlopt returned a non-finite point; the best point seen is kept)"
    f, viol = point_values(problem, x)
    ftol = float(opts["feasibility_tol"])
    if state["best_x"] is not None:
        xb = state["best_x"]
        fb, vb = point_values(problem, xb)
        if constrained:
            # the best point known to be feasible, when nlopt's point is not
            better = (not np.isfinite(f) or viol > ftol) and vb <= ftol
        else:
            better = not np.isfinite(f) or fb < f
        if better and np.isfinite(fb):
            x, f, viol = xb, fb, vb
            message += " (nlopt's final point is worse; the best feasible point seen is kept)"
    if status.ok and not np.isfinite(f):
        status, message = Status.NUMERICAL_TROUBLE, message + " (objective not finite)"
    if status.ok and viol > ftol:
        status = Status.NUMERICAL_TROUBLE
        message += f" (stopped at a point violating the constraints by {viol:.3g})"
    if notes:
        message += " [" + "; ".join(notes) + "]"
    # (f and viol were the point's own numbers: Result.at computes them again the same way)
    return Result.at(
        problem, x, status, solver,
        native_status=native,
        message=message,
        iterations=ev.n_grad,
        evaluations=ev.n_f,
        gradient_evaluations=ev.n_grad,
        seconds=max(seconds, MIN_SECONDS),
        build_seconds=build_seconds,
        options=opts,
        history=history,
    )


def gradient_callbacks(problem):
    """The objective and constraint callbacks nlopt sees, for checks and tests.

    Parameters
    ----------
    problem : Problem

    Returns
    -------
    (callable, callable)
        ``objective(x) -> (f, grad (n,))`` and
        ``constraints(x) -> (g (m,), jac (m, n))``, both from the buffered
        CasADi functions this back-end uses.
    """
    ev = _Evaluator(problem)

    def objective(x):
        f = ev.objective(np.asarray(x, dtype=float), True)
        return f, ev.grad.copy()

    def constraints(x):
        if not ev.m:
            return np.zeros(0), np.zeros((0, ev.n))
        ev.constraints(np.asarray(x, dtype=float), True)
        return ev.g.copy(), ev.jac.copy()

    return objective, constraints
