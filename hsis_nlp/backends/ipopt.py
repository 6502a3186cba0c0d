"""IPOPT through ``casadi.nlpsol``, built once per (problem, options) and reused.

Options are IPOPT's own (``max_iter``, ``tol`` ...; the list comes from
IPOPT itself, :func:`ipopt_options`), plus ``"casadi.*"`` keys for the
nlpsol plugin. IPOPT refuses an unknown option or a value of the wrong kind
when the solver is built, before any iteration; :func:`check_options` turns
that refusal into a SolverError that names the option and the closest valid
name, and also refuses what CasADi would pass on silently (a fractional
value for an integer option).
"""

import contextlib
import functools
import io
import json
import os
import re
import sys
import tempfile
import time

import numpy as np

import casadi as ca

from . import coerce_option
from .. import interrupt
from ..errors import SolverError
from ..result import Result, Status
from .options import closest_name, unknown_option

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
#: the option that limits the wall time (seconds)
TIME_OPTION = "max_wall_time"
#: options IPOPT takes but does not document
_UNDOCUMENTED = {"sb"}
#: IPOPT evaluates the Problem's own CasADi functions (hsis_nlp.compare says which)
USES_PROBLEM_FUNCTIONS = True


def accepts(problem, algorithm=None):
    """IPOPT takes every Problem (any constraints, bounds, equalities)."""
    return not algorithm


def _flush_c_stdout():
    sys.stdout.flush()
    try:
        import ctypes

        ctypes.CDLL(None).fflush(None)
    except (OSError, AttributeError):  # pragma: no cover - no C library to ask
        pass


@functools.lru_cache(maxsize=1)
def _documentation():
    """The text of IPOPT's documentation of its options (this build's; empty if none)."""
    x = ca.MX.sym("x")
    opts = {"print_options_documentation": "yes", "print_options_mode": "doxygen",
            "print_advanced_options": "yes", "print_level": 5, "sb": "yes"}
    # IPOPT prints its documentation through CasADi, to Python's sys.stdout or to the
    # C stdout (file descriptor 1) depending on the build: catch both
    fd, path = tempfile.mkstemp(prefix="hsis-ipopt-options-")
    py_out = io.StringIO()
    _flush_c_stdout()
    saved = os.dup(1)
    try:
        os.dup2(fd, 1)
        try:
            with contextlib.redirect_stdout(py_out):
                ca.nlpsol("ipopt_options", "ipopt", {"x": x, "f": x ** 2},
                          {"ipopt": opts, "print_time": False})
        except RuntimeError:  # pragma: no cover - an IPOPT without this documentation
            pass
        finally:
            _flush_c_stdout()
            os.dup2(saved, 1)
        with open(path) as fh:
            text = fh.read() + py_out.getvalue()
    finally:
        os.close(saved)
        os.close(fd)
        os.unlink(path)
    return text


@functools.lru_cache(maxsize=1)
def ipopt_options():
    """IPOPT's options, from IPOPT's own documentation of this build.

    Returns
    -------
    dict of str to (str, tuple of str)
        ``name -> (kind, values)``: kind ``"integer"``, ``"real"`` or
        ``"string"``; ``values`` the valid settings of a string option
        (empty when any string is valid). Empty if IPOPT printed nothing.
    """
    text = _documentation()
    out = {}
    for block in text.split("\\anchor OPT_")[1:]:
        name = block.split(None, 1)[0]
        kind = next((k for k in ("integer", "real", "string") if f"this {k} option" in block),
                    None)
        values = tuple(v for v in re.findall(r"^ - ([^:\s]+):", block, flags=re.M))
        out[name] = (kind, () if "*" in values else values)
    return out


#: a number, and the relations of IPOPT's documented ranges: "0 < tol", "0 &le; max_iter",
#: "0 < x &le; 1"
_NUMBER, _RELATION = r"([-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?)", r"(<|&le;)"


@functools.lru_cache(maxsize=1)
def ipopt_ranges():
    """The valid ranges of IPOPT's numeric options, from its documentation.

    Returns
    -------
    dict of str to (float, bool, float, bool)
        ``name -> (low, low_strict, high, high_strict)`` (infinite where
        unbounded) for every integer or real option with a documented range.
    """
    out = {}
    for block in _documentation().split("\\anchor OPT_")[1:]:
        name = block.split(None, 1)[0]
        m = re.search(r"The valid range for this (?:integer|real) option is (.*?) and its "
                      r"default", block, flags=re.S)
        if not m or m.group(1).strip() == "unrestricted":
            continue
        text = " ".join(m.group(1).split())
        lo = re.match(_NUMBER + r"\s*" + _RELATION + r"\s*" + re.escape(name), text)
        hi = re.search(re.escape(name) + r"\s*" + _RELATION + r"\s*" + _NUMBER, text)
        out[name] = (float(lo.group(1)) if lo else -np.inf, bool(lo) and lo.group(2) == "<",
                     float(hi.group(2)) if hi else np.inf, bool(hi) and hi.group(1) == "<")
    return out


