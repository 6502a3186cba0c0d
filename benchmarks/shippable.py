#!/usr/bin/env python
"""Shippable rigs (issue 12): K=4 affine and K=4 rigid `skin` beside Dem Bones (4 influences).

Run from the repository root::

    python benchmarks/shippable.py                 # the issue-12 cases and two long synthetic ones
    python benchmarks/shippable.py --cases cat-poses:10 --no-synthetic

Every method runs in this one process, one after the other, on the same
animation (so their times are side by side in one run; the machine is shared
and timings are noisy). E_RMS comes from :func:`hsis_nlp.evaluate` on each
rig. Dem Bones is run as ``benchmarks/run.py`` runs it (``solve_skinning``,
default iterations, at most 4 influences), with ``OMP_NUM_THREADS`` as this
process has it (set to 2 here if unset; hsis's C kernels run on as many OpenMP
threads). The synthetic cases are long
sequences of varied motion from :func:`hsis_nlp.synthetic.make_animation`
(rigid handles on a creature; affine handles with noise on a tube).
Writes ``results/shippable.md`` and ``results/shippable.json``.
"""

import argparse
import json
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "2")

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "benchmarks"))

import run as bench  # noqa: E402  (benchmarks/run.py: Dem Bones runner, references)

#: issue-12 cases
CASES = [("cat-poses", 10), ("cat-poses", 20), ("lion-poses", 10), ("horse-gallop", 10)]
#: long sequences of varied motion from the project's generator
SYNTHETIC = [
    {"name": "synthetic creature, 60 rigid poses", "H": 10,
     "args": dict(n_handles=10, n_poses=60, shape="creature", affine=False, noise=0.001,
                  seed=7)},
    {"name": "synthetic tube, 300 affine poses", "H": 12,
     "args": dict(n_handles=12, n_poses=300, shape="tube", affine=True, noise=0.002, seed=3)},
]
METHODS = [
    ("hsis dense affine", {}),
    ("hsis K=4 affine", {"max_influences": 4}),
    ("hsis K=4 rigid", {"max_influences": 4, "rigid": True}),
    ("Dem Bones K=4", None),
]


def run_case(label, rest, faces, poses, H, refs):
    from hsis_nlp import evaluate, skin

    rows = []
    for method, opts in METHODS:
        out = {}
        t = time.perf_counter()
        if opts is None:
            rig = bench._run_dembones(rest, poses, faces, H, 4, out)
            seconds = out["method_seconds"]
            extra = {"check": out.get("check")}
        else:
            rig, report = skin(rest, faces, poses, handles=H, **opts)
            seconds = time.perf_counter() - t
            sh = report["stages"].get("shippable", {})
            extra = {"iterations": sh.get("iterations"),
                     "shippable_seconds": sh.get("seconds"),
                     "dense_seconds": sum(v["seconds"] for k, v in report["stages"].items()
                                          if k != "shippable")}
        ev = evaluate(rest, poses, rig)
        row = {"case": label, "H": H, "method": method, "seconds": seconds,
               "e_rms": ev["e_rms"], "max_distance": ev["max_distance"],
               "weights_per_vertex": ev["weights_per_vertex"], **extra}
        print(f"{label} H={H} {method}: E_RMS {row['e_rms']:.3f}, {seconds:.1f} s", flush=True)
        rows.append(row)
    return rows


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--cases", nargs="+", help="e.g. cat-poses:10 lion-poses:10")
    ap.add_argument("--no-synthetic", action="store_true")
    ap.add_argument("--out", default=str(REPO / "results"))
    args = ap.parse_args(argv)
    from hsis_nlp import load_animation
    from hsis_nlp.data import dataset_paths
    from hsis_nlp.synthetic import make_animation

    from hsis_nlp.stages import kernels

    kernels.load()  # built once per install: not a cost of the first case timed below
    cases = bench.parse_cases(args.cases) if args.cases else CASES
    refs = bench.references()
    info = bench.machine_info()
    rows = []
    for ds, H in cases:
        rest, faces, poses = load_animation(*dataset_paths(ds))
        rows += run_case(f"{ds}", rest, faces, poses, H, refs)
    for case in [] if args.no_synthetic else SYNTHETIC:
        a = make_animation(**case["args"])
        rows += run_case(case["name"], a.rest, a.faces, a.poses, case["H"], refs)
    info["loadavg_end"] = list(os.getloadavg())
    write(Path(args.out), rows, refs, info, argv if argv is not None else sys.argv[1:])
    return 0


def write(out, rows, refs, info, argv):
    out.mkdir(parents=True, exist_ok=True)
    targets = {(ds, H): t for (ds, H), t in bench.SHIP_TARGETS.items()}
    md = ["# Shippable rigs: K=4 affine and K=4 rigid vs Dem Bones (issue 12)", "",
          f"Command: `python benchmarks/shippable.py {' '.join(argv)}`; {info['date']}; "
          f"git {info.get('git', '?')}; nproc {info['nproc']}, load average at start "
          f"{', '.join(f'{x:.1f}' for x in info['loadavg_start'])}, at end "
          f"{', '.join(f'{x:.1f}' for x in info['loadavg_end'])} (shared machine: compare "
          "times only within a case). OMP_NUM_THREADS for Dem Bones: "
          f"{os.environ.get('OMP_NUM_THREADS')}.", "",
          "E_RMS from `hsis_nlp.evaluate` on each rig; `target` is issue 12's (K=4 rows); "
          "SSD affine / SSDR are the published 4-influence rigs in ../shared/data/reference; "
          "`t/t_DB`: time over Dem Bones' in the same case; `dense s` / `K=4 s`: the dense "
          "stages and the K-sparse alternation inside `skin`.", "",
          "| case | H | method | E_RMS | target | SSD affine | SSDR | max err | w/vtx | s | "
          "t/t_DB | dense s | K=4 s | iterations |",
          "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    db = {(r["case"], r["H"]): r["seconds"] for r in rows if r["method"].startswith("Dem")}
    for r in rows:
        t = targets.get((r["case"], r["H"]))
        target = None
        if t and r["method"] == "hsis K=4 affine":
            target = t[0]
        elif t and r["method"] == "hsis K=4 rigid":
            target = t[1]
        ref = refs.get((r["case"], r["H"]), {})
        verdict = "" if target is None else f"{target} ({'met' if r['e_rms'] <= target else 'MISSED'})"
        ratio = r["seconds"] / db[(r["case"], r["H"])] if (r["case"], r["H"]) in db else None
        f = bench._f
        md.append(f"| {r['case']} | {r['H']} | {r['method']} | {r['e_rms']:.3f} | {verdict} | "
                  f"{f(ref.get('ssd_affine'), '{:.2f}')} | {f(ref.get('ssdr'), '{:.2f}')} | "
                  f"{r['max_distance']:.1f} | {r['weights_per_vertex']} | {r['seconds']:.1f} | "
                  f"{f(ratio)} | {f(r.get('dense_seconds'), '{:.1f}')} | "
                  f"{f(r.get('shippable_seconds'), '{:.1f}')} | {r.get('iterations') or ''} |")
    md.append("")
    (out / "shippable.md").write_text("\n".join(md) + "\n")
    (out / "shippable.json").write_text(json.dumps({"machine": info, "rows": rows}, indent=1))
    print("\n".join(md))


if __name__ == "__main__":
    sys.exit(main())
