"""Alternating least squares for bilinear problems (the HSIS authors' flat solver).

For the closest flat: given the flat, each vertex's coordinates ``z_i`` in
closed form; given all ``z_i``, the flat ``W = [p, B]`` by one linear least
squares (a 4H x 4H normal matrix shared by all 3P rows). Each sweep cannot
increase ``E``. With ``extrapolate`` (default) each sweep also tries the
point ``W + alpha (W_new - W)`` and keeps it when it is lower (a line search
along the sweep direction, which removes most of ALS's slow zig-zag).

ALS needs many sweeps, and early sweeps need few vertices: with
``warmup_fraction`` the first ``warmup_iter`` sweeps run on a fixed random
subsample of the vertices (the flat has ``12 P H`` unknowns and each vertex
gives ``3P`` equations, so a few thousand vertices pin it well), then the
sweeps go on with every vertex from where the subsample left off (the
pipeline's schedule is ``hsis_nlp.pipeline.FLAT_DEFAULTS``; its
measurements are in TUNING.md). The half-steps work on the coefficients as
rows (H, N) and on packed Gram matrices
(:func:`~hsis_nlp.bilinear._augmented_gram`), with the per-vertex
constants computed once per vertex set.
"""

import time

import numpy as np

from ..bilinear import PRINCIPAL_ACCEPT, PRINCIPAL_RTOL, flat_constants, flat_energy
from ..flat_data import FlatData, total_energy
from ..errors import SolverError
from ..problem import BilinearLSQ
from ..result import Result, Status
from .options import check_nonnegative, check_options as _check_options

#: every option and its default (see :func:`solve`)
DEFAULTS = {"max_iter": 1000, "tol": 1e-8, "atol": 1e-15, "max_time": 600.0,
            "extrapolate": True, "warmup_fraction": 0.0, "warmup_iter": 200,
            "warmup_min_vertices": 1000, "seed": 0, "principal_rtol": PRINCIPAL_RTOL}
#: the option that limits the wall time (seconds)
TIME_OPTION = "max_time"
#: extrapolation step ``alpha`` along the sweep: start, growth on success (up to the
#: largest), halving on failure (down to the start)
ALPHA_START, ALPHA_GROW, ALPHA_MAX = 2.0, 1.5, 50.0


def accepts(problem, algorithm=None):
    """True for problems with a :class:`~hsis_nlp.problem.BilinearLSQ` structure (closest flats)."""
    return isinstance(problem.structure, BilinearLSQ)


def check_options(options, algorithm=None):
    """:data:`DEFAULTS` under ``options``, checked (SolverError naming a bad option)."""
    opts = _check_options("alternating", options, DEFAULTS)
    check_nonnegative("alternating", opts, DEFAULTS)
    if not 0.0 <= opts["warmup_fraction"] <= 1.0:
        raise SolverError(f"alternating: warmup_fraction must be in [0, 1], got "
                          f"{opts['warmup_fraction']}")
    return opts


def _sweeps(W, vb, Y, max_iter, tol, atol, deadline, extrap, callback=None, it0=0, scale=1.0,
            constants=None, tail=0.0, size=None, floor=0.0):
    """ALS sweeps from ``W`` on the vertices ``vb``, ``Y``; the best point and why it stopped.

    ``constants`` is :func:`~hsis_nlp.bilinear.flat_constants` of ``vb``, ``Y``
    (computed when omitted). The coefficients stay as rows ``[1, z_i, 1]``
    (H+1, N_j), the layout both half-steps use, one array for each vertex
    part of :class:`~hsis_nlp.flat_data.FlatData` (side by side on large
    data). On principal coordinates
    (:func:`~hsis_nlp.bilinear.principal_coordinates`), ``tail`` is added to
    every energy and ``size`` is the full data's number of values; the
    sweeps stop (ITERATION_LIMIT) once the energy is at most ``floor``.
    """
    size = Y.size if size is None else size
    data = FlatData(vb, Y, constants)

    C, e = data.flat_solve(W)  # each part's rows [1, z, 1]
    E = total_energy(e, tail)
    hist = []
    alpha, status, message, it = ALPHA_START, Status.ITERATION_LIMIT, "iteration limit", 0
    for it in range(1, max_iter + 1):
        Wn = data.handles(C)
        Cn, en = data.flat_solve(Wn)
        En = total_energy(en, tail)
        if extrap:
            We = W + alpha * (Wn - W)
            Ce, ee = data.flat_solve(We)
            Ee = total_energy(ee, tail)
            if Ee < En:
                Wn, Cn, En = We, Ce, Ee
                alpha = min(alpha * ALPHA_GROW, ALPHA_MAX)
            else:
                alpha = max(ALPHA_START, alpha / 2)
        dec = (E - En) / max(E, 1e-300)
        if En <= E:
            W, C, E = Wn, Cn, En
        hist.append((time.perf_counter(), E))
        if callback is not None:
            callback(it0 + it, E * scale)
        if not np.isfinite(E):
            status, message = Status.NUMERICAL_TROUBLE, "energy not finite"
            break
        if E <= atol * size:
            status, message = Status.SUCCESS, f"exact fit: mean squared residual {E / size:.2e}"
            break
        if 0 <= dec < tol:
            status, message = Status.SUCCESS, f"relative decrease {dec:.2e} < tol {tol:g}"
            break
        if E <= floor:
            break
        if time.perf_counter() > deadline:
            status, message = Status.TIME_LIMIT, "time limit"
            break
    return W, E, status, message, it, hist


