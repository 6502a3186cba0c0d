#!/usr/bin/env python
"""Time and peak memory of `hsis skin` against mesh size N and pose count P.

Run from the repository root (nice'd: the machine is shared)::

    nice -n 5 python benchmarks/scaling.py                    # N 5k, 20k, 80k x P 10, 100, 400
    nice -n 5 python benchmarks/scaling.py --sizes 5000,20000 --poses 10,100 --budget 1800

Every point is one subprocess (``--worker``) on an animation from the
project's generator (``hsis_nlp.synthetic.make_animation``, creature shape,
a ground-truth affine rig of ``--gt-handles`` handles, noise 1e-4), skinned
with ``-H`` handles: the wall time of ``skin()`` and of each stage (its
report), and the peak resident memory of the child (``ru_maxrss`` from
``os.wait4``). Points run smallest first; once ``--budget`` seconds have
passed no new point starts, and the table says which were not run. The
growth exponents are least-squares slopes of log(time) and log(memory above
the imports' baseline) against log N (at each P) and log P (at each N).

Writes ``OUT/scaling.md`` and ``OUT/scaling.json`` (rewritten after every point).
"""

import argparse
import json
import math
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
#: vertices of the creature mesh ~ 2.6 resolution^2 (resolution 32: 2,663 vertices)
def resolution_for(n_vertices):
    return max(6, int(round(32 * math.sqrt(n_vertices / 2663.0))))


