"""The reference of a saved problem from a long solve: the lowest objective a long run reaches.

::

    ref, how = long_run_reference(problem, max_time=600)      # varpro, tol 0
    save_problem(path, problem, reference=ref, provenance={"reference": how})

A closest-flat problem is not solved to a certificate: its reference is the
objective of one long run of a back-end with its optimality tolerance at 0
(so it stops at ``max_time`` or when it cannot move), from the problem's own
initial point, with a stated tolerance (:data:`OBJECTIVE_RTOL` of the value).
``hsis compare`` then says which solver reaches it and how fast. Used by
``hsis skin --save-problems DIR --reference-time S`` and by
``problems/converge_recipes.py`` (the recipes' references); never by default,
because it takes minutes.
"""

import math

from .backends import solve, time_option
from .errors import HsisError
from .problem_file import reference_from

#: the reference tolerance of a long run, relative to its objective: a run that is
#: still falling slowly at its end is within this of its limit (see TUNING.md)
OBJECTIVE_RTOL = 1e-3
#: the back-end and options of the long run, per stage
LONG_RUN = {"closest_flat": ("varpro", {"tol": 0.0, "max_iter": 10 ** 9})}


def long_run_reference(problem, max_time, solver=None, options=None):
    """Run one long solve of ``problem`` and make its result the problem's reference.

    Parameters
    ----------
    problem : Problem
        A stage with an entry in :data:`LONG_RUN` (the closest flat), unless
        ``solver`` is given.
    max_time : float
        Seconds of the solve (its time limit).
    solver : str, optional
        Back-end (default the stage's in :data:`LONG_RUN`).
    options : dict, optional
        Over the stage's options of :data:`LONG_RUN`.

    Returns
    -------
    (dict, dict)
        The reference (objective, ``objective_tol`` = :data:`OBJECTIVE_RTOL`
        times it, E_RMS where the stage has one, solver, status, options)
        and how it was obtained (for the manifest's provenance).

    Raises
    ------
    HsisError
        ``max_time`` not positive, a stage without a long-run back-end, or a
        solve that ends without a finite feasible objective.
    """
    max_time = float(max_time)
    if not max_time > 0:
        raise HsisError(f"reference: the long run's time must be > 0 seconds, got {max_time}; "
                        "give the seconds the reference solve may take")
    default_solver, default_opts = LONG_RUN.get(problem.stage, (None, {}))
    solver = solver or default_solver
    if solver is None:
        raise HsisError(f"reference: no long-run solver for a {problem.stage} problem; "
                        f"name one (solver=...), stages with a default: {sorted(LONG_RUN)}")
    if solver == default_solver:
        opts = {**default_opts, **(options or {}), "max_time": max_time}
    else:
        opts = dict(options or {})
        opts.setdefault(time_option(solver), max_time)
    res = solve(problem, solver, opts)
    if not math.isfinite(res.objective) or res.constraint_violation > 1e-6:
        raise HsisError(f"reference: the long run ({solver}) ended with objective "
                        f"{res.objective} and violation {res.constraint_violation}; no reference")
    f = float(res.objective)
    ref = reference_from(problem, res, objective_tol=OBJECTIVE_RTOL * abs(f))
    how = {
        "how": (f"the lowest objective of one long run: {solver} with "
                + ", ".join(f"{k}={v}" for k, v in sorted(opts.items()))
                + f" from the problem's initial point, {res.iterations} iterations in "
                f"{res.seconds:.0f} s, status {ref['status']}"),
        "solver": solver,
        # every option the solver ran with (its defaults too: they change between versions)
        "options": dict(res.options or opts),
        "iterations": int(res.iterations),
        "seconds": float(res.seconds),
        "status": ref["status"],
        "optimality": None if res.optimality is None else float(res.optimality),
        "tolerance": f"{OBJECTIVE_RTOL:g} x objective",
    }
    ref["note"] = how["how"]
    return ref, how
