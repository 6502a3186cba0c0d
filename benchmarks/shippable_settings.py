#!/usr/bin/env python
"""Settings of the K-sparse stage side by side, each from the same dense rig.

Run from the repository root::

    python benchmarks/shippable_settings.py
    python benchmarks/shippable_settings.py --cases lion-poses:10 --kinds rigid \\
        --settings '{"every 5": {"swap_every": 5}, "every 2": {"swap_every": 2}}'

For each case and handle kind the dense rig is made once (``skin``'s stages
1-5 with the options ``skin(max_influences=4, rigid=...)`` uses, so the rigid
kind has its shorter flat), then :func:`hsis_nlp.stages.shippable.shippable_rig`
runs once per setting from it. A setting is a dict of ``shippable_rig``
keywords (``swap_every``, ``max_iter``, ``warmup_iter``, ``tol``) and module
constants of ``hsis_nlp.stages.shippable`` in capitals (``GREEDY_EVERY``,
``RIGID_SWEEPS``, ``N_EXACT``, ``SWAPS``, ...). E_RMS is that of the stage's
energy (normalised coordinates, as the progress lines print it; the written
rig's E_RMS by ``hsis evaluate`` is the same number up to rounding). One BLAS
thread (as ``skin``). The kernels are loaded before the first timing.
Writes ``results/shippable-settings.md`` (``--out``).
"""

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

#: the settings compared by default: the defaults before and after the re-choice change
DEFAULT_SETTINGS = {
    "re-choice every 5, greedy each time, 30 its": {"swap_every": 5, "GREEDY_EVERY": 1,
                                                    "max_iter": 30},
    "every 2, greedy each time, 30 its": {"swap_every": 2, "GREEDY_EVERY": 1, "max_iter": 30},
    "every 2, greedy every other, 30 its": {"swap_every": 2, "GREEDY_EVERY": 2, "max_iter": 30},
    "every 2, greedy every other, 60 its": {"swap_every": 2, "GREEDY_EVERY": 2, "max_iter": 60},
}
KEYWORDS = ("swap_every", "max_iter", "warmup_iter", "tol")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cases", nargs="+",
                    default=["cat-poses:10", "lion-poses:10", "horse-gallop:10", "cat-poses:20"])
    ap.add_argument("--kinds", default="affine,rigid")
    ap.add_argument("--settings", default=None, help="JSON: {name: setting}")
    ap.add_argument("--out", default=str(REPO / "results" / "shippable-settings.md"))
    args = ap.parse_args(argv)
    settings = json.loads(args.settings) if args.settings else DEFAULT_SETTINGS

    from threadpoolctl import threadpool_limits

    import hsis_nlp as hn
    from hsis_nlp.data import data_dir
    from hsis_nlp.pipeline import STAGES, SHIPPABLE_WARMUP_ITER, SHIPPABLE_TOL, SkinInputs, \
        StageLog, last_fit, run_stages, skin_options
    from hsis_nlp.stages import shippable, support_qp

    support_qp.warm()
    git = subprocess.run(["git", "-C", str(REPO), "rev-parse", "--short", "HEAD"],
                         capture_output=True, text=True).stdout.strip()
    lines = [
        "# K-sparse stage settings from the same dense rig",
        "",
        f"Command: `python benchmarks/shippable_settings.py {' '.join(argv or sys.argv[1:])}`"
        f"; git {git}; {time.strftime('%Y-%m-%dT%H:%M:%S%z')}; load average "
        f"{', '.join(f'{x:.1f}' for x in os.getloadavg())}.",
        "",
        "E_RMS of the stage's energy (thousandths of half the rest bounding-box diagonal); "
        "s: seconds of `shippable_rig` alone (one BLAS thread, numba's threads); its: "
        "iterations on every vertex.",
        "",
        "| case | kind | setting | E_RMS | s | its |",
        "|---|---|---|---|---|---|",
    ]
    with threadpool_limits(1, user_api="blas"):
        for case in args.cases:
            name, H = case.split(":")
            H = int(H)
            anim = hn.load_animation(str(data_dir() / f"{name}.obj"), str(data_dir() / name))
            for kind in args.kinds.split(","):
                opts = skin_options(handles=H, max_influences=4, rigid=kind == "rigid")
                inputs = SkinInputs.of(anim.rest, anim.poses, anim.faces, H)
                values, _ = run_stages(inputs, opts, StageLog(), stages=STAGES[:-1])
                fit = last_fit(values)
                for label, setting in settings.items():
                    kw = {"swap_every": shippable.SWAP_EVERY, "max_iter": 30,
                          "warmup_iter": SHIPPABLE_WARMUP_ITER, "tol": SHIPPABLE_TOL}
                    kw.update({k: v for k, v in setting.items() if k in KEYWORDS})
                    consts = {k: v for k, v in setting.items() if k not in KEYWORDS}
                    saved = {k: getattr(shippable, k) for k in consts}
                    for k, v in consts.items():
                        setattr(shippable, k, v)
                    try:
                        t = time.perf_counter()
                        res = shippable.shippable_rig(inputs.vb, inputs.Y, fit.X, fit.w, 4,
                                                      rigid=kind == "rigid", **kw)
                        seconds = time.perf_counter() - t
                    finally:
                        for k, v in saved.items():
                            setattr(shippable, k, v)
                    row = (f"| {name} H={H} | {kind} | {label} | "
                           f"{inputs.e_rms(res.history[-1]):.4f} | {seconds:.2f} | "
                           f"{len(res.history) - 1} |")
                    print(row, flush=True)
                    lines.append(row)
    Path(args.out).write_text("\n".join(lines) + "\n")
    print(f"written: {args.out}")


if __name__ == "__main__":
    main()
