"""Regenerate the saved problem suite in this folder.

Usage (from the repository root)::

    python problems/make_suite.py [--out problems] [--only tube-h3]
    python problems/make_suite.py --refresh mves     # new reference solves on the saved files

Every case is a synthetic LBS animation from :func:`hsis_nlp.synthetic.make_animation`
run through :func:`hsis_nlp.pipeline.skin`, which hands back the three stage
problems it solved (closest flat, MVES, weights; for ``SHIP_CASES``, run with
``max_influences`` and ``rigid``, the K-sparse weight QP and the rigid handle
problem instead). Each is saved with
:func:`hsis_nlp.problem_file.save_problem` and a reference objective: the
lowest objective of the feasible, converged tight-tolerance solves listed in
``REFERENCE_SOLVES`` (the other candidates are kept in the provenance, so the
agreement between solvers is on record). Tolerances are relative
(``REFERENCE_RTOL``).

The recipes (``recipe-*.json``) are hand-written; ``hsis solve`` and
``hsis compare`` compile them on demand into the cache folder.
"""

import argparse
import sys
import time
from pathlib import Path

from hsis_nlp.backends import solve
from hsis_nlp.pipeline import skin
from hsis_nlp.problem_file import reference_from, save_problem
from hsis_nlp.synthetic import make_animation

#: case name -> make_animation arguments
CASES = {
    "tube-h3": dict(n_handles=3, n_poses=2, shape="tube", resolution=6, noise=0.001, seed=3),
    "creature-h5": dict(n_handles=5, n_poses=4, shape="creature", resolution=6, noise=0.001,
                        seed=1),
}
#: shippable-rig cases: make_animation arguments and the extra skin() options; only the
#: stage problems of the K-sparse / rigid alternation are saved
SHIP_CASES = {
    "tube-h3-k2-rigid": (dict(n_handles=3, n_poses=2, shape="tube", resolution=6, affine=False,
                              noise=0.002, seed=3), dict(max_influences=2, rigid=True)),
}
SHIP_STAGES = ("sparse_weights", "rigid_handles")

#: stage -> tight-tolerance solves whose best feasible point is the reference
REFERENCE_SOLVES = {
    "closest_flat": [
        ("alternating", {"max_iter": 50000, "tol": 1e-15, "max_time": 300}),
        # alternating does not fix the gauge: after a few thousand sweeps the basis B
        # grows ill-conditioned and the Problem's objective at its point rises above
        # its own energy (creature-h5: 0.0071483 at 1,000 sweeps, 0.0071541 at 3,879),
        # so shorter runs are candidates too
        ("alternating", {"max_iter": 1000, "tol": 1e-15}),
        ("alternating", {"max_iter": 2000, "tol": 1e-15}),
        ("nlopt:LD_LBFGS", {"ftol_rel": 1e-15, "xtol_rel": 1e-14, "maxeval": 50000,
                            "maxtime": 300}),
        # exact-Hessian IPOPT is very slow on the flat (minutes per few iterations at
        # N=260): the limited-memory variant is the third opinion
        ("ipopt", {"hessian_approximation": "limited-memory", "tol": 1e-12,
                   "max_iter": 20000, "max_wall_time": 120}),
    ],
    "mves": [
        # the MVES is not convex: the limited-memory IPOPT path found a smaller simplex
        # (lower objective) than exact IPOPT and SLSQP on creature-h5
        ("ipopt", {"tol": 1e-12, "max_iter": 3000}),
        ("ipopt", {"hessian_approximation": "limited-memory", "tol": 1e-12,
                   "max_iter": 3000}),
        ("nlopt:LD_SLSQP", {"ftol_rel": 1e-15, "xtol_rel": 1e-14, "maxeval": 20000}),
    ],
    "weights": [
        ("ipopt", {"tol": 1e-12, "max_iter": 3000}),
        ("nlopt:LD_SLSQP", {"ftol_rel": 1e-15, "xtol_rel": 1e-14, "maxtime": 300}),
    ],
    "sparse_weights": [
        ("ipopt", {"tol": 1e-12, "max_iter": 3000}),
        ("nlopt:LD_SLSQP", {"ftol_rel": 1e-15, "xtol_rel": 1e-14, "maxtime": 300}),
    ],
    "rigid_handles": [
        ("ipopt", {"tol": 1e-12, "max_iter": 3000}),
        ("nlopt:LD_SLSQP", {"ftol_rel": 1e-15, "xtol_rel": 1e-12, "maxtime": 300}),
    ],
}

#: reference tolerance: REFERENCE_RTOL * |f| (objective), E_RMS_RTOL * E_RMS
REFERENCE_RTOL = 1e-4
E_RMS_RTOL = 1e-3
FEASIBLE = 1e-6

STAGE_FILE = {"closest_flat": "flat", "mves": "mves", "weights": "weights",
              "sparse_weights": "sparse-weights", "rigid_handles": "rigid-handles"}