def _range_words(bounds):
    lo, lo_strict, hi, hi_strict = bounds
    words = []
    if np.isfinite(lo):
        words.append(f"{'>' if lo_strict else '>='} {lo:g}")
    if np.isfinite(hi):
        words.append(f"{'<' if hi_strict else '<='} {hi:g}")
    return " and ".join(words)


def check_options(options, algorithm=None):
    """:data:`DEFAULTS` under ``options``, checked against IPOPT's own option list.

    Strings are converted as from the command line (``"100"`` -> 100).

    Raises
    ------
    SolverError
        An option IPOPT does not know (with the closest name), a string for
        a number, a number for a string, a fractional value for an integer,
        or a setting a string option does not have.
    """
    if algorithm:
        raise SolverError(f"ipopt takes no algorithm (got ipopt:{algorithm})")
    given = {k: coerce_option(v) for k, v in (options or {}).items()}
    known = ipopt_options()
    for key, v in given.items():
        if key.startswith("casadi.") or key in _UNDOCUMENTED or not known:
            continue
        if key not in known:
            raise unknown_option("ipopt", key, known)
        kind, values = known[key]
        number = isinstance(v, (int, float)) and not isinstance(v, bool)
        if kind == "integer" and not (number and float(v).is_integer()):
            raise SolverError(f"ipopt: option {key} must be an integer, got {v!r}")
        if kind == "real" and not number:
            raise SolverError(f"ipopt: option {key} must be a number, got {v!r}")
        if kind == "string" and not isinstance(v, str):
            raise SolverError(f"ipopt: option {key} must be a string"
                              + (f" (one of {', '.join(values)})" if values else "")
                              + f", got {v!r}")
        if number and kind in ("integer", "real"):
            lo, lo_strict, hi, hi_strict = ipopt_ranges().get(key, (-np.inf, False,
                                                                   np.inf, False))
            inside = ((v > lo if lo_strict else v >= lo) and (v < hi if hi_strict else v <= hi))
            if not inside:  # NaN too
                bounds = ipopt_ranges().get(key)
                raise SolverError(f"ipopt: option {key} must be "
                                  + (_range_words(bounds) if bounds else "a number")
                                  + f" (IPOPT's range), got {v!r}")
        if kind == "string" and values and v not in values:
            raise SolverError(f"ipopt: option {key} must be one of {', '.join(values)}, got "
                              f"{v!r}{closest_name(v, values)}")
    return {**DEFAULTS, **given}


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
    if any(isinstance(v, float) and not v.is_integer() for v in opts.values()):
        # CasADi truncates a fractional value of an integer option without a word:
        # check such values against IPOPT's list (read once per process)
        check_options(options)
    key = json.dumps(opts, sort_keys=True, default=str)
    cache = problem.solver_cache.setdefault("ipopt", {})
    seconds = problem.solver_cache.setdefault("ipopt_build_seconds", {})
    if key not in cache:
        ipopt_opts = {k: v for k, v in opts.items() if not k.startswith("casadi.")}
        plugin = {k[len("casadi."):]: v for k, v in opts.items() if k.startswith("casadi.")}
        plugin.setdefault("print_time", False)
        plugin.setdefault("error_on_fail", False)
        plugin["ipopt"] = ipopt_opts
        t = time.perf_counter()  # the problem's own exact Hessian is part of the build
        if ipopt_opts.get("hessian_approximation", "exact") == "exact":
            hess_lag = problem.hessian_of_lagrangian()
            if hess_lag is not None:
                plugin["hess_lag"] = hess_lag
        try:
            cache[key] = ca.nlpsol("ipopt_" + problem.stage, "ipopt", problem.nlp(), plugin)
        except RuntimeError as exc:
            # IPOPT refused an option: say which (check_options), else CasADi's words
            check_options(options)
            raise SolverError(f"ipopt: could not build the solver: {exc}") from exc
        seconds[key] = time.perf_counter() - t
    return cache[key], opts, seconds[key]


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
    result = Result.at(
        problem, x, status, "ipopt",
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
    if not np.isfinite(result.objective) and status.ok:
        result.status = Status.NUMERICAL_TROUBLE
        result.message += " (objective not finite)"
    return result
