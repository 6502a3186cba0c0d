#!/usr/bin/env python
"""How long CasADi takes to build the exact Hessian of the closest flat's Lagrangian.

Run from the repository root::

    python benchmarks/flat_exact_hessian.py [--cap 150] [--out results/flat-exact-hessian.md]

IPOPT with ``hessian_approximation=exact`` on a closest-flat problem asks the
problem for its Hessian of the Lagrangian (``problem.hessian_of_lagrangian()``:
CasADi's symbolic Hessian of the plain mapped objective) and then builds the
``nlpsol`` solver around it, all in native code before IPOPT's first
iteration, so IPOPT's ``max_wall_time`` does not bound it. This script times
both steps on synthetic flats (:mod:`hsis_nlp.synthetic`, the recipes' PCA
start) of growing vertex count N at a fixed number of variables n, and of
growing n at a fixed N. Each case runs in its own process, stopped after
``--cap`` seconds (a row marked stopped). One BLAS thread. Prints a Markdown
table; with ``--out`` also writes it.
"""

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent

#: (shape, resolution, poses P, handles H): N grows at n = 66, then n grows at N = 154,
#: then N grows at n = 276
CASES = [
    ("tube", 6, 2, 3), ("tube", 8, 2, 3), ("tube", 12, 2, 3), ("tube", 24, 2, 3),
    ("tube", 8, 4, 3), ("tube", 8, 4, 4), ("tube", 8, 6, 4), ("tube", 8, 8, 4),
    ("tube", 8, 8, 6),
    ("tube", 6, 6, 4), ("tube", 12, 6, 4), ("tube", 24, 6, 4),
]

CHILD = r"""
import json, sys, time
import casadi as ca
sys.path.insert(0, sys.argv[1])
from hsis_nlp.problem_file import flat_problem_from_animation
from hsis_nlp.synthetic import make_animation
from hsis_nlp.threads import limited_threads
shape, res, P, H = sys.argv[2], int(sys.argv[3]), int(sys.argv[4]), int(sys.argv[5])
with limited_threads(1):
    anim = make_animation(n_handles=H, n_poses=P, shape=shape, resolution=res, noise=0.001,
                          seed=1)
    prob = flat_problem_from_animation(anim.rest, anim.faces, anim.poses, H)
    prob.f  # the (compiled) objective, as IPOPT sees it, built before the clock starts
    out = {"N": int(anim.rest.shape[0]), "n": prob.n}
    print(json.dumps(out), flush=True)
    t = time.perf_counter()
    hl = prob.hessian_of_lagrangian()
    out["hess_lag_s"] = time.perf_counter() - t
    print(json.dumps(out), flush=True)
    t = time.perf_counter()
    ca.nlpsol("s", "ipopt", prob.nlp(), {"hess_lag": hl, "print_time": False,
              "ipopt": {"print_level": 0, "sb": "yes"}})
    out["nlpsol_s"] = time.perf_counter() - t
    print(json.dumps(out), flush=True)
"""


def run_case(case, cap):
    shape, res, P, H = case
    row = {"shape": shape, "resolution": res, "P": P, "H": H}
    t = time.perf_counter()
    try:
        proc = subprocess.run([sys.executable, "-c", CHILD, str(ROOT), shape, str(res), str(P),
                               str(H)], capture_output=True, text=True, timeout=cap)
        out = proc.stdout
        if proc.returncode:
            row["error"] = proc.stderr.strip().splitlines()[-1]
    except subprocess.TimeoutExpired as exc:
        out = exc.stdout.decode() if isinstance(exc.stdout, bytes) else (exc.stdout or "")
        row["stopped"] = f"stopped after {cap:g} s"
    lines = [ln for ln in out.splitlines() if ln.startswith("{")]
    if lines:
        row.update(json.loads(lines[-1]))
    row["wall_s"] = time.perf_counter() - t
    return row


def table(rows, cap):
    head = ("| shape | resolution | N vertices | P | H | n variables | hess_lag build (s) "
            "| nlpsol build (s) | note |")
    lines = [head, "|" + "---|" * 9]
    for r in rows:
        def s(key):
            return f"{r[key]:.2f}" if key in r else (f"> {cap:g}" if "stopped" in r else "")
        lines.append(f"| {r['shape']} | {r['resolution']} | {r.get('N', '')} | {r['P']} | "
                     f"{r['H']} | {r.get('n', '')} | {s('hess_lag_s')} | {s('nlpsol_s')} | "
                     f"{r.get('stopped', r.get('error', ''))} |")
    return "\n".join(lines) + "\n"


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--cap", type=float, default=150.0, help="seconds per case (default 150)")
    ap.add_argument("--out", help="also write the Markdown table here")
    args = ap.parse_args(argv)
    rows = []
    for case in CASES:
        rows.append(run_case(case, args.cap))
        print(json.dumps(rows[-1]), file=sys.stderr, flush=True)
    text = ("Made by `python benchmarks/flat_exact_hessian.py "
            + f"--cap {args.cap:g}`: CasADi's exact Hessian of the closest flat's Lagrangian "
            "(`hessian_of_lagrangian()`) and the IPOPT solver around it, on synthetic flats, "
            "one process per row, one BLAS thread.\n\n" + table(rows, args.cap))
    sys.stdout.write(text)
    if args.out:
        Path(args.out).write_text(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
