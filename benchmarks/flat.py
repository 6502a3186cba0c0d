#!/usr/bin/env python
"""The closest flat's back-ends inside `hsis skin`, side by side with Dem Bones.

Run from the repository root::

    python benchmarks/flat.py                      # cat 10, lion 10, horse 10, cat 20
    python benchmarks/flat.py --cases cat-poses:10 --configs alternating varpro:max_time=5

Each configuration (``SOLVER[:KEY=VALUE,...]``, the flat back-end and its
options) runs `hsis skin` with the defaults otherwise; Dem Bones with at most
4 influences and one OpenMP thread. Every run is a subprocess of
``benchmarks/run.py`` (its worker: wall time, E_RMS by :func:`hsis_nlp.evaluate`
on the rig), one after another, so that the times of one case are measured
side by side. Writes ``OUT.md`` and ``OUT.json`` (default
``results/flat-benchmark``).
"""

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import run  # noqa: E402  (benchmarks/run.py: the worker and the subprocess runner)

CASES = [("cat-poses", 10), ("lion-poses", 10), ("horse-gallop", 10), ("cat-poses", 20)]
#: targets of issue 13: E_RMS of the final rig
TARGETS = {("cat-poses", 10): 2.70, ("lion-poses", 10): 2.64, ("horse-gallop", 10): 1.70,
           ("cat-poses", 20): 0.23}
CONFIGS = ["alternating", "varpro"]


def parse_config(text):
    solver, _, rest = text.partition(":")
    opts = {}
    for item in filter(None, rest.split(",")):
        k, _, v = item.partition("=")
        opts[k.strip()] = v.strip()
    return solver.strip(), opts


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cases", nargs="+", help="e.g. cat-poses:10,20 lion-poses:10")
    ap.add_argument("--configs", nargs="+", default=CONFIGS,
                    help="flat back-ends, SOLVER[:KEY=VALUE,...] (default alternating varpro)")
    ap.add_argument("--out", default="results/flat-benchmark", help="output stem")
    ap.add_argument("--timeout", type=float, default=900.0, help="seconds per run")
    a = ap.parse_args(argv)
    cases = run.parse_cases(a.cases) if a.cases else CASES
    info = run.machine_info()
    rows = []
    out = Path(a.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    for dataset, H in cases:
        specs = [("dembones-4", {"dataset": dataset, "handles": H, "method": "dembones-4",
                                 "nnz": 4}, {"OMP_NUM_THREADS": "1"})]
        for c in a.configs:
            solver, opts = parse_config(c)
            specs.append((c, {"dataset": dataset, "handles": H, "method": "hsis",
                              "flat_solver": solver, "flat_options": opts}, {}))
        for label, spec, env in specs:
            run.log(f"{dataset} H={H}: {label} ...")
            res = run.run_child(spec, env, timeout=a.timeout)
            flat = res.get("stages", {}).get("closest_flat", {})
            rows.append({
                "dataset": dataset, "handles": H, "method": label, "ok": res.get("ok"),
                "seconds": res.get("method_seconds"), "e_rms": res.get("e_rms"),
                "flat_e_rms": flat.get("e_rms"), "flat_seconds": flat.get("seconds"),
                "flat_status": flat.get("status"), "flat_optimality": flat.get("optimality"),
                "flat_iterations": flat.get("iterations"), "error": res.get("error"),
                "library": res.get("library"),
            })
            run.log(f"  E_RMS {res.get('e_rms')} in {res.get('method_seconds')} s")
            _write(out, info, rows, sys.argv)
    info["loadavg_end"] = list(run.os.getloadavg())
    _write(out, info, rows, sys.argv)


def _f(x, fmt):
    return "" if x is None else fmt.format(x)


def _write(out, info, rows, argv):
    lines = [f"Made by `python benchmarks/{Path(argv[0]).name} {' '.join(argv[1:])}` "
             f"(git {info.get('git')}, {info.get('date')}, load average at the start "
             f"{', '.join(f'{v:.1f}' for v in info.get('loadavg_start', []))}"
             + (f", at the end {', '.join(f'{v:.1f}' for v in info['loadavg_end'])}"
                if "loadavg_end" in info else "") + ").",
             "", "One run each, one case's runs one after another (times compare within a case).",
             "", "| case | method | E_RMS | target | seconds | Dem Bones-4 seconds | time ok "
             "| flat E_RMS | flat seconds | flat status | flat optimality |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    dem = {(r["dataset"], r["handles"]): r["seconds"] for r in rows if r["method"] == "dembones-4"}
    for r in rows:
        key = (r["dataset"], r["handles"])
        t = TARGETS.get(key)
        hs = r["method"] != "dembones-4"
        d = dem.get(key)
        ok = "" if not hs or d is None or r["seconds"] is None else \
            ("yes" if r["seconds"] <= d else "no")
        met = "" if not hs or t is None or r["e_rms"] is None else \
            (f"{t} ({'met' if r['e_rms'] <= t else 'not met'})")
        lines.append(
            f"| {r['dataset']} H={r['handles']} | {r['method']} | {_f(r['e_rms'], '{:.4f}')} "
            f"| {met} | {_f(r['seconds'], '{:.2f}')} | {_f(d, '{:.2f}') if hs else ''} | {ok} "
            f"| {_f(r['flat_e_rms'], '{:.4f}')} | {_f(r['flat_seconds'], '{:.2f}')} "
            f"| {r['flat_status'] or (r['error'] or '')} | {_f(r['flat_optimality'], '{:.1e}')} |")
    out.with_suffix(".md").write_text("\n".join(lines) + "\n")
    out.with_suffix(".json").write_text(json.dumps({"machine": info, "rows": rows}, indent=1))


if __name__ == "__main__":
    main()