def reference(problem, say, previous=None, only=None):
    """The best feasible solve of ``REFERENCE_SOLVES``, and every candidate.

    A candidate counts if it converged, or stopped at its iteration limit (the
    short alternating runs); ``previous`` (a manifest's reference) is kept when
    no candidate beats it; ``only`` restricts the candidates to those solvers.
    """
    best, candidates = None, []
    for solver, opts in REFERENCE_SOLVES[problem.stage]:
        if only and solver not in only:
            continue
        res = solve(problem, solver, opts)
        cand = {"solver": solver, "options": opts, "status": res.status.value,
                "objective": res.objective, "constraint_violation": res.constraint_violation,
                "seconds": round(res.seconds, 3)}
        candidates.append(cand)
        say(f"    {solver:<16} {res.status.value:<16} f={res.objective:.12g} "
            f"viol={res.constraint_violation:.1e} {res.seconds:.2f} s")
        usable = res.ok or res.status.value == "iteration_limit"
        if usable and res.constraint_violation <= FEASIBLE and (
                best is None or res.objective < best.objective):
            best = res
    if previous is not None and (best is None or previous["objective"] <= best.objective):
        say("    keeping the previous reference")
        return previous, candidates
    if best is None:
        raise SystemExit(f"no reference solve of the {problem.stage} problem converged")
    ref = reference_from(problem, best)
    ref["objective_tol"] = REFERENCE_RTOL * abs(ref["objective"]) + 1e-14
    if "e_rms" in ref:
        ref["e_rms_tol"] = E_RMS_RTOL * ref["e_rms"] + 1e-9
    ref["rule"] = (f"lowest objective of the feasible converged candidates; tolerance "
                   f"{REFERENCE_RTOL:g} relative")
    return ref, candidates


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", default=str(Path(__file__).resolve().parent))
    ap.add_argument("--only", action="append", choices=sorted(CASES) + sorted(SHIP_CASES))
    ap.add_argument("--refresh", metavar="STAGE", action="append",
                    choices=sorted(REFERENCE_SOLVES),
                    help="do not rebuild: run the reference solves of STAGE on the saved "
                    "files again and keep the lower of the old and new reference")
    ap.add_argument("--solver", action="append",
                    help="with --refresh: run only these reference solvers")
    args = ap.parse_args(argv)
    # one BLAS thread (numpy's and CasADi's), as hsis skin and hsis compare use
    from hsis_nlp.threads import limited_threads

    with limited_threads(1):
        return _run(args)


def _run(args):
    out = Path(args.out)
    if args.refresh:
        return refresh(out, args.only or list(CASES), args.refresh, args.solver)
    for case in args.only or [*CASES, *SHIP_CASES]:
        kw, extra = (CASES[case], {}) if case in CASES else SHIP_CASES[case]
        anim = make_animation(**kw)
        probs = []
        t = time.perf_counter()
        _, report = skin(anim, handles=kw["n_handles"],
                         problems_out=probs, **extra)
        print(f"{case}: {anim.summary()}; skin E_RMS {report['e_rms']:.4f} "
              f"({time.perf_counter() - t:.1f} s)")
        if extra:
            probs = [p for p in probs if p.stage in SHIP_STAGES]
        for prob in probs:
            print(f"  {prob.describe()}")
            ref, cands = reference(prob, print)
            prob.name = f"{case}-{STAGE_FILE[prob.stage]}"
            path = save_problem(out / prob.name, prob, reference=ref, provenance={
                "generator": "problems/make_suite.py",
                "case": case,
                "make_animation": kw,
                **({"skin_options": extra} if extra else {}),
                "pipeline": "hsis_nlp.pipeline.skin(problems_out=...), normalised coordinates",
                "reference_candidates": cands,
            })
            print(f"  -> {path} ({path.with_suffix('.npz').stat().st_size / 1024:.0f} kB)")
    return 0


def refresh(out, cases, stages, only=None):
    """Re-run the reference solves on saved files; rewrite a manifest's reference if beaten."""
    import json

    from hsis_nlp.problem_file import _dumps, load_problem

    for case in cases:
        for stage in stages:
            path = out / f"{case}-{STAGE_FILE[stage]}.json"
            prob = load_problem(path)
            print(f"{path.name}: {prob.describe()}")
            ref, cands = reference(prob, print, previous=prob.reference, only=only)
            m = json.loads(path.read_text())
            m["reference"] = ref
            old = m["provenance"].get("reference_candidates", [])
            key = lambda c: json.dumps({k: v for k, v in c.items() if k != "seconds"},  # noqa: E731
                                       sort_keys=True)
            seen = {key(c) for c in old}
            m["provenance"]["reference_candidates"] = old + [
                c for c in cands if key(c) not in seen]
            path.write_text(_dumps(m) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
