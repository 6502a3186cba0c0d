#!/usr/bin/env python
"""Time and peak memory of the closest flat's start (weighted PCA) by method.

Run from the repository root (nice'd: the machine is shared)::

    nice -n 5 python benchmarks/flat_start.py --case gen-10k-400 -H 20 \
        --methods covariance,gram --out results/flat-start.md

One subprocess per method: it generates (or loads) the animation, runs Stage 1
(:func:`hsis_nlp.stages.per_vertex.per_vertex_transforms`), then
:func:`hsis_nlp.stages.closest_flat.initial_flat` with that method, and
reports the wall time of each and the child's peak resident memory
(``ru_maxrss``) after each step. The directions of each method are compared
with the first method's (largest principal angle) and the start's flat E_RMS
(of :func:`closest_flat_problem` at its ``x0``) is printed.
"""

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))


def _rss():
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def _load(case):
    from benchmarks.run import GENERATED

    if case in GENERATED:
        from hsis_nlp.synthetic import make_animation

        a = make_animation(**GENERATED[case])
        return a.rest, a.faces, a.poses
    if case.startswith("gen:"):  # gen:RESOLUTION:POSES
        from hsis_nlp.synthetic import make_animation

        _, res, P = case.split(":")
        a = make_animation(n_handles=10, n_poses=int(P), resolution=int(res), noise=1e-4, seed=1)
        return a.rest, a.faces, a.poses
    from hsis_nlp import load_animation
    from hsis_nlp.data import dataset_paths

    return load_animation(*dataset_paths(case))


def worker(spec, result_path, directions_path):
    import numpy as np

    from hsis_nlp.mesh import one_ring
    from hsis_nlp.normalised import normalise_animation
    from hsis_nlp.stages import closest_flat
    from hsis_nlp.stages.per_vertex import per_vertex_transforms
    from hsis_nlp.threads import limited_threads

    out = {"rss_imports": _rss()}
    rest, faces, poses = _load(spec["case"])
    out["N"], out["P"] = int(rest.shape[0]), int(poses.shape[0])
    out["rss_input"] = _rss()
    with limited_threads(1):
        rest_n, poses_n = normalise_animation(rest, poses)
        t = time.perf_counter()
        pv = per_vertex_transforms(rest_n, poses_n, one_ring(faces, rest.shape[0]), faces=faces)
        out["stage1_s"] = time.perf_counter() - t
        out["rss_stage1"] = _rss()
        t = time.perf_counter()
        W0 = closest_flat.initial_flat(pv, spec["H"], method=spec["method"])
        out["start_s"] = time.perf_counter() - t
        out["rss_start"] = _rss()
        del pv
        if spec.get("flat_erms"):
            prob = closest_flat.closest_flat_problem(rest_n, poses_n, spec["H"], W0)
            out["start_flat_e_rms"] = prob.stage_metrics(prob.x0)["e_rms"]
    np.save(directions_path, W0)
    Path(result_path).write_text(json.dumps(out))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--case", default="gen-10k-400")
    ap.add_argument("-H", type=int, default=20)
    ap.add_argument("--methods", default="covariance,gram")
    ap.add_argument("--flat-erms", action="store_true", help="also the start's flat E_RMS")
    ap.add_argument("--out", help="append the table to this markdown file")
    ap.add_argument("--worker", help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    if a.worker:
        spec = json.loads(a.worker)
        worker(spec, spec["result"], spec["directions"])
        return
    import numpy as np
    import scipy.linalg

    rows, first = [], None
    with tempfile.TemporaryDirectory() as tmp:
        for m in a.methods.split(","):
            spec = {"case": a.case, "H": a.H, "method": m, "flat_erms": a.flat_erms,
                    "result": f"{tmp}/{m}.json", "directions": f"{tmp}/{m}.npy"}
            env = dict(os.environ, PYTHONPATH=str(REPO))
            t = time.perf_counter()
            proc = subprocess.run([sys.executable, __file__, "--worker", json.dumps(spec)],
                                  env=env)
            wall = time.perf_counter() - t
            if proc.returncode:
                rows.append({"method": m, "error": f"exit {proc.returncode}"})
                continue
            r = json.loads(Path(spec["result"]).read_text())
            W0 = np.load(spec["directions"])
            if first is None:
                first = W0
                r["angle"] = 0.0
                r["mean_diff"] = 0.0
            else:
                r["angle"] = float(np.max(scipy.linalg.subspace_angles(first[:, 1:], W0[:, 1:])))
                r["mean_diff"] = float(np.abs(first[:, 0] - W0[:, 0]).max()
                                       / np.abs(first[:, 0]).max())
            r.update(method=m, wall=wall)
            rows.append(r)
            print(json.dumps(r), flush=True)
    head = ("| case | N | P | H | method | Stage 1 s | start s | peak MiB after input / Stage 1 "
            "/ start | largest angle to first | start flat E_RMS |\n|---|---|---|---|---|---|---"
            "|---|---|---|")
    lines = [head]
    for r in rows:
        if "error" in r:
            lines.append(f"| {a.case} | | | {a.H} | {r['method']} | {r['error']} | | | | |")
            continue
        fe = f"{r['start_flat_e_rms']:.10f}" if "start_flat_e_rms" in r else ""
        lines.append(f"| {a.case} | {r['N']} | {r['P']} | {a.H} | {r['method']} | "
                     f"{r['stage1_s']:.1f} | {r['start_s']:.1f} | {r['rss_input']:.0f} / "
                     f"{r['rss_stage1']:.0f} / {r['rss_start']:.0f} | {r['angle']:.1e} | {fe} |")
    text = "\n".join(lines)
    print(text)
    if a.out:
        with open(a.out, "a") as f:
            f.write(f"\n`python benchmarks/flat_start.py {' '.join(sys.argv[1:])}` "
                    f"({time.strftime('%Y-%m-%d %H:%M')})\n\n{text}\n")


if __name__ == "__main__":
    main()
