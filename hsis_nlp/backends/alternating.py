"""Alternating least squares for bilinear problems (the HSIS authors' flat solver).

For the closest flat: given the flat, each vertex's coordinates ``z_i`` in
closed form; given all ``z_i``, the flat ``W = [p, B]`` by one linear least
squares (a 4H x 4H normal matrix shared by all 3P rows). Each sweep cannot
increase ``E``. With ``extrapolate`` (default) each sweep also tries the
point ``W + alpha (W_new - W)`` and keeps it when it is lower (a line search
along the sweep direction, which removes most of ALS's slow zig-zag).
"""

import time

import numpy as np

from ..bilinear import flat_coordinates, handles_given_coefficients
from ..errors import SolverError
from ..result import Result, Status

DEFAULTS = {"max_iter": 1000, "tol": 1e-8, "atol": 1e-15, "max_time": 600.0,
            "extrapolate": True}


def _flag(v):
    if isinstance(v, str):
        return v.strip().lower() in ("1", "true", "yes", "on")
    return bool(v)


def solve(problem, options=None, x0=None, algorithm=None, callback=None):
    """Alternating least squares on a problem with a ``flat_bilinear_lsq`` structure.

    Options: ``max_iter``, ``tol`` (stop when the relative decrease of one
    sweep is below it), ``atol`` (stop when the mean squared residual per
    coordinate is below it: an exact fit), ``max_time`` (seconds),
    ``extrapolate``.
    ``callback(iteration, energy)`` is called after every sweep.
    """
    st = getattr(problem, "structure", None)
    if not st or st.get("kind") != "flat_bilinear_lsq":
        raise SolverError(
            f"alternating: the {problem.stage} problem has no bilinear least-squares "
            "structure; this back-end solves closest-flat problems only (use ipopt or nlopt)"
        )
    opts = dict(DEFAULTS)
    opts.update(options or {})
    max_iter, tol = int(opts["max_iter"]), float(opts["tol"])
    max_time, extrap = float(opts["max_time"]), _flag(opts["extrapolate"])
    vb, Y, to_W, to_x = st["vb"], st["Y"], st["to_W"], st["to_x"]
    N = vb.shape[0]
    x0 = problem.x0 if x0 is None else np.asarray(x0, dtype=float).ravel()
    t0 = time.perf_counter()
    W = to_W(x0)
    z, e = flat_coordinates(W, vb, Y)
    E = float(e.sum())
    hist = [(0.0, E)]
    alpha, status, message, it = 2.0, Status.ITERATION_LIMIT, "iteration limit", 0
    for it in range(1, max_iter + 1):
        Wn = handles_given_coefficients(np.column_stack([np.ones(N), z]), vb, Y)
        zn, en = flat_coordinates(Wn, vb, Y)
        En = float(en.sum())
        if extrap:
            We = W + alpha * (Wn - W)
            ze, ee = flat_coordinates(We, vb, Y)
            Ee = float(ee.sum())
            if Ee < En:
                Wn, zn, En = We, ze, Ee
                alpha = min(alpha * 1.5, 50.0)
            else:
                alpha = max(2.0, alpha / 2)
        dec = (E - En) / max(E, 1e-300)
        if En <= E:
            W, z, E = Wn, zn, En
        hist.append((time.perf_counter() - t0, E))
        if callback is not None:
            callback(it, E)
        if not np.isfinite(E):
            status, message = Status.NUMERICAL_TROUBLE, "energy not finite"
            break
        if E <= float(opts["atol"]) * Y.size:
            status, message = Status.SUCCESS, f"exact fit: mean squared residual {E / Y.size:.2e}"
            break
        if dec < tol:
            status, message = Status.SUCCESS, f"relative decrease {dec:.2e} < tol {tol:g}"
            break
        if time.perf_counter() - t0 > max_time:
            status, message = Status.TIME_LIMIT, f"time limit {max_time:g} s"
            break
    seconds = time.perf_counter() - t0
    try:
        x = to_x(W)
    except Exception as exc:  # the flat left the chart: report, keep the start
        return Result(x=x0, objective=problem.evaluate(x0),
                      constraint_violation=problem.constraint_violation(x0),
                      status=Status.ERROR, solver="alternating", message=str(exc),
                      iterations=it, seconds=seconds, options=opts, history=hist)
    return Result(
        x=x,
        objective=problem.evaluate(x),
        constraint_violation=problem.constraint_violation(x),
        status=status,
        solver="alternating",
        native_status=status.value,
        message=message,
        iterations=it,
        evaluations=2 * it + 1 if extrap else it + 1,
        gradient_evaluations=0,
        seconds=seconds,
        options=opts,
        history=hist,
    )
