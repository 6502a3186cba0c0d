#!/usr/bin/env python
"""Settings of the K-sparse stage side by side, each from the same dense rig.

Run from the repository root::

    python benchmarks/shippable_settings.py
    python benchmarks/shippable_settings.py --cases lion-poses:10 --kinds rigid \\
        --settings '{"every 5": {"swap_every": 5}, "every 2": {"swap_every": 2}}'
    python benchmarks/shippable_settings.py --seeds 0,1,2,3

For each case and handle kind the dense rig is made once (``skin``'s stages
1-5 with the options ``skin(max_influences=4, rigid=...)`` uses, so the rigid
kind has its shorter flat), then :func:`hsis_nlp.stages.shippable.shippable_rig`
runs once per setting from it. A setting is a dict of ``shippable_rig``
keywords (``swap_every``, ``max_iter``, ``warmup_iter``, ``warmup_fraction``, ``tol``) and
module constants of ``hsis_nlp.stages.shippable`` in capitals (``GREEDY_EVERY``,
``RIGID_SWEEPS``, ``N_EXACT``, ``SWAPS``, ``EXCHANGE``, ...).
Each setting runs once per seed of the random vertex subsets (``--seeds``,
``shippable_rig(seed=...)``): the alternation ends in one of several local
minima, and which one depends on the subsets, so a setting is judged by the
mean and the worst over the seeds. E_RMS is that of the stage's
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
    "add-drop swaps": {"EXCHANGE": False},
    "exchanges without greedy (default)": {},
}
KEYWORDS = ("swap_every", "max_iter", "warmup_iter", "warmup_fraction", "tol")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cases", nargs="+",
                    default=["cat-poses:10", "lion-poses:10", "horse-gallop:10", "cat-poses:20"])
    ap.add_argument("--kinds", default="affine,rigid")
    ap.add_argument("--settings", default=None, help="JSON: {name: setting}")
    ap.add_argument("--seeds", default="0,1,2,3",
                    help="seeds of the random vertex subsets, comma-separated")
    ap.add_argument("--out", default=str(REPO / "results" / "shippable-settings.md"))
    args = ap.parse_args(argv)
    settings = json.loads(args.settings) if args.settings else DEFAULT_SETTINGS
    seeds = [int(x) for x in args.seeds.split(",")]

    from threadpoolctl import threadpool_limits

    import hsis_nlp as hn
    from hsis_nlp.data import data_dir
    from hsis_nlp.pipeline import STAGES, SHIPPABLE_MAX_ITER, SHIPPABLE_WARMUP_ITER, \
        SHIPPABLE_TOL, SkinInputs, StageLog, last_fit, run_stages, skin_options
    from hsis_nlp.stages import kernels, shippable

    kernels.load()
    git = subprocess.run(["git", "-C", str(REPO), "rev-parse", "--short", "HEAD"],
                         capture_output=True, text=True).stdout.strip()
    lines = [
        "# K-sparse stage settings from the same dense rig",
        "",
        f"Command: `python benchmarks/shippable_settings.py {' '.join(argv or sys.argv[1:])}`"
        f"; git {git}; {time.strftime('%Y-%m-%dT%H:%M:%S%z')}; load average "
        f"{', '.join(f'{x:.1f}' for x in os.getloadavg())}.",
        "",
        "E_RMS of the stage's energy (thousandths of half the rest bounding-box diagonal), "
        f"mean and worst over the seeds {', '.join(map(str, seeds))} of the random vertex "
        "subsets, then each seed's; s: mean seconds of `shippable_rig` alone (one BLAS "
        "thread, the kernels on OpenMP threads); its: iterations on every vertex, per seed.",
        "",
        "| case | kind | setting | E_RMS mean | worst | per seed | s | its |",
        "|---|---|---|---|---|---|---|---|",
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
                    kw = {"swap_every": shippable.SWAP_EVERY, "max_iter": SHIPPABLE_MAX_ITER[kind],
                          "warmup_iter": SHIPPABLE_WARMUP_ITER[kind], "tol": SHIPPABLE_TOL}
                    kw.update({k: v for k, v in setting.items() if k in KEYWORDS})
                    consts = {k: v for k, v in setting.items() if k not in KEYWORDS}
                    saved = {k: getattr(shippable, k) for k in consts}
                    for k, v in consts.items():
                        setattr(shippable, k, v)
                    errors, seconds, its = [], [], []
                    try:
                        for seed in seeds:
                            t = time.perf_counter()
                            res = shippable.shippable_rig(inputs.vb, inputs.Y, fit.X, fit.w, 4,
                                                          rigid=kind == "rigid", seed=seed, **kw)
                            seconds.append(time.perf_counter() - t)
                            errors.append(inputs.e_rms(res.history[-1]))
                            its.append(len(res.history) - 1)
                    finally:
                        for k, v in saved.items():
                            setattr(shippable, k, v)
                    row = (f"| {name} H={H} | {kind} | {label} | "
                           f"{sum(errors) / len(errors):.4f} | {max(errors):.4f} | "
                           f"{' '.join(f'{e:.3f}' for e in errors)} | "
                           f"{sum(seconds) / len(seconds):.2f} | {' '.join(map(str, its))} |")
                    print(row, flush=True)
                    lines.append(row)
    Path(args.out).write_text("\n".join(lines) + "\n")
    print(f"written: {args.out}")


if __name__ == "__main__":
    main()
