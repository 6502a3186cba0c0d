#!/usr/bin/env python
"""Give the flat recipes their references: the objective of one long run (a recipe step).

Run from the repository root, with HSIS_DATA set to the shared animations::

    python problems/converge_recipes.py --max-time 600 problems/recipe-cat-poses-10.json

Each recipe is compiled (or taken from the cache), solved once by
:func:`hsis_nlp.reference.long_run_reference` (varpro with tol 0 for
``--max-time`` seconds, from the recipe's PCA start), and the recipe file
gets the lower of its old reference and the new objective, with how it was
obtained (``reference.obtained``) and every candidate so far
(``reference.candidates``); the compiled manifest inherits it, in its
``reference`` and its ``provenance.reference``. Minutes per recipe: run it
when a recipe is made or its problem changes, never from ``hsis`` itself.
"""

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from hsis_nlp.output import atomic_open  # noqa: E402
from hsis_nlp.problem_file import load_problem  # noqa: E402
from hsis_nlp.reference import long_run_reference  # noqa: E402
from hsis_nlp.threads import limited_threads  # noqa: E402


def converge(path, max_time):
    """Run the long solve of one recipe and write its reference; returns the new reference."""
    path = Path(path)
    recipe = json.loads(path.read_text())
    problem = load_problem(path)
    new, how = long_run_reference(problem, max_time)
    old = recipe.get("reference")
    candidates = list((old or {}).get("candidates") or [])
    if old and not old.get("candidates"):
        candidates.append({"objective": old["objective"], "e_rms": old.get("e_rms"),
                           "how": old.get("note") or old.get("obtained")})
    candidates.append({"objective": new["objective"], "e_rms": new.get("e_rms"),
                       "how": how["how"]})
    new["obtained"] = how
    keep = new if old is None or new["objective"] <= old["objective"] else dict(old)
    keep["candidates"] = candidates
    recipe["reference"] = keep
    with atomic_open(path, "w") as fh:
        fh.write(json.dumps(recipe, indent=1) + "\n")
    return keep, new


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("recipes", nargs="+")
    ap.add_argument("--max-time", type=float, default=600.0,
                    help="seconds of the long run of each recipe (default 600)")
    args = ap.parse_args(argv)
    with limited_threads(1):
        for r in args.recipes:
            keep, new = converge(r, args.max_time)
            print(f"{r}: long run {new['objective']:.10g} (E_RMS {new.get('e_rms', float('nan')):.4f})"
                  f"; reference {keep['objective']:.10g} +- {keep['objective_tol']:.3g}", flush=True)


if __name__ == "__main__":
    main()
