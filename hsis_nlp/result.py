"""One result type for every solver back-end, and the shared status vocabulary."""

import enum
import json
from dataclasses import dataclass, field

import numpy as np

from .jsonable import jsonable


class Status(str, enum.Enum):
    """Outcome of a solve, the same words for every back-end."""

    SUCCESS = "success"
    ACCEPTABLE = "acceptable"
    ITERATION_LIMIT = "iteration_limit"
    TIME_LIMIT = "time_limit"
    INFEASIBLE = "infeasible"
    NUMERICAL_TROUBLE = "numerical_trouble"
    ERROR = "error"

    @property
    def ok(self):
        """True for success and acceptable: the point can be used as a solution."""
        return self in (Status.SUCCESS, Status.ACCEPTABLE)


@dataclass
class Result:
    """What a back-end returns for one solve of one Problem.

    ``objective`` and ``constraint_violation`` are recomputed by the Problem
    at ``x``, never copied from the solver's own report.

    Parameters
    ----------
    x : (n,) float array
        The final point (the best point seen when the solver stopped early).
    objective : float
        ``problem.evaluate(x)``.
    constraint_violation : float
        ``problem.constraint_violation(x)`` (max-norm of bound and constraint
        violation).
    status : Status
    solver : str
        Back-end name, e.g. ``"ipopt"`` or ``"nlopt:LD_SLSQP"``.
    native_status : str or int
        The solver's own return code.
    message : str
        The solver's own message (or the reason for ``Status.ERROR``).
    iterations, evaluations : int
        Iterations, and objective evaluations (gradient evaluations in
        ``gradient_evaluations``).
    seconds : float
        Wall time of the solve (excluding building the solver).
    options : dict
        Options used.
    history : list of (seconds, objective) pairs
        Per-iteration objective, for plots (may be empty).
    multipliers : dict
        Final Lagrange multipliers where the back-end gives them
        (``lam_g`` (m,), ``lam_x`` (n,)); empty otherwise.
    optimality : float, optional
        The back-end's own stationarity measure at ``x`` where it has one
        (the ``varpro`` back-end: the relative decrease one more ALS
        half-step would give; the ``barrier`` back-end: its KKT error);
        None otherwise.
    recommended_options : dict
        The options the problem recommended that were applied because the
        caller did not set them (:func:`hsis_nlp.backends.solve`; also in
        ``options``).
    """

    x: np.ndarray
    objective: float
    constraint_violation: float
    status: Status
    solver: str
    native_status: object = None
    message: str = ""
    iterations: int = 0
    evaluations: int = 0
    gradient_evaluations: int = 0
    seconds: float = 0.0
    build_seconds: float = 0.0
    options: dict = field(default_factory=dict)
    history: list = field(default_factory=list)
    multipliers: dict = field(default_factory=dict)
    optimality: float = None
    recommended_options: dict = field(default_factory=dict)

    @classmethod
    def at(cls, problem, x, status, solver, **fields):
        """The Result of ``solver`` at the point ``x`` of ``problem``.

        ``objective`` and ``constraint_violation`` are the problem's own
        numbers at ``x`` (:func:`point_values`); ``fields`` are the other
        attributes (``message``, ``iterations`` ...).

        Parameters
        ----------
        problem : Problem
        x : (n,) float array
        status : Status
        solver : str
        """
        x = np.asarray(x, dtype=float).ravel()
        f, violation = point_values(problem, x)
        return cls(x=x, objective=f, constraint_violation=violation, status=status,
                   solver=solver, **fields)

    @property
    def ok(self):
        """True when the status is success or acceptable."""
        return Status(self.status).ok

    def summary(self):
        """JSON-ready dict of everything but ``x``."""
        return {
            "solver": self.solver,
            "status": Status(self.status).value,
            "native_status": jsonable(self.native_status),
            "message": self.message,
            "objective": float(self.objective),
            "constraint_violation": float(self.constraint_violation),
            "iterations": int(self.iterations),
            "evaluations": int(self.evaluations),
            "gradient_evaluations": int(self.gradient_evaluations),
            "seconds": float(self.seconds),
            "build_seconds": float(self.build_seconds),
            "options": jsonable(self.options),
            "recommended_options": jsonable(self.recommended_options),
            **({} if self.optimality is None else {"optimality": float(self.optimality)}),
        }

    def to_json(self, include_x=True):
        """The result as a JSON string (``x`` and history included by default)."""
        d = self.summary()
        if include_x:
            d["x"] = [float(v) for v in np.asarray(self.x).ravel()]
            d["history"] = [[float(t), float(f)] for t, f in self.history]
        return json.dumps(d, indent=1)


def point_values(problem, x):
    """``(objective, constraint violation)`` of ``problem`` at ``x``, computed by the problem.

    NaN and inf when the problem cannot evaluate ``x`` (a CasADi error).

    Parameters
    ----------
    problem : Problem
    x : (n,) float array

    Returns
    -------
    (float, float)
    """
    try:
        return problem.evaluate(x), problem.constraint_violation(x)
    except RuntimeError:
        return float("nan"), float("inf")
