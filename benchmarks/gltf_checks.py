#!/usr/bin/env python
"""glTF export checked by outside programs: a table for results/gltf-checks.md.

Run from the repository root, after the README's test command installed the
tools (``.venv-blender`` with PyPI bpy, ``.ci/node`` with gltf-validator)::

    python benchmarks/gltf_checks.py                      # the synthetic cases of the tests
    python benchmarks/gltf_checks.py --rig REST RIG ...   # also these rigs (rig.npz / skin text)

For every rig: how :func:`hsis_nlp.export.check_exportable` encodes it (or
why it cannot), the .glb's size and export time, the Khronos glTF-Validator's
error and warning counts, and Blender's playback: at every keyframe, the
largest distance between Blender's skinned vertex and the rig's own LBS
reconstruction, in units of half the rest bounding-box diagonal (the tests
require <= 1e-4). Prints a Markdown table.
"""

import argparse
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path[:0] = [str(ROOT), str(ROOT / "tests")]

from _gltf_tools import (animation, blender_playback, blender_to_gltf,  # noqa: E402
                         half_diagonal, rig_with, spread_weights, validate, wild_affine)
from hsis_nlp.errors import HsisError  # noqa: E402
from hsis_nlp.export import check_exportable, glb_bytes  # noqa: E402
from hsis_nlp.rig import Rig  # noqa: E402


def synthetic_cases():
    rigid, affine = animation(affine=False), animation(affine=True)
    six = animation(affine=True, n_handles=6, seed=5)
    return {
        "synthetic rigid K=4": (rigid.rest, rigid.faces, rig_with(rigid, 4)),
        "synthetic rigid K=8": (rigid.rest, rigid.faces, rig_with(rigid, 8)),
        "synthetic affine K=4": (affine.rest, affine.faces, rig_with(affine, 4)),
        "synthetic affine (sv 1e-3..50) K=8": (affine.rest, affine.faces,
                                               rig_with(affine, 8, wild_affine(affine))),
        "synthetic affine H=6 K=6": (six.rest, six.faces, rig_with(six, 6)),
        "synthetic rigid K=4, 6 decimals": (rigid.rest, rigid.faces, Rig(
            np.round(spread_weights(rigid, 4), 6), np.round(rigid.rig.transforms, 6))),
    }


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rig", nargs=2, action="append", default=[], metavar=("REST", "RIG"),
                    help="also check this rig on its rest mesh (repeatable)")
    args = ap.parse_args(argv)
    cases = synthetic_cases()
    if args.rig:
        from hsis_nlp.mesh import load_mesh
        from hsis_nlp.rig import load_rig

        for rest_path, rig_path in args.rig:
            rest, faces = load_mesh(rest_path)
            cases[f"{Path(rest_path).stem}: {rig_path}"] = (rest, faces, load_rig(rig_path))

    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        files = {}
        for i, (name, (rest, faces, rig)) in enumerate(cases.items()):
            try:
                enc = check_exportable(rig)
            except HsisError as exc:
                rows.append({"case": name, "encoding": f"refused: {exc}"})
                continue
            t0 = time.perf_counter()
            data = glb_bytes(rest, faces, rig)
            seconds = time.perf_counter() - t0
            path = Path(tmp) / f"{i}.glb"
            path.write_bytes(data)
            files[name] = path
            rows.append({"case": name, "N": rig.n_vertices, "H": rig.n_handles,
                         "P": rig.n_poses, "encoding": f"{enc.kind}, {enc.influences} "
                         f"influences, {enc.weight_sets} set(s)",
                         "size": len(data), "seconds": seconds})
        reports = dict(zip(files, validate(list(files.values())))) if files else {}
        t0 = time.perf_counter()
        played = blender_playback([(p, Path(tmp) / f"{i}.npz")
                                   for i, p in enumerate(files.values())]) if files else []
        blender_seconds = time.perf_counter() - t0
        for name, res in zip(files, played):
            rest, _, rig = cases[name]
            row = next(r for r in rows if r["case"] == name)
            row["errors"] = reports[name]["numErrors"]
            row["warnings"] = reports[name]["numWarnings"]
            vid = res["vertex"].astype(int)
            assert np.array_equal(np.sort(vid), np.arange(rig.n_vertices))
            got = blender_to_gltf(res["positions"])
            want = rig.reconstruct(rest)[:, vid]
            err = np.linalg.norm(got - want, axis=-1).max(axis=1) / half_diagonal(rest)
            row["keys"] = len(res["frames"])
            row["blender"] = float(err.max())

    bpy_version = subprocess.run(
        [str(ROOT / ".venv-blender" / "bin" / "python"), "-c",
         "import bpy; print(bpy.app.version_string)"],
        capture_output=True, text=True).stdout.strip().splitlines()[-1:] or ["?"]
    print(f"glTF-Validator {next(iter(reports.values()))['validatorVersion'] if reports else '-'}"
          f", Blender {bpy_version[0]} (bpy), one Blender process for all files "
          f"({blender_seconds:.1f} s)\n")
    print("| case | N | H | P | encoding | .glb bytes | export s | validator errors / "
          "warnings | Blender keys | Blender max error / half diagonal |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        if "size" not in r:
            print(f"| {r['case']} | | | | {r['encoding']} | | | | | |")
            continue
        print(f"| {r['case']} | {r['N']} | {r['H']} | {r['P']} | {r['encoding']} | "
              f"{r['size']} | {r['seconds']:.3f} | {r['errors']} / {r['warnings']} | "
              f"{r['keys']} | {r['blender']:.2e} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
