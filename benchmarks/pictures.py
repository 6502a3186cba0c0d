"""Time of the pictures (regions.png, error.png, per_pose.png) on generated meshes.

    PYTHONPATH=. python benchmarks/pictures.py [--out results/pictures-benchmark.md]

Meshes from hsis_nlp.synthetic (the creature at several resolutions), rigs
their ground truth with perturbed transforms (so that the error map is not
flat). Target of issue 15: a mesh of 42 k vertices in under 10 s.
"""

import argparse
import os
import platform
import subprocess
import tempfile
import time
from pathlib import Path

import numpy as np

from hsis_nlp import Rig
from hsis_nlp.pictures import write_pictures
from hsis_nlp.synthetic import make_animation


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", default=None, help="also write the table here (Markdown)")
    ap.add_argument("--resolutions", default="32,64,127")
    args = ap.parse_args()
    import matplotlib  # the import is not part of the time  # noqa: F401
    import matplotlib.figure  # noqa: F401

    rows = []
    for r in [int(x) for x in args.resolutions.split(",")]:
        anim = make_animation(n_handles=12, n_poses=8, resolution=r, seed=0)
        rng = np.random.default_rng(0)
        rig = Rig(anim.rig.weights,
                  anim.rig.transforms + 0.01 * rng.standard_normal(anim.rig.transforms.shape))
        with tempfile.TemporaryDirectory() as d:
            t = time.perf_counter()
            c = time.process_time()
            files = write_pictures(d, anim.rest, anim.faces, rig, anim.poses)
            wall, cpu = time.perf_counter() - t, time.process_time() - c
            size = sum(os.path.getsize(f) for f in files)
        rows.append((anim.rest.shape[0], anim.faces.shape[0], anim.poses.shape[0], wall, cpu,
                     size / 1024))
        print(f"N={rows[-1][0]:>6}  F={rows[-1][1]:>6}  P={rows[-1][2]}  "
              f"{wall:6.2f} s wall  {cpu:6.2f} s CPU  {size / 1024:6.0f} KiB", flush=True)
    git = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True,
                         text=True).stdout.strip()
    md = ["# Pictures: time of write_pictures (regions.png, error.png, per_pose.png)", "",
          f"`PYTHONPATH=. python benchmarks/pictures.py`, git {git}, {platform.node()}, "
          f"{os.cpu_count()} cores (shared with other jobs: load average "
          f"{os.getloadavg()[0]:.1f} at the end).", "",
          "| vertices | faces | poses | seconds (wall) | seconds (CPU) | PNG KiB |",
          "|---:|---:|---:|---:|---:|---:|"]
    md += [f"| {n} | {f} | {p} | {w:.2f} | {c:.2f} | {k:.0f} |" for n, f, p, w, c, k in rows]
    md += ["", "Target: 42 k vertices in under 10 s (the three pictures, after "
           "matplotlib is imported)."]
    if args.out:
        Path(args.out).write_text("\n".join(md) + "\n")
        print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
