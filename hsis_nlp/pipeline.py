"""skin(): the HSIS stages in order, and the report.

files -> mesh -> Stage 1 (per-vertex transforms) -> Stage 2 (closest flat,
a CasADi NLP) -> Stage 3 (MVES, a CasADi NLP on a growing working set: the
barrier back-end grows it, IPOPT solves the final round) -> Stage 4
(weights QP) -> Stage 5 (refinement) -> Rig.
All stages work in normalised coordinates (rest centroid at the origin,
half the rest bounding-box diagonal = 1); the Rig is returned in the
input's units.
"""

import platform
import time

import numpy as np

from . import __version__
from .backends import solve
from .bilinear import flat_coordinates, orthonormal_gauge, reconstruct, vertex_matrices
from .errors import HsisError
from .result import Status
from .metrics import evaluate
from .mesh import one_ring
from .rig import Rig
from .stages.closest_flat import closest_flat_problem, pca_flat
from .stages.mves import enclosing_simplex
from .stages.per_vertex import homogeneous, per_vertex_transforms, stacked_positions
from .stages.refine import refine as refine_stage
from .stages.weights import solve_weights

#: default solver options of each stage (merged under the user's)
FLAT_DEFAULTS = {
    # 250 sweeps on a quarter of the vertices, then 10 on all (see backends/alternating);
    # flat E_RMS on cat-poses 10 / lion-poses 10: 200 + 10 sweeps 2.926 / 2.838,
    # 250 + 10 2.896 / 2.813, 300 + 10 2.872 / 2.796 (time about in proportion)
    "alternating": {"max_iter": 10, "tol": 1e-6, "max_time": 60.0, "warmup_fraction": 0.25,
                    "warmup_iter": 250},
    "ipopt": {"hessian_approximation": "limited-memory", "max_iter": 300, "tol": 1e-8},
}
#: the constraints are linear: IPOPT may keep their Jacobians (measured 10-15% faster)
MVES_IPOPT = {"max_iter": 500, "tol": 1e-8, "mu_strategy": "adaptive",
              "jac_c_constant": "yes", "jac_d_constant": "yes"}
#: rounds that grow the working set only need violators, not the optimum: capping them at
#: 30 iterations measured 2.7x faster on cat-poses H=20 (176 s -> 66 s, volume as small)
MVES_LOOSE = {"tol": 1e-4, "acceptable_tol": 1e-3, "max_iter": 30}
#: first round: IPOPT from the regular initial simplex (interior); measured on cat, lion,
#: horse H=10: 24-36 first-round iterations instead of 59-114 with the adaptive default
MVES_FIRST = {"mu_init": 1e-2, "mu_strategy": "monotone"}
#: later rounds: from the last simplex, enlarged to be interior, with its multipliers
MVES_WARM = {"warm_start_init_point": "yes", "warm_start_bound_push": 1e-6,
             "warm_start_slack_bound_push": 1e-6, "warm_start_mult_bound_push": 1e-6,
             "mu_init": 1e-4, "mu_strategy": "monotone"}
#: with ``mves_rounds="barrier"`` (default) the growing rounds are solved by the structured
#: barrier back-end (loosely, like MVES_LOOSE) and each final round by it to ``tol`` before
#: IPOPT, warm-started there, checks and finishes it (1 iteration when it agrees). Measured on
#: the cat-poses H=10 points: MVES 3.3 s -> 0.6 s (barrier iterations 0.5-1.4 ms, IPOPT's
#: 7-20 ms on the same working sets); H=20: 55-66 s -> 4.5 s, same log volume to 1e-3.
#: The final barrier solve may take 300 iterations: cut at 100 on cat-poses H=25, IPOPT went
#: on from its unconverged point for 191-220 iterations (57 s) and let 1200-1900 points out;
#: at 300 that case took 21 s in all (looser growing rounds, 60 iterations, were no better)
MVES_BARRIER_LOOSE = {"tol": 1e-5, "max_iter": 30, "mu_init": 1e-2}
MVES_BARRIER_WARM = {"mu_init": 1e-4}
MVES_BARRIER_FINAL = {"tol": 1e-9, "max_iter": 300, "mu_init": 1e-5}
MVES_ROUNDS = ("barrier", "ipopt")


#: defaults of skin() that the command line shows too
REFINE_TOL = 1e-3
MVES_TIME_LIMIT = 180.0