def solve(problem, options=None, x0=None, algorithm=None, callback=None):
    """Alternating least squares on a problem with a ``flat_bilinear_lsq`` structure.

    Options: ``max_iter`` (sweeps over every vertex), ``tol`` (stop when
    the relative decrease of one sweep is below it), ``atol`` (stop when the
    mean squared residual per coordinate is below it: an exact fit),
    ``max_time`` (seconds, both phases), ``extrapolate``,
    ``warmup_fraction`` (0 = no warm-up; else the fraction of the vertices
    the first ``warmup_iter`` sweeps use, skipped when that is fewer than
    ``warmup_min_vertices``: then the full phase gets the warm-up's work
    instead, ``warmup_iter * warmup_fraction`` more sweeps), ``seed`` (of
    the subsample), ``principal_rtol`` (sweep on the data's principal
    coordinates, :func:`~hsis_nlp.bilinear.principal_coordinates`, dropping
    directions that hold at most this fraction of the start's energy; the
    sweeps go on with the full data when that is not negligible
    (:data:`~hsis_nlp.bilinear.PRINCIPAL_ACCEPT`) at the energy reached; 0
    for none).
    ``callback(iteration, energy)`` is called after every sweep (warm-up
    sweeps report the subsample's energy scaled by ``N / n_sub``).
    """
    if not accepts(problem):
        raise SolverError(
            f"alternating: the {problem.stage} problem has no bilinear least-squares "
            "structure; this back-end solves closest-flat problems only (use ipopt or nlopt)"
        )
    opts = check_options(options)
    max_iter, tol, atol = opts["max_iter"], opts["tol"], opts["atol"]
    max_time, extrap = opts["max_time"], opts["extrapolate"]
    frac = opts["warmup_fraction"]
    st = problem.structure
    vb, Y, to_W, to_x = st.vb, st.Y, st.to_W, st.to_x
    N = vb.shape[0]
    x0 = problem.x0 if x0 is None else np.asarray(x0, dtype=float).ravel()
    t0 = time.perf_counter()
    deadline = t0 + max_time
    W = to_W(x0)
    cst = flat_constants(vb, Y)
    E0 = flat_energy(W, vb, Y, cst)
    hist = [(0.0, E0)]
    # the sweeps on the data's principal coordinates, the energy they cannot explain added
    pc = st.principal_coordinates(opts["principal_rtol"] * E0)
    Yw, cw, tail = (Y, cst, 0.0) if pc is None else (pc.Y, flat_constants(vb, pc.Y), pc.tail)
    if pc is not None:
        W = pc.reduce(W)
    n_sub = int(round(frac * N))
    warm_it = 0
    if 0 < frac < 1 and n_sub >= int(opts["warmup_min_vertices"]) and int(opts["warmup_iter"]) > 0:
        idx = np.sort(np.random.default_rng(int(opts["seed"])).permutation(N)[:n_sub])
        Ws, _, _, _, warm_it, _ = _sweeps(W, vb[idx], Yw[idx], int(opts["warmup_iter"]), 0.0,
                                          atol, deadline, extrap, callback, scale=N / n_sub,
                                          tail=tail * n_sub / N, size=Y.size * n_sub / N)
        # keep the warm-up only if it helped the whole problem
        Ew = flat_energy(Ws, vb, Yw, cw) + tail
        if Ew < E0:
            W = Ws
            hist.append((time.perf_counter() - t0, Ew))
    elif 0 < frac < 1:
        # too few vertices to subsample: the warm-up's work in full sweeps instead
        max_iter += int(round(int(opts["warmup_iter"]) * frac))
    # on principal coordinates until the energy they leave out would matter
    W, E, status, message, it, h = _sweeps(W, vb, Yw, max_iter, tol, atol, deadline, extrap,
                                           callback, it0=warm_it, constants=cw, tail=tail,
                                           size=Y.size, floor=tail / PRINCIPAL_ACCEPT)
    hist += [(t - t0, e) for t, e in h]
    pc_note = ""
    if pc is not None:
        W = pc.lift(W)
        reduced = it
        if (tail > PRINCIPAL_ACCEPT * E and it < max_iter
                and status not in (Status.TIME_LIMIT, Status.NUMERICAL_TROUBLE)):
            # the dropped directions matter at this energy: on with the full data
            W, E, status, message, more, h = _sweeps(W, vb, Y, max_iter - it, tol, atol,
                                                     deadline, extrap, callback,
                                                     it0=warm_it + it, constants=cst)
            hist += [(t - t0, e) for t, e in h]
            it += more
        if it:
            pc_note = (f"; {reduced} sweeps on {pc.U.shape[1]} of {Y.shape[1]} principal "
                       f"coordinates of the data, {it - reduced} on all")
    if status is Status.TIME_LIMIT:
        message = f"time limit {max_time:g} s"
    if warm_it:
        message += f" (after {warm_it} warm-up sweeps on {n_sub} of {N} vertices{pc_note})"
    elif pc_note:
        message += f" ({pc_note[2:]})"
    seconds = time.perf_counter() - t0
    try:
        x = to_x(W)
    except Exception as exc:  # the flat left the chart: report, keep the start
        return Result.at(problem, x0, Status.ERROR, "alternating", message=str(exc),
                         iterations=it, seconds=seconds, options=opts, history=hist)
    if pc is not None and problem.evaluate(x) > problem.evaluate(x0):
        # the start's part in the dropped directions helped more than the sweeps did
        x = x0
        message += "; the start kept (no lower after the sweeps)"
    return Result.at(
        problem, x, status, "alternating",
        native_status=status.value,
        message=message,
        iterations=it,
        evaluations=(2 * it + 1 if extrap else it + 1),
        gradient_evaluations=0,
        seconds=seconds,
        options=opts,
        history=hist,
    )
