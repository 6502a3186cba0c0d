"""Small hand-made and synthetic Problems shared by the back-end, file and compare tests.

Each hand-made problem comes with its known solution, so that the tests can
check every back-end against the truth and not only against each other.
"""

import functools

import casadi as ca
import numpy as np

from hsis_nlp.problem import Problem


def rosenbrock():
    """Unconstrained Rosenbrock, minimum 0 at (1, 1), infinite bounds."""
    x = ca.MX.sym("x", 2)
    f = (1 - x[0]) ** 2 + 100 * (x[1] - x[0] ** 2) ** 2
    p = Problem(stage="test", x=x, f=f, g=None, lbx=-np.inf, ubx=np.inf, lbg=None, ubg=None,
                x0=[-1.2, 1.0], name="rosenbrock")
    p.solution = np.array([1.0, 1.0])
    return p


def bounded_quadratic():
    """min ||x - c||^2 with a box that cuts off c: solution clip(c, box); one side infinite."""
    x = ca.MX.sym("x", 3)
    c = np.array([2.0, -3.0, 0.5])
    p = Problem(stage="test", x=x, f=ca.sumsqr(x - ca.DM(c)), g=None,
                lbx=[-1.0, -1.0, -np.inf], ubx=[1.0, np.inf, np.inf], lbg=None, ubg=None,
                x0=[0.0, 0.0, 0.0], name="bounded_quadratic")
    p.solution = np.array([1.0, -1.0, 0.5])
    return p


def equality_qp():
    """min ||x - (1, 2, 3)||^2 s.t. sum x = 1 and x0 - x1 <= 0.5 (two-sided form, one side inf).

    Solution: the projection onto the plane, (-2/3, 1/3, 4/3); the inequality
    is inactive (x0 - x1 = -1).
    """
    x = ca.MX.sym("x", 3)
    f = ca.sumsqr(x - ca.DM([1.0, 2.0, 3.0]))
    g = ca.vertcat(x[0] + x[1] + x[2], x[0] - x[1])
    p = Problem(stage="test", x=x, f=f, g=g, lbx=None, ubx=None,
                lbg=[1.0, -np.inf], ubg=[1.0, 0.5], x0=[0.0, 0.0, 0.0], name="equality_qp")
    p.solution = np.array([-2.0, 1.0, 4.0]) / 3.0
    return p


def disc():
    """min (x - 2)^2 + (y - 1)^2 s.t. 0.25 <= x^2 + y^2 <= 1 (a two-sided inequality).

    Solution (2, 1)/sqrt(5), objective (sqrt(5) - 1)^2.
    """
    x = ca.MX.sym("x", 2)
    f = (x[0] - 2) ** 2 + (x[1] - 1) ** 2
    g = ca.sumsqr(x)
    p = Problem(stage="test", x=x, f=f, g=g, lbx=None, ubx=None, lbg=[0.25], ubg=[1.0],
                x0=[0.6, 0.0], name="disc")
    p.solution = np.array([2.0, 1.0]) / np.sqrt(5.0)
    return p


HAND_MADE = {
    "rosenbrock": rosenbrock,
    "bounded_quadratic": bounded_quadratic,
    "equality_qp": equality_qp,
    "disc": disc,
}


@functools.lru_cache(maxsize=None)
def _synthetic_problems():
    from hsis_nlp.pipeline import skin
    from hsis_nlp.synthetic import make_animation

    anim = make_animation(n_handles=3, n_poses=2, shape="tube", resolution=6, noise=0.001,
                          seed=5)
    probs = []
    skin(anim, handles=3, refine=False, problems_out=probs)
    return {p.stage: p for p in probs}


def synthetic(stage):
    """A small synthetic problem of a pipeline stage (N=92, P=2, H=3), built once.

    Parameters
    ----------
    stage : {"closest_flat", "mves", "weights"}
    """
    return _synthetic_problems()[stage]
