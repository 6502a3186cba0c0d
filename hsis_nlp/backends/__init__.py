"""Solver back-ends and their registry.

``solve(problem, "ipopt")``, ``solve(problem, "nlopt:LD_SLSQP")``,
``solve(problem, "alternating")``: every back-end takes a Problem and returns
a Result; not converging is a Result, not an exception.

The contract of a back-end module (what :func:`accepts`, :func:`time_option`,
:func:`check_options` and :func:`solve` here read)::

    DEFAULTS = {...}                  # its options and their defaults
    TIME_OPTION = "max_time"          # the option that limits the wall time (s)
    def accepts(problem, algorithm=None) -> bool     # can it take this Problem?
    def check_options(options, algorithm=None) -> dict
        # DEFAULTS under options; SolverError naming an unknown option (and the
        # closest valid name) or a value of the wrong type
    def solve(problem, options=None, x0=None, algorithm=None, **warm) -> Result
"""

import importlib

import numpy as np

from ..errors import SolverError

#: back-end name -> module that defines ``solve(problem, options, algorithm)``
BACKENDS = {
    "ipopt": "hsis_nlp.backends.ipopt",
    "nlopt": "hsis_nlp.backends.nlopt",
    "alternating": "hsis_nlp.backends.alternating",
    "barrier": "hsis_nlp.backends.barrier",
    "varpro": "hsis_nlp.backends.varpro",
}


def coerce_option(v):
    """An option value from the command line: ``"100"`` -> 100, ``"1e-8"`` -> 1e-08, else as given."""
    if isinstance(v, str):
        for cast in (int, float):
            try:
                return cast(v)
            except ValueError:
                pass
    return v


def parse_solver(name):
    """Split ``"nlopt:LD_SLSQP"`` into ``("nlopt", "LD_SLSQP")``; check the name."""
    base, _, algo = str(name).partition(":")
    base = base.strip().lower()
    if base not in BACKENDS:
        raise SolverError(
            f"solver: unknown back-end {name!r}; expected one of "
            f"{', '.join(sorted(BACKENDS))} (nlopt takes an algorithm: nlopt:LD_SLSQP)"
        )
    return base, (algo.strip() or None)


def get_backend(name):
    """The module of a back-end by name."""
    base, _ = parse_solver(name)
    try:
        return importlib.import_module(BACKENDS[base])
    except ImportError as exc:  # pragma: no cover - depends on the install
        raise SolverError(f"solver {base!r} is not available: {exc}") from exc


def accepts(problem, solver):
    """True when the back-end ``solver`` (``"nlopt:LD_MMA"`` ...) can take ``problem``."""
    base, algo = parse_solver(solver)
    return bool(get_backend(base).accepts(problem, algo))


def time_option(solver):
    """The name of the option that limits ``solver``'s wall time (seconds)."""
    return get_backend(solver).TIME_OPTION


def check_options(solver, options):
    """The back-end's defaults under ``options``, checked before any solve.

    Raises
    ------
    SolverError
        An unknown option (naming the closest valid one) or a value of the
        wrong type.
    """
    base, algo = parse_solver(solver)
    return get_backend(base).check_options(options, algo)


def recommended_options(problem, solver, options=None):
    """The options ``problem`` recommends to ``solver`` that ``options`` does not set.

    A problem declares them in ``problem.recommended_options`` (by back-end
    name, then by full solver name: ``"nlopt"``, then ``"nlopt:LD_SLSQP"``);
    a closest flat whose exact Hessian is slow to build recommends IPOPT's
    ``hessian_approximation=limited-memory``.

    Parameters
    ----------
    problem : Problem
    solver : str
        ``"ipopt"``, ``"nlopt:LD_SLSQP"`` ...
    options : dict, optional
        The caller's options: every key set there is left out (the caller wins).

    Returns
    -------
    dict
    """
    base, algo = parse_solver(solver)
    declared = getattr(problem, "recommended_options", None) or {}
    out = {}
    for key in dict.fromkeys([base, f"{base}:{algo}" if algo else base]):
        out.update(declared.get(key) or {})
    given = options or {}
    return {k: v for k, v in out.items() if k not in given}


def _start_point(x0, n):
    """``x0`` as a finite real (n,) array, or SolverError saying what it is instead."""
    try:
        a = np.asarray(x0)
        if np.iscomplexobj(a):
            raise TypeError("complex numbers")
        a = np.asarray(a, dtype=float).ravel()
    except (TypeError, ValueError) as exc:
        raise SolverError(f"solve: x0 must be {n} real numbers ({exc})") from None
    if a.size != n:
        raise SolverError(f"solve: x0 has {a.size} entries, the problem has {n} variables")
    if not np.isfinite(a).all():
        raise SolverError("solve: x0 holds NaN or Inf; give a finite start (or none: the "
                          "problem's own)")
    return a


def solve(problem, solver="ipopt", options=None, x0=None, recommended=True, **warm):
    """Solve ``problem`` with the named back-end.

    Parameters
    ----------
    problem : Problem
    solver : str
        ``"ipopt"``, ``"nlopt:ALGORITHM"`` or ``"alternating"``.
    options : dict, optional
        Back-end options.
    x0 : (n,) float array, optional
        Initial point (default ``problem.x0``).
    recommended : bool
        Apply the options the problem recommends to this solver
        (:func:`recommended_options`) under ``options``: an option given in
        ``options`` always wins. The ones applied are in the Result's
        ``recommended_options`` (and in its ``options``).
    **warm
        Back-end specific warm-start data (IPOPT: ``lam_g0``, ``lam_x0``).

    Returns
    -------
    Result
    """
    from ..problem import Problem

    if not isinstance(problem, Problem):
        raise SolverError(f"solve: expected a Problem (e.g. from load_problem), got "
                          f"{type(problem).__name__}")
    if not isinstance(solver, str):
        raise SolverError(f"solve: solver must be a name such as 'ipopt', got {solver!r}")
    if options is not None and not isinstance(options, dict):
        raise SolverError(f"solve: options must be a dict of option -> value, got {options!r}")
    if x0 is not None:
        x0 = _start_point(x0, problem.n)
    base, algo = parse_solver(solver)
    options = dict(options or {})
    applied = recommended_options(problem, solver, options) if recommended else {}
    result = get_backend(base).solve(problem, options={**applied, **options}, x0=x0,
                                     algorithm=algo, **warm)
    result.recommended_options = dict(applied)
    return result
