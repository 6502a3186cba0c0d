"""IPOPT through ``casadi.nlpsol``, built once per (problem, options) and reused."""

import json
import time

import numpy as np

import casadi as ca

from . import coerce_option
from .. import interrupt
from ..errors import SolverError
from ..result import Result, Status

_STATUS = {
    "Solve_Succeeded": Status.SUCCESS,
    "Solved_To_Acceptable_Level": Status.ACCEPTABLE,
    "Feasible_Point_Found": Status.ACCEPTABLE,
    "Maximum_Iterations_Exceeded": Status.ITERATION_LIMIT,
    "Maximum_CpuTime_Exceeded": Status.TIME_LIMIT,
    "Maximum_WallTime_Exceeded": Status.TIME_LIMIT,
    "Infeasible_Problem_Detected": Status.INFEASIBLE,
    "Restoration_Failed": Status.NUMERICAL_TROUBLE,
    "Error_In_Step_Computation": Status.NUMERICAL_TROUBLE,
    "Search_Direction_Becomes_Too_Small": Status.NUMERICAL_TROUBLE,
    "Diverging_Iterates": Status.NUMERICAL_TROUBLE,
    "Invalid_Number_Detected": Status.NUMERICAL_TROUBLE,
    "Not_Enough_Degrees_Of_Freedom": Status.ERROR,
    "Invalid_Problem_Definition": Status.ERROR,
    "Invalid_Option": Status.ERROR,
    "Insufficient_Memory": Status.ERROR,
    "Internal_Error": Status.ERROR,
    "Unrecoverable_Exception": Status.ERROR,
    "NonIpopt_Exception_Thrown": Status.ERROR,
    "User_Requested_Stop": Status.ERROR,
}

#: defaults: quiet, and the linear solvers the PyPI wheel ships
DEFAULTS = {"print_level": 0, "linear_solver": "mumps", "sb": "yes"}
_LINEAR_SOLVERS = ("mumps", "spral")


def build(problem, options=None):
    """The ``casadi.nlpsol`` solver of ``problem`` for ``options`` (cached on the problem).

    Parameters
    ----------
    problem : Problem
    options : dict
        IPOPT options (``max_iter``, ``tol``, ``hessian_approximation`` ...),
        plus ``"casadi.*"`` keys for the nlpsol plugin itself.
    """
    opts = dict(DEFAULTS)
    opts.update({k: coerce_option(v) for k, v in (options or {}).items()})
    if opts.get("linear_solver") not in _LINEAR_SOLVERS:
        raise SolverError(
            f"ipopt: linear_solver={opts.get('linear_solver')!r} is not in this build; "
            f"use one of {', '.join(_LINEAR_SOLVERS)}"
        )
    key = json.dumps(opts, sort_keys=True, default=str)
    cache = problem.__dict__.setdefault("_ipopt_cache", {})
    if key not in cache:
        ipopt_opts = {k: v for k, v in opts.items() if not k.startswith("casadi.")}
        plugin = {k[len("casadi."):]: v for k, v in opts.items() if k.startswith("casadi.")}
        plugin.setdefault("print_time", False)
        plugin.setdefault("error_on_fail", False)
        plugin["ipopt"] = ipopt_opts
        if (problem.hess_lag is not None
                and ipopt_opts.get("hessian_approximation", "exact") == "exact"):
            plugin["hess_lag"] = problem.hess_lag
        t = time.perf_counter()
        try:
            cache[key] = ca.nlpsol("ipopt_" + problem.stage, "ipopt", problem.nlp(), plugin)
        except RuntimeError as exc:
            raise SolverError(f"ipopt: could not build the solver: {exc}") from exc
        problem.__dict__.setdefault("_ipopt_build_seconds", {})[key] = time.perf_counter() - t
    return cache[key], opts, problem._ipopt_build_seconds[key]


def solve(problem, options=None, x0=None, algorithm=None, lam_g0=None, lam_x0=None):
    """Solve ``problem`` with IPOPT; returns a Result (never raises for non-convergence).

    ``lam_g0`` (m,) and ``lam_x0`` (n,) are initial multipliers for a warm
    start (use with the option ``warm_start_init_point=yes``); the Result's
    ``multipliers`` holds the final ``lam_g`` and ``lam_x``.
    """
    if algorithm:
        raise SolverError(f"ipopt takes no algorithm (got ipopt:{algorithm})")
    with interrupt.watch():  # building a large solver takes seconds of native code
        solver, opts, build_s = build(problem, options)
    x0 = problem.x0 if x0 is None else np.asarray(x0, dtype=float).ravel()
    warm = {}
    if lam_g0 is not None:
        warm["lam_g0"] = np.asarray(lam_g0, dtype=float).ravel()
    if lam_x0 is not None:
        warm["lam_x0"] = np.asarray(lam_x0, dtype=float).ravel()
    t = time.perf_counter()
    multipliers = {}
    try:
        # CasADi makes a Ctrl-C into a warning and an error status: watch() raises it again
        with interrupt.watch():
            sol = solver(
                x0=x0, p=problem.p_value, lbx=problem.lbx, ubx=problem.ubx,
                lbg=problem.lbg, ubg=problem.ubg, **warm,
            )
        multipliers = {"lam_g": np.asarray(sol["lam_g"], dtype=float).ravel(),
                       "lam_x": np.asarray(sol["lam_x"], dtype=float).ravel()}
        stats = solver.stats()
        x = np.asarray(sol["x"], dtype=float).ravel()
        native = stats.get("return_status", "unknown")
        status = _STATUS.get(native, Status.ERROR)
        message = native
    except RuntimeError as exc:  # pragma: no cover - casadi raising despite error_on_fail
        stats, x, native, status, message = {}, x0.copy(), "exception", Status.ERROR, str(exc)
    seconds = time.perf_counter() - t
    its = stats.get("iterations", {}) if isinstance(stats, dict) else {}
    objs = list(its.get("obj", []))
    hist = [(seconds * (k + 1) / max(len(objs), 1), float(v)) for k, v in enumerate(objs)]
    f = problem.evaluate(x)
    if not np.isfinite(f) and status.ok:
        status, message = Status.NUMERICAL_TROUBLE, message + " (objective not finite)"
    return Result(
        x=x,
        objective=f,
        constraint_violation=problem.constraint_violation(x),
        status=status,
        solver="ipopt",
        native_status=native,
        message=message,
        iterations=int(stats.get("iter_count", 0)) if isinstance(stats, dict) else 0,
        evaluations=int(stats.get("n_call_nlp_f", 0)) if isinstance(stats, dict) else 0,
        gradient_evaluations=int(stats.get("n_call_nlp_grad_f", 0)) if isinstance(stats, dict) else 0,
        seconds=seconds,
        build_seconds=build_s,
        options=opts,
        history=hist,
        multipliers=multipliers,
    )