def normalisation(rest):
    """Centre and scale of the normalised coordinates.

    Parameters
    ----------
    rest : (N, 3) float array

    Returns
    -------
    centre : (3,) float array
        Rest centroid.
    scale : float
        Half the rest bounding-box diagonal.
    """
    centre = rest.mean(axis=0)
    scale = float(np.linalg.norm(rest.max(axis=0) - rest.min(axis=0)) / 2)
    return centre, scale


def check_inputs(rest, poses, faces, handles):
    """Validate the arrays and H; raise HsisError with what to do."""
    rest = np.asarray(rest, dtype=float)
    poses = np.asarray(poses, dtype=float)
    faces = np.asarray(faces)
    if rest.ndim != 2 or rest.shape[1] != 3:
        raise HsisError(f"rest: expected an (N, 3) array, got shape {rest.shape}")
    N = rest.shape[0]
    if poses.ndim != 3 or poses.shape[1:] != (N, 3):
        raise HsisError(
            f"poses: expected a (P, {N}, 3) array (same vertices as the rest mesh), "
            f"got shape {poses.shape}"
        )
    P = poses.shape[0]
    if P < 1:
        raise HsisError("poses: no deformed pose given; pass at least one")
    if faces.ndim != 2 or faces.shape[1] != 3 or faces.size == 0:
        raise HsisError(f"faces: expected an (F, 3) triangle array, got shape {faces.shape}")
    if faces.min() < 0 or faces.max() >= N:
        raise HsisError(f"faces: indices must be in 0..{N - 1}, got {faces.min()}..{faces.max()}")
    for name, a in (("rest", rest), ("poses", poses)):
        if not np.isfinite(a).all():
            raise HsisError(f"{name}: holds NaN or Inf coordinates; fix the input meshes")
    H = int(handles)
    if H < 2:
        raise HsisError(f"handles: need at least 2 handles, got {H}")
    if H > N:
        raise HsisError(f"handles: {H} handles for {N} vertices; use at most {N}")
    if H - 1 >= 3 * P:
        raise HsisError(
            f"handles: H={H} with P={P} poses: a flat of dimension H-1={H - 1} >= 3P={3 * P} "
            f"meets every vertex flat, so the problem is degenerate; use H <= {3 * P} "
            "or give more poses"
        )
    _, scale = normalisation(rest)
    if scale == 0:
        raise HsisError("rest: all rest vertices coincide; the mesh is degenerate")
    motion = np.abs(poses - rest[None]).max() / scale
    if motion < 1e-9:
        raise HsisError(
            "poses: every pose equals the rest pose (a static animation): there is no "
            "motion to skin; check that the right pose files were given"
        )
    return rest, poses, faces.astype(np.int64), H


def _denormalise(transforms_n, centre, scale):
    """Transforms of normalised coordinates -> transforms of the input's units.

    With ``v_n = (v - c)/s`` and ``y = s y_n + c``: ``T = [A | s t + c - A c]``.
    """
    A = transforms_n[..., :3]
    t = transforms_n[..., 3]
    t_out = scale * t + centre - np.einsum("phrc,c->phr", A, centre)
    return np.concatenate([A, t_out[..., None]], axis=-1)


def _transforms(X, P):
    """Handle matrix (12P, H) -> (P, H, 3, 4) transforms."""
    H = X.shape[1]
    return X.T.reshape(H, P, 3, 4).transpose(1, 0, 2, 3)


