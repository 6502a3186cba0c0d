#!/usr/bin/env python
"""Evaluations per second of the closest flat's CasADi objective and gradient.

Run from the repository root (HSIS_DATA set for the recipes)::

    python benchmarks/flat_evaluation.py problems/recipe-cat-poses-10.json [--seconds 5]

For each problem: the functions IPOPT and nlopt call (``problem.function("f")``
and ``problem.function("grad_f")``, CasADi's ``grad:f:x``), evaluated at the
problem's initial point for ``--seconds`` each, once with the objective
compiled to C (:mod:`hsis_nlp.compiled`) and once through CasADi's virtual
machine (``compile=False``), side by side in one process; then the numpy
objective (``problem.evaluate``) for scale. Prints a Markdown table; with
``--out FILE.md`` also writes it. One BLAS thread, as in ``hsis skin``.
"""

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from hsis_nlp.problem_file import load_problem  # noqa: E402
from hsis_nlp.stages.closest_flat import closest_flat_problem  # noqa: E402
from hsis_nlp.threads import limited_threads  # noqa: E402


def rate(fun, seconds):
    """Calls per second of ``fun()`` over about ``seconds`` (after one warm-up call)."""
    fun()
    k, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        fun()
        k += 1
    return k / (time.perf_counter() - t0)


def measure(path, seconds):
    base = load_problem(path)
    rows = []
    for mode in ("compiled", "plain"):
        prob = closest_flat_problem(**base.inputs, **base.options, compile=mode == "compiled")
        t = time.perf_counter()
        prob.f  # builds (and compiles, or loads the cached library)
        F, G = prob.function("f"), prob.function("grad_f")
        build = time.perf_counter() - t
        x, p = base.x0, prob.p_value
        ev = prob.evaluation or {}
        rows.append({
            "problem": Path(path).stem, "n": prob.n,
            "evaluation": ev.get("evaluation"),
            "note": ("cached library" if ev.get("cached") else
                     f"compiled in {ev.get('seconds', 0):.1f} s" if mode == "compiled"
                     and ev.get("evaluation") == "compiled" else ev.get("reason", "")),
            "build_s": build,
            "f_per_s": rate(lambda: F(x, p), seconds),
            "grad_per_s": rate(lambda: G(x, p), seconds),
            "f": float(F(x, p)),
        })
    rows.append({"problem": Path(path).stem, "n": base.n, "evaluation": "numpy (evaluate)",
                 "note": "the back-ends' own objective", "build_s": 0.0,
                 "f_per_s": rate(lambda: base.evaluate(base.x0), seconds), "grad_per_s": None,
                 "f": base.evaluate(base.x0)})
    return rows


def table(rows):
    out = ["| problem | n | evaluation | f evals/s | grad evals/s | build s | f(x0) | note |",
           "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        g = "" if r["grad_per_s"] is None else f"{r['grad_per_s']:.3g}"
        out.append(f"| {r['problem']} | {r['n']} | {r['evaluation']} | {r['f_per_s']:.3g} | {g} "
                   f"| {r['build_s']:.2f} | {r['f']:.12g} | {r['note']} |")
    return "\n".join(out) + "\n"


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("problems", nargs="+")
    ap.add_argument("--seconds", type=float, default=5.0)
    ap.add_argument("--out")
    args = ap.parse_args(argv)
    rows = []
    with limited_threads(1):
        for p in args.problems:
            rows += measure(p, args.seconds)
    text = table(rows)
    print(text)
    if args.out:
        cmd = "python benchmarks/flat_evaluation.py " + " ".join(sys.argv[1:])
        Path(args.out).write_text(f"Made by `{cmd}`\n\n" + text)


if __name__ == "__main__":
    main()