def worker(spec_path, result_path):
    spec = json.loads(Path(spec_path).read_text())
    out = {"ok": False}
    try:
        import resource

        from hsis_nlp import skin
        from hsis_nlp.synthetic import make_animation

        out["rss_imports_mib"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
        anim = make_animation(n_handles=spec["gt_handles"], n_poses=spec["P"],
                              resolution=spec["resolution"], noise=1e-4, seed=1)
        rest, faces, poses = anim.rest, anim.faces, anim.poses
        del anim
        out["n_vertices"], out["n_poses"] = int(rest.shape[0]), int(poses.shape[0])
        out["rss_input_mib"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
        out["input_mib"] = (rest.nbytes + poses.nbytes) / 2 ** 20
        from hsis_nlp.memory import estimate_peak_mib

        out["estimate_mib"] = estimate_peak_mib(rest.shape[0], poses.shape[0], spec["H"])
        t = time.perf_counter()
        _, rep = skin(rest, faces, poses, handles=spec["H"])
        out["seconds"] = time.perf_counter() - t
        out["stages"] = {k: v.get("seconds") for k, v in rep["stages"].items()}
        out["e_rms"] = rep["e_rms"]
        out["mves_complete"] = rep["stages"]["mves"]["complete"]
        out["mves_message"] = rep["stages"]["mves"]["message"]
        out["warnings"] = rep["warnings"]
        out["ok"] = True
    except Exception as exc:  # reported in the table
        import traceback

        traceback.print_exc()
        out["error"] = f"{type(exc).__name__}: {exc}"
    Path(result_path).write_text(json.dumps(out))


def run_point(spec, timeout):
    with tempfile.TemporaryDirectory() as tmp:
        sp, rp = Path(tmp) / "spec.json", Path(tmp) / "result.json"
        sp.write_text(json.dumps(spec))
        env = dict(os.environ, PYTHONPATH=str(REPO))
        t = time.perf_counter()
        proc = subprocess.Popen([sys.executable, __file__, "--worker", str(sp), "--result",
                                 str(rp)], env=env)
        timed_out = False
        while True:
            pid, status, ru = os.wait4(proc.pid, os.WNOHANG)
            if pid:
                break
            if timeout and time.perf_counter() - t > timeout:
                proc.kill()
                timed_out = True
            time.sleep(0.2)
        res = json.loads(rp.read_text()) if rp.exists() else {"ok": False}
        res["process_seconds"] = time.perf_counter() - t
        res["peak_mib"] = ru.ru_maxrss / 1024
        res["timed_out"] = timed_out
        if timed_out:
            res["error"] = f"stopped after {timeout:g} s"
        return res


def slope(xs, ys):
    pts = [(math.log(x), math.log(y)) for x, y in zip(xs, ys) if x > 0 and y and y > 0]
    if len(pts) < 2:
        return None
    mx = sum(p[0] for p in pts) / len(pts)
    my = sum(p[1] for p in pts) / len(pts)
    den = sum((p[0] - mx) ** 2 for p in pts)
    return sum((p[0] - mx) * (p[1] - my) for p in pts) / den if den else None


def write(out_dir, args, done, skipped, started):
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / "scaling.json").write_text(json.dumps(
        {"argv": sys.argv[1:], "started": started, "points": done, "not_run": skipped},
        indent=1))
    lines = [f"# Scaling of `hsis skin` (H={args.handles})", "",
             f"Command: `python benchmarks/scaling.py {' '.join(sys.argv[1:])}`; started "
             f"{started}; git {_git()}. Generated creature animations (hsis_nlp.synthetic, "
             f"{args.gt_handles} ground-truth handles, noise 1e-4). One subprocess per point; "
             "`peak MiB` is its ru_maxrss; `above input` subtracts the peak after imports and "
             "generating the input (which the method cannot avoid); `estimate` is the peak "
             "that `skin` estimates before it starts (hsis_nlp.memory). Shared 2-core "
             "machine: times are noisy.", "",
             "| N | P | input MiB | s (skin) | per_vertex | closest_flat | mves | weights | refine "
             "| peak MiB | estimate | above input | E_RMS | MVES |", "|" + "---|" * 14]
    for d in done:
        st = d.get("stages", {})
        lines.append("| " + " | ".join([
            str(d.get("n_vertices", d["N"])), str(d["P"]), _f(d.get("input_mib"), "{:.0f}"),
            _f(d.get("seconds"), "{:.1f}"),
            *[_f(st.get(k), "{:.1f}") for k in ("per_vertex", "closest_flat", "mves", "weights",
                                                "refine")],
            _f(d.get("peak_mib"), "{:.0f}"), _f(d.get("estimate_mib"), "{:.0f}"),
            _f(_above(d), "{:.0f}"), _f(d.get("e_rms"), "{:.4f}"),
            ("at its minimum" if d.get("mves_complete") else "limit reached")
            if d.get("ok") else d.get("error", "failed")]) + " |")
    if skipped:
        lines += ["", "Not run (the time budget of "
                  f"{args.budget:g} s was used): " + ", ".join(f"N={s['N']} P={s['P']}"
                                                             for s in skipped) + "."]
    lines += ["", "## Growth exponents (log-log least-squares slopes)", "",
              "| over | at | time | memory above input |", "|---|---|---|---|"]
    ok = [d for d in done if d.get("ok")]
    for P in sorted({d["P"] for d in ok}):
        g = [d for d in ok if d["P"] == P]
        lines.append(f"| N | P={P} | {_f(slope([d['n_vertices'] for d in g], [d['seconds'] for d in g]))} "
                     f"| {_f(slope([d['n_vertices'] for d in g], [_above(d) for d in g]))} |")
    for N in sorted({d["N"] for d in ok}):
        g = [d for d in ok if d["N"] == N]
        lines.append(f"| P | N~{N} | {_f(slope([d['P'] for d in g], [d['seconds'] for d in g]))} "
                     f"| {_f(slope([d['P'] for d in g], [_above(d) for d in g]))} |")
    (out_dir / "scaling.md").write_text("\n".join(lines) + "\n")


def _above(d):
    if d.get("peak_mib") is None or d.get("rss_input_mib") is None:
        return None
    return max(d["peak_mib"] - d["rss_input_mib"], 1.0)


def _f(x, fmt="{:.2f}"):
    return "" if x is None else fmt.format(x)


def _git():
    try:
        return subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=REPO,
                              capture_output=True, text=True).stdout.strip()
    except OSError:
        return "?"


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--sizes", default="5000,20000,80000", help="vertex counts N")
    ap.add_argument("--poses", default="10,100,400", help="pose counts P")
    ap.add_argument("-H", "--handles", type=int, default=10)
    ap.add_argument("--gt-handles", type=int, default=10)
    ap.add_argument("--budget", type=float, default=3600.0,
                    help="seconds after which no new point starts")
    ap.add_argument("--timeout", type=float, default=1800.0, help="stop a point after this")
    ap.add_argument("--out", default="results")
    ap.add_argument("--worker", help=argparse.SUPPRESS)
    ap.add_argument("--result", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.worker:
        worker(args.worker, args.result)
        return 0
    started = time.strftime("%Y-%m-%dT%H:%M:%S%z")
    grid = sorted(((int(n), int(p)) for n in args.sizes.split(",") for p in args.poses.split(",")),
                  key=lambda np_: np_[0] * np_[1])
    t0 = time.perf_counter()
    done, skipped = [], []
    for N, P in grid:
        if time.perf_counter() - t0 > args.budget:
            skipped.append({"N": N, "P": P})
            continue
        spec = {"N": N, "P": P, "H": args.handles, "gt_handles": args.gt_handles,
                "resolution": resolution_for(N)}
        print(f"N~{N} P={P} ...", flush=True)
        res = run_point(spec, args.timeout)
        res.update(N=N, P=P)
        print(f"  {res.get('seconds', float('nan')):.1f} s, peak {res['peak_mib']:.0f} MiB "
              f"{res.get('error', '')}", flush=True)
        done.append(res)
        write(REPO / args.out, args, done, skipped, started)
    write(REPO / args.out, args, done, skipped, started)
    return 0


if __name__ == "__main__":
    sys.exit(main())