def skin(rest, poses, faces, handles=10, refine=True, flat_solver="alternating",
         flat_options=None, mves_options=None, outlier_fraction=0.0, refine_tol=REFINE_TOL,
         refine_max_iter=50, seed=0, progress=None, problems_out=None, blas_threads=1,
         mves_time_limit=MVES_TIME_LIMIT, mves_rounds="barrier"):
    """Inverse LBS: recover a rig with ``handles`` affine handles from an animation.

    Parameters
    ----------
    rest : (N, 3) float array
        Rest positions.
    poses : (P, N, 3) float array
        Deformed positions, same vertex order.
    faces : (F, 3) int array
        Triangles of the rest mesh (for the one-ring).
    handles : int
        Number of handles H.
    refine : bool
        Run Stage 5 (alternating refinement); False gives the plain HSIS pipeline.
    flat_solver : str
        Back-end of the closest-flat NLP: ``"alternating"`` (default, chosen by
        measurement) or ``"ipopt"`` / ``"nlopt:..."``.
    flat_options, mves_options : dict, optional
        Options of those back-ends.
    outlier_fraction : float
        Robust MVES: fraction of points discarded before enclosing (0 = hard).
    refine_tol, refine_max_iter : float, int
        Stopping rule of Stage 5.
    seed : int
        Seed of the MVES working-set directions (the result is deterministic).
    progress : callable, optional
        ``progress(stage, message)``.
    problems_out : list, optional
        If a list, the stage Problems solved are appended to it (for saving).
    mves_time_limit : float or None
        Seconds after which the MVES starts no new working-set round; points
        still outside are then enclosed by enlarging the simplex (exact
        weights, not the minimum volume; reported as a warning).
    mves_rounds : str
        Solver of the MVES rounds that grow the working set: ``"barrier"``
        (default; the structured barrier back-end, then IPOPT finishes each
        final round from its point) or ``"ipopt"`` (IPOPT throughout, loose
        while growing). Either way the last solve is IPOPT's.
    blas_threads : int or None
        BLAS threads while skinning. The products here are small and many:
        measured on cat-poses (2 cores, shared), one thread ran the flat
        stage 5x faster than OpenBLAS's default. None leaves BLAS alone.

    Returns
    -------
    rig : Rig
        In the input's units.
    report : dict
        JSON-ready: per-stage seconds, objectives, solver statuses, E_RMS, max
        error, flat lower bound, compression ratio, options and versions.
    """
    if blas_threads is not None:
        from .threads import limited_threads

        with limited_threads(blas_threads):
            return skin(rest, poses, faces, handles, refine, flat_solver, flat_options,
                        mves_options, outlier_fraction, refine_tol, refine_max_iter, seed,
                        progress, problems_out, blas_threads=None,
                        mves_time_limit=mves_time_limit, mves_rounds=mves_rounds)
    say = progress or (lambda stage, msg: None)
    if mves_rounds not in MVES_ROUNDS:
        raise HsisError(f"mves_rounds: expected one of {', '.join(MVES_ROUNDS)}, "
                        f"got {mves_rounds!r}")
    t_all = time.perf_counter()
    rest, poses, faces, H = check_inputs(rest, poses, faces, handles)
    P, N, _ = poses.shape
    centre, scale = normalisation(rest)
    rest_n = (rest - centre) / scale
    poses_n = (poses - centre) / scale
    vb = homogeneous(rest_n)
    Y = stacked_positions(poses_n)
    report = {"n_vertices": N, "n_poses": P, "n_handles": H, "stages": {}, "warnings": []}
    st = report["stages"]

    # Stage 1
    t = time.perf_counter()
    adj = one_ring(faces, N)
    pv = per_vertex_transforms(rest_n, poses_n, adj, faces=faces)
    st["per_vertex"] = {
        "seconds": time.perf_counter() - t,
        "degenerate_vertices": int(pv.degenerate.sum()),
        "normal_augmented_vertices": int(pv.augmented.sum()),
        "median_ring_residual": float(np.median(pv.residual)),
    }
    say("per-vertex", f"{N} vertices, {int(pv.degenerate.sum())} degenerate rings enlarged")

    # Stage 2
    t = time.perf_counter()
    # weighted PCA: a vertex whose ring is fitted well counts more
    conf = 1.0 / (pv.residual + 1e-3 * float(np.median(pv.residual)) + 1e-15)
    W0 = pca_flat(pv.x, H, weights=conf)
    flat = closest_flat_problem(rest_n, poses_n, H, W0)
    base = flat_solver.partition(":")[0]
    fopts = dict(FLAT_DEFAULTS.get(base, {}))
    fopts.update(flat_options or {})
    if base == "alternating":
        def cb(it, E):
            if it % 25 == 0:
                say("closest flat", f"sweep {it}: E_RMS ~ {1000 * np.sqrt(E / Y.size):.4f}")
        from .backends import alternating
        res = alternating.solve(flat, fopts, callback=cb)
    else:
        say("closest flat", f"{flat_solver} on {flat.n} variables ...")
        res = solve(flat, flat_solver, fopts)
    if base == "alternating" and res.status is Status.ITERATION_LIMIT:
        # the sweep budget is the designed stop of ALS (it has no optimality test):
        # say how fast E was still falling, so that the user can judge more sweeps
        h = [e for _, e in res.history[-6:]]
        rate = (h[0] - h[-1]) / max(h[0], 1e-300) / max(len(h) - 1, 1) if len(h) > 1 else 0.0
        say("closest flat", f"sweep budget used ({res.message}); E was still falling by "
            f"{rate:.1e} per sweep: --flat-option max_iter=N for more")
    elif not res.ok:
        msg = (f"closest flat: {res.solver} stopped with status {res.status.value} "
               f"({res.message}); continuing from its best point")
        report["warnings"].append(msg)
        say("closest flat", msg)
    x_flat = res.x if np.isfinite(res.objective) else flat.x0
    # the chart's gauge can be ill-conditioned far from its centre: the stages below
    # work in an orthonormal basis of the same flat
    W = orthonormal_gauge(flat.chart.to_W(x_flat))[0]
    fm = flat.stage_metrics(x_flat)
    st["closest_flat"] = {"seconds": time.perf_counter() - t, "initial_objective":
                          flat.evaluate(flat.x0), **res.summary(), "e_rms": fm["e_rms"]}
    st["closest_flat"].pop("seconds", None)
    st["closest_flat"]["seconds"] = time.perf_counter() - t
    report["flat_lower_bound_e_rms"] = fm["e_rms"]
    say("closest flat", f"{res.status.value} after {res.iterations} iterations, "
        f"flat E_RMS {fm['e_rms']:.4f} (lower bound)")
    if problems_out is not None:
        problems_out.append(flat)

    # Stage 3
    t = time.perf_counter()
    z, _ = flat_coordinates(W, vb, Y)
    mopts = dict(MVES_IPOPT)
    mopts.update(mves_options or {})
    solves = []  # every solve of every round, both back-ends
    deadline = None if mves_time_limit is None else time.perf_counter() + mves_time_limit
    simplex = enclosing_simplex(
        z, lambda prob, x0, loose, lam_g0: _mves_round(prob, x0, loose, lam_g0, mves_rounds,
                                                       mves_options, solves, deadline),
        outlier_fraction=outlier_fraction, seed=seed, max_time=mves_time_limit,
        progress=lambda m: say("mves", m),
    )
    if not simplex.complete:
        msg = f"mves: {simplex.message}"
        report["warnings"].append(msg)
        say("mves", msg)
    last = simplex.results[-1]
    # the last solve is the strict final one only when every point was enclosed; after the
    # time limit it is a capped growing round, and the time-limit warning says it all
    if simplex.complete and not last.ok:
        msg = f"mves: ipopt stopped with status {last.status.value} ({last.message})"
        report["warnings"].append(msg)
        say("mves", msg)
    S = np.column_stack([np.ones(H), simplex.corners])  # (H, H): [1, s_h]
    X = W @ S.T  # handle points (12P, H)
    st["mves"] = {
        "seconds": time.perf_counter() - t,
        "rounds": len(simplex.results),
        "complete": bool(simplex.complete),
        "message": simplex.message,
        "working_set": int(simplex.working_set.size),
        "excluded": int(simplex.excluded.size),
        "status": last.status.value,
        "round_solver": mves_rounds,
        "iterations": int(sum(r.iterations for r in solves)),
        "ipopt_solves": sum(r.solver == "ipopt" for r in solves),
        "ipopt_iterations": int(sum(r.iterations for r in solves if r.solver == "ipopt")),
        "barrier_iterations": int(sum(r.iterations for r in solves if r.solver == "barrier")),
        "log_volume": float(-np.linalg.slogdet(simplex.A)[1]),
        "min_barycentric": float(simplex.weights.min()),
    }
    if problems_out is not None:
        from .stages.mves import mves_problem
        problems_out.append(mves_problem(z))

    # Stage 4
    t = time.perf_counter()
    G = vertex_matrices(X, vb)
    w, sweeps, conv = solve_weights(G, Y, w0=simplex.weights)
    E4 = float(((np.einsum("nrh,nh->nr", G, w) - Y) ** 2).sum())
    del G  # (N, 3P, H): 291 MB on horse-gallop H=30; refine makes its own
    st["weights"] = {"seconds": time.perf_counter() - t, "sweeps": int(sweeps),
                     "converged": bool(conv.all()), "energy": E4}
    say("weights", f"{sweeps} active-set sweeps, E_RMS ~ {1000 * np.sqrt(E4 / Y.size):.4f}")
    if problems_out is not None:
        from .stages.weights import weights_problem
        problems_out.append(weights_problem(rest_n, poses_n, X, w0=simplex.weights))

    # Stage 5
    if refine:
        t = time.perf_counter()
        X, w, hist = refine_stage(
            vb, Y, X, w, tol=refine_tol, max_iter=refine_max_iter,
            progress=lambda it, E: say("refine", f"iteration {it}: E_RMS ~ "
                                       f"{1000 * np.sqrt(E / Y.size):.4f}") if it % 5 == 0 else None,
        )
        st["refine"] = {"seconds": time.perf_counter() - t, "iterations": len(hist) - 1,
                        "initial_energy": hist[0], "energy": hist[-1]}

    transforms = _denormalise(_transforms(X, P), centre, scale)
    rig = Rig(w, transforms, metadata={
        "method": "hsis_nlp", "version": __version__, "handles": H, "refine": bool(refine),
    })
    ev = evaluate(rest, poses, rig)
    report.update({
        "e_rms": ev["e_rms"],
        "max_distance": ev["max_distance"],
        "kg_distortion": ev["kg_distortion"],
        "compression_ratio": ev["compression_ratio"],
        "weights_per_vertex": ev["weights_per_vertex"],
        "per_pose_e_rms": ev["per_pose"],
        "seconds": time.perf_counter() - t_all,
        "options": {
            "handles": H, "refine": bool(refine), "flat_solver": flat_solver,
            "flat_options": fopts, "mves_options": mopts, "outlier_fraction": outlier_fraction,
            "refine_tol": refine_tol, "refine_max_iter": refine_max_iter, "seed": seed,
            "mves_time_limit": mves_time_limit, "mves_rounds": mves_rounds,
            "mves_barrier_options": ({"growing": MVES_BARRIER_LOOSE, "warm": MVES_BARRIER_WARM,
                                      "final": MVES_BARRIER_FINAL}
                                     if mves_rounds == "barrier" else None),
        },
        "versions": _versions(),
    })
    return rig, report


def _mves_round(prob, x0, loose, lam_g0, rounds, user_options, log, deadline=None):
    """One MVES working-set solve (the ``solve`` of :func:`enclosing_simplex`).

    With ``rounds="barrier"``: the barrier back-end solves the round (loosely
    while the set grows); a final round goes on to IPOPT from the barrier's
    point and multipliers, so that IPOPT's result is the one returned (also
    when the barrier stopped at its iteration or time limit: its iterates
    are strictly feasible); if the barrier fails, IPOPT solves the round
    from ``x0`` as it would without it. ``log`` collects every Result. With
    a ``deadline`` (``time.perf_counter()`` seconds) each solve gets the
    time left, but at least a second: a round started before the MVES time
    limit cannot run far beyond it (measured before this cap: a final IPOPT
    solve at H=30 took 290 s).
    """
    limit = {}
    if deadline is not None:
        limit = {"max_time": max(deadline - time.perf_counter(), 1.0)}
    ipopt = {**MVES_IPOPT, **(MVES_LOOSE if loose else {}),
             **(MVES_WARM if lam_g0 is not None else MVES_FIRST), **(user_options or {})}
    if rounds == "barrier":
        bopts = ({**MVES_BARRIER_LOOSE, **(MVES_BARRIER_WARM if lam_g0 is not None else {})}
                 if loose else MVES_BARRIER_FINAL)
        bopts = {**bopts, **limit}
        rb = solve(prob, "barrier", bopts, x0=x0, lam_g0=lam_g0)
        log.append(rb)
        # its iterates are strictly feasible: a point cut by a limit is a usable start
        usable = (rb.status in (Status.SUCCESS, Status.ITERATION_LIMIT, Status.TIME_LIMIT)
                  and np.isfinite(rb.objective) and rb.constraint_violation <= 1e-9)
        if usable and loose:
            return rb
        if usable:
            x0, lam_g0 = rb.x, rb.multipliers["lam_g"]
            ipopt = {**MVES_IPOPT, **MVES_WARM, **(user_options or {})}
    if limit:
        ipopt.setdefault("max_wall_time", max(deadline - time.perf_counter(), 1.0))
    r = solve(prob, "ipopt", ipopt, x0=x0, lam_g0=lam_g0)
    log.append(r)
    return r


def _versions():
    import casadi
    import scipy

    out = {"hsis_nlp": __version__, "python": platform.python_version(),
           "numpy": np.__version__, "scipy": scipy.__version__, "casadi": casadi.__version__}
    try:
        import nlopt
        out["nlopt"] = nlopt.__version__
    except Exception:  # pragma: no cover
        pass
    try:
        from importlib.metadata import version
        out["pymeshlab"] = version("pymeshlab")
    except Exception:  # pragma: no cover
        pass
    return out
