"""Many solvers on many problems: one table (Markdown and CSV) and a plot per problem.

::

    rows = compare([problem], ["ipopt", "nlopt:LD_SLSQP", "alternating"])
    write_outputs(rows, "results/compare-suite")

Every solver runs on every problem from the problem's own initial point. A
solver that cannot take a problem (``alternating`` on a constrained stage,
``nlopt:LD_MMA`` on equalities ...) gives a row with status ``error`` and
the reason; nothing is raised. Objectives and violations in the table are
the Problem's own numbers (the Result contract); ``E_RMS`` is the stage's
metric where it defines one.
"""

import csv
import json
import math
import re
from pathlib import Path

import numpy as np

from .backends import check_options, parse_solver, solve, time_option
from .errors import HsisError
from .output import atomic_open
from .result import Status

#: seconds every solve of :func:`compare` (and ``hsis compare``) may take unless told otherwise
DEFAULT_TIME_LIMIT = 60.0

#: table columns: (key, heading)
COLUMNS = [
    ("problem", "problem"),
    ("solver", "solver"),
    ("status", "status"),
    ("objective", "objective"),
    ("reference_difference", "f - f_ref"),
    ("reached", "ref reached"),  # yes / no / better (below the reference beyond its tol)
    ("constraint_violation", "violation"),
    ("e_rms", "E_RMS"),
    ("iterations", "iterations"),
    ("evaluations", "evaluations"),
    ("seconds", "seconds"),
    ("f_per_second", "f evals/s"),
    ("grad_per_second", "grad evals/s"),
    ("evaluation", "evaluated by"),
    ("optimality", "optimality"),
    ("time_limit", "time limit (s)"),
]


def parse_spec(spec):
    """Split a solver spec with inline options, ``"ipopt[hessian_approximation=limited-memory]"``.

    Parameters
    ----------
    spec : str
        A solver name, optionally followed by ``[key=value;key=value ...]``
        (``;`` or ``,`` between options), so that one table can hold the
        same back-end with two settings.

    Returns
    -------
    (str, dict)
        The solver name and the inline options (strings; back-ends coerce).
    """
    spec = str(spec).strip()
    if not spec.endswith("]") or "[" not in spec:
        return spec, {}
    name, _, inner = spec[:-1].partition("[")
    opts = {}
    for item in re.split(r"[;,]", inner):
        if not item.strip():
            continue
        key, eq, value = item.partition("=")
        if not eq or not key.strip():
            raise HsisError(f"solver {spec!r}: inline options are key=value, got {item!r}")
        opts[key.strip()] = value.strip()
    return name.strip(), opts


def split_solvers(text):
    """``"ipopt,nlopt:LD_MMA[maxeval=10,maxtime=5]"`` -> the specs (commas inside [] kept)."""
    out, depth, cur = [], 0, ""
    for ch in str(text):
        depth += (ch == "[") - (ch == "]")
        if ch == "," and depth == 0:
            out.append(cur.strip())
            cur = ""
        else:
            cur += ch
    out.append(cur.strip())
    return [s for s in out if s]


def solver_options(solver, options=None, time_limit=None):
    """The options of one solver from a dict keyed by back-end or full solver name.

    Parameters
    ----------
    solver : str
        ``"ipopt"``, ``"nlopt:LD_SLSQP"``, ``"ipopt[tol=1e-10]"`` ...
    options : dict, optional
        ``{"nlopt": {...}, "nlopt:LD_SLSQP": {...}, "ipopt": {...}}``; the
        back-end's entry is applied first, then the full name's, then the
        full spec's, then the spec's inline options.
    time_limit : float, optional
        Seconds, set through the back-end's ``TIME_OPTION`` unless the
        options set it.

    Returns
    -------
    dict

    Raises
    ------
    SolverError
        An unknown solver, or an option it does not take or of the wrong
        type (checked here, before any solve).
    """
    name, inline = parse_spec(solver)
    base, _ = parse_solver(name)
    out = {}
    options = options or {}
    for key in dict.fromkeys([base, name, solver]):
        out.update(options.get(key, {}))
    out.update(inline)
    if time_limit is not None and time_option(base) not in out:
        out[time_option(base)] = float(time_limit)
    check_options(name, out)
    return out


def problem_label(problem):
    """Short name of a problem for tables and file names.

    The recipe's stem for a compiled recipe, else the file stem, else the
    stage and name.
    """
    recipe = ((problem.manifest or {}).get("provenance") or {}).get("recipe")
    if recipe:
        return Path(recipe).stem
    src = problem.source
    if src:
        return Path(src).stem
    return f"{problem.stage}-{problem.name}" if problem.name else problem.stage


def run_one(problem, solver, options=None, label=None):
    """One solver on one problem, as a table row (never raises for solver trouble).

    Parameters
    ----------
    problem : Problem
    solver : str
    options : dict, optional
        Options of that solver.
    label : str, optional
        The problem's name in the table.

    Returns
    -------
    dict
        The :data:`COLUMNS` keys, plus ``stage``, ``message``,
        ``native_status``, ``reference``, ``reference_tolerance``,
        ``history`` (list of (seconds, objective)) and ``options``.
    """
    from .problem_file import check_reference

    from .shown_warnings import shown_warnings

    row = {
        "problem": label or problem_label(problem),
        "stage": problem.stage,
        "solver": solver,
        "options": dict(options or {}),
    }
    try:
        with shown_warnings() as shown:
            row["warnings"] = shown
            res = solve(problem, parse_spec(solver)[0], options)
    except HsisError as exc:
        row.update(_error_row(str(exc)))
        return row
    except Exception as exc:  # noqa: BLE001 - a crashing solver is a row, not a crash
        row.update(_error_row(f"{type(exc).__name__}: {exc}"))
        return row
    metrics = {}
    try:
        metrics = problem.stage_metrics(res.x)
    except Exception as exc:  # noqa: BLE001
        metrics = {"metrics_error": str(exc)}
    ref = check_reference(problem, res)
    row.update({
        "status": Status(res.status).value,
        "objective": float(res.objective),
        "constraint_violation": float(res.constraint_violation),
        "e_rms": metrics.get("e_rms"),
        "iterations": int(res.iterations),
        "evaluations": int(res.evaluations),
        "seconds": float(res.seconds),
        "build_seconds": float(res.build_seconds),
        # objective and gradient evaluations per second of the solve (what the
        # formulation's evaluation costs, per back-end), and what evaluated them
        "f_per_second": res.evaluations / max(res.seconds, 1e-9),
        "grad_per_second": res.gradient_evaluations / max(res.seconds, 1e-9),
        "evaluation": evaluated_by(problem, solver),
        "optimality": None if res.optimality is None else float(res.optimality),
        "message": res.message,
        "native_status": res.native_status,
        "metrics": {k: v for k, v in metrics.items() if k != "e_rms"},
        "reference": ref["reference"] if ref else None,
        "reference_tolerance": ref["tolerance"] if ref else None,
        "reference_difference": ref["difference"] if ref else None,
        "reached": ref["reached"] if ref else None,
        "better": ref["better"] if ref else None,
        "history": [(float(t), float(f)) for t, f in res.history],
        "constrained": problem.m > 0,
        "options": res.summary()["options"],
        # options the problem recommended and the row's own options did not set
        "recommended_options": dict(res.recommended_options),
    })
    return row


def evaluated_by(problem, solver):
    """What evaluated the objective of a solve: ``"compiled C"``, ``"CasADi"`` or ``"own"``.

    A back-end that declares ``USES_PROBLEM_FUNCTIONS = True`` (IPOPT, nlopt)
    evaluates the Problem's CasADi functions: compiled C where the stage
    compiled them (``problem.evaluation``), else CasADi's virtual machine.
    The others evaluate the objective their own way (numpy).
    """
    from .backends import get_backend

    try:
        uses = getattr(get_backend(parse_spec(solver)[0]), "USES_PROBLEM_FUNCTIONS", False)
    except HsisError:
        return None
    if not uses:
        return "own"
    ev = (problem.evaluation or {}).get("evaluation")
    return "compiled C" if ev == "compiled" else "CasADi"


def _error_row(reason):
    return {
        "status": Status.ERROR.value,
        "objective": None,
        "constraint_violation": None,
        "e_rms": None,
        "iterations": 0,
        "evaluations": 0,
        "seconds": 0.0,
        "build_seconds": 0.0,
        "f_per_second": None,
        "grad_per_second": None,
        "evaluation": None,
        "optimality": None,
        "message": reason,
        "native_status": None,
        "metrics": {},
        "reference": None,
        "reference_tolerance": None,
        "reference_difference": None,
        "reached": None,
        "better": None,
        "history": [],
    }


def compare(problems, solvers, options=None, time_limit=DEFAULT_TIME_LIMIT, progress=None,
            blas_threads=1):
    """Every solver on every problem.

    Parameters
    ----------
    problems : list of Problem or of (label, Problem)
    solvers : list of str
        Solver names or specs with inline options (:func:`parse_spec`).
    options : dict, optional
        Per back-end or per solver options (see :func:`solver_options`).
    time_limit : float or None
        Wall-time limit in seconds for every solve (default
        :data:`DEFAULT_TIME_LIMIT`, so that a comparison ends by itself;
        None: none). A solver's own time option overrides it. Each row
        records the limit that applied as ``time_limit``.
    progress : callable, optional
        ``progress(row)`` after every solve.
    blas_threads : int or None
        BLAS threads during the solves (numpy's and CasADi's,
        :func:`hsis_nlp.threads.limited_threads`), 1 by default as in
        :func:`hsis_nlp.pipeline.skin`: the products here are small and many,
        and extra threads only slow them down on a shared machine. None
        leaves the BLAS alone.

    Returns
    -------
    list of dict
        One row per (problem, solver), problems outer (see :func:`run_one`).
    """
    if blas_threads is not None:
        from .threads import limited_threads

        with limited_threads(blas_threads):
            return compare(problems, solvers, options, time_limit, progress, None)
    rows = []
    for item in problems:
        label, prob = item if isinstance(item, tuple) else (problem_label(item), item)
        for s in solvers:
            try:
                opts = solver_options(s, options, time_limit)
            except HsisError as exc:  # unknown solver name: a row too
                row = {"problem": label, "stage": prob.stage, "solver": s, "options": {}}
                row.update(_error_row(str(exc)))
            else:
                row = run_one(prob, s, opts, label=label)
                base = parse_solver(parse_spec(s)[0])[0]
                limit = opts.get(time_option(base))
                try:
                    row["time_limit"] = float(limit) if limit not in (None, "") else None
                except (TypeError, ValueError):  # the back-end refused it: the row says so
                    row["time_limit"] = None
            row.setdefault("time_limit", None)
            rows.append(row)
            if progress is not None:
                progress(row)
    return rows


# ---------------------------------------------------------------------------
# output


def _cell(key, v):
    if v is None:
        return "" if key != "e_rms" else "n/a"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if key == "reached" and v == "better":
        return "better"
    if key in ("objective", "reference_difference"):
        return f"{v:.10g}"
    if key == "constraint_violation":
        return f"{v:.2e}"
    if key == "e_rms":
        return f"{v:.4f}"
    if key == "seconds":
        return f"{v:.3f}"
    if key == "time_limit":
        return f"{v:g}" if v > 0 else "none"
    if key == "optimality":
        return f"{v:.2e}"
    if key in ("f_per_second", "grad_per_second"):
        return f"{v:.4g}"
    return str(v)


def markdown_table(rows):
    """The rows as a GitHub Markdown table, with the error reasons listed below it.

    Parameters
    ----------
    rows : list of dict

    Returns
    -------
    str
    """
    head = "| " + " | ".join(h for _, h in COLUMNS) + " |"
    sep = "|" + "|".join("---" for _ in COLUMNS) + "|"
    lines = [head, sep]
    for r in rows:
        cells = []
        for k, _ in COLUMNS:
            v = r.get(k)
            if k == "reached" and v and r.get("better"):
                v = "better"  # below the reference by more than its tolerance
            cells.append(_cell(k, v).replace("|", "/"))
        lines.append("| " + " | ".join(cells) + " |")
    notes = [r for r in rows if r.get("status") != Status.SUCCESS.value and r.get("message")]
    if notes:
        lines += ["", "Solver messages (rows not reporting success):", ""]
        for r in notes:
            msg = re.sub(r"\s+", " ", str(r["message"]))
            lines.append(f"- {r['problem']} / {r['solver']}: {r['status']}: {msg}")
    recommended = [r for r in rows if r.get("recommended_options")]
    if recommended:
        lines += ["", "Options the problem recommends, applied where the row did not set them "
                  "(give the option to override, e.g. `ipopt[hessian_approximation=exact]`):",
                  ""]
        for r in recommended:
            lines.append(f"- {r['problem']} / {r['solver']}: "
                         f"{format_options(r['recommended_options'])}")
    warned = [r for r in rows if r.get("warnings")]
    if warned:
        lines += ["", "Warnings:", ""]
        for r in warned:
            for msg in r["warnings"]:
                msg = re.sub(r"\s+", " ", str(msg))
                lines.append(f"- {r['problem']} / {r['solver']}: {msg}")
    return "\n".join(lines) + "\n"


def format_options(options):
    """``{"a": 1, "b": "x"}`` -> ``"a=1, b=x"`` (for tables and printed results)."""
    return ", ".join(f"{k}={v}" for k, v in (options or {}).items())


def write_csv(rows, path):
    """Write the table as CSV (the :data:`COLUMNS` plus stage, reference, tolerance, message,
    the warnings shown during each solve and the problem's recommended options applied).

    Parameters
    ----------
    rows : list of dict
    path : str or os.PathLike
        Written atomically.
    """
    keys = [k for k, _ in COLUMNS] + ["better", "stage", "reference", "reference_tolerance",
                                      "build_seconds", "native_status", "message", "warnings",
                                      "recommended_options"]

    def cell(v):
        if v is None:
            return ""
        if isinstance(v, dict):
            return format_options(v)
        return "; ".join(map(str, v)) if isinstance(v, list) else v

    with atomic_open(path, "w") as fh:
        w = csv.writer(fh)
        w.writerow(keys)
        for r in rows:
            w.writerow([cell(r.get(k)) for k in keys])


def plot_histories(rows, out_dir, batch=None):
    """One PNG per problem: objective against seconds, one line per solver.

    matplotlib (Agg) is imported here only. A problem whose objectives are all
    positive gets a logarithmic y axis; seconds are on a logarithmic axis. On
    a problem without constraints each line is the best objective so far (all
    iterates are feasible); with constraints it is the objective of every
    iterate, feasible or not, and the y range is set by the first and last
    points and the reference, so infeasible excursions may leave the plot.
    IPOPT's times are its solve time spread evenly over its iterations.

    Parameters
    ----------
    rows : list of dict
    out_dir : str or os.PathLike
    batch : hsis_nlp.output.Batch, optional
        Write through this batch of an OutputDir (all outputs appear together).

    Returns
    -------
    list of pathlib.Path
        The PNG files written.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out_dir = Path(out_dir)
    written = []
    by_problem = {}
    for r in rows:
        by_problem.setdefault(r["problem"], []).append(r)
    for label, rs in by_problem.items():
        fig, ax = plt.subplots(figsize=(7, 4.5), dpi=100)
        lines = []
        for r in rs:
            h = [(t, f) for t, f in (r.get("history") or []) if math.isfinite(f)]
            if not h:
                continue
            t = np.array([p[0] for p in h], dtype=float)
            f = np.array([p[1] for p in h], dtype=float)
            if not r.get("constrained", True):
                # every iterate is feasible: plot the best objective so far
                f = np.minimum.accumulate(f)
            lines.append((r, t, f))
        pos = [t[t > 0].min() for _, t, _ in lines if (t > 0).any()]
        t_floor = 0.5 * min(pos) if pos else 1e-6
        ys = np.concatenate([f for _, _, f in lines]) if lines else np.zeros(0)
        positive = ys.size > 0 and ys.min() > 0
        for r, t, f in lines:
            ax.plot(np.maximum(t, t_floor), f, label=f"{r['solver']} ({r['status']})", lw=1.3)
            ax.plot([max(t[-1], t_floor)], f[-1:], "o", color=ax.lines[-1].get_color(), ms=4)
        ref = next((r.get("reference") for r in rs if r.get("reference") is not None), None)
        if lines:
            # the scale is set by the first and last points (and the reference), so that
            # wild iterates (restoration phases, infeasible trial points) go off the plot
            ends = [f[0] for _, _, f in lines] + [f[-1] for _, _, f in lines]
            if ref is not None:
                ends.append(ref)
            lo, hi = min(ends), max(ends)
            if positive and lo > 0:
                ax.set_ylim(lo / 1.5, hi * 1.5)
            elif hi > lo:
                pad = 0.08 * (hi - lo)
                ax.set_ylim(lo - pad, hi + pad)
        if ref is not None and (not positive or ref > 0):
            ax.axhline(ref, color="k", ls=":", lw=1, label="reference")
        ax.set_xscale("log")
        if positive:
            ax.set_yscale("log")
        ax.set_xlabel("seconds")
        ax.set_ylabel("objective")
        ax.set_title(label)
        ax.grid(True, which="both", alpha=0.3)
        if ax.lines:
            ax.legend(fontsize=8)
        fig.tight_layout()
        path = out_dir / f"{_file_name(label)}.png"
        if batch is not None:
            fig.savefig(batch.path(path.name), format="png")
        else:
            with atomic_open(path, "wb") as fh:
                fig.savefig(fh, format="png")
        plt.close(fig)
        written.append(path)
    return written


def _file_name(label):
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", str(label)).strip("_") or "problem"


def output_names(labels, plots=True):
    """The files :func:`write_outputs` writes for problems of these labels (to check first)."""
    names = ["table.md", "table.csv", "results.json"]
    if plots:
        names += [f"{_file_name(label)}.png" for label in dict.fromkeys(labels)]
    return names


def write_outputs(rows, out_dir, command=None, plots=True, inputs=()):
    """Write ``table.md``, ``table.csv``, ``results.json`` and the PNGs into ``out_dir``.

    Through :class:`hsis_nlp.output.OutputDir`: the files appear together,
    and a file there that hsis did not write is never replaced.

    Parameters
    ----------
    rows : list of dict
    out_dir : str or os.PathLike
    command : str, optional
        The command that made the table (written at the top of table.md).
    plots : bool
    inputs : sequence of path, optional
        The problem files (never written over; their folder is not an output folder).

    Returns
    -------
    dict of str to pathlib.Path or list
        ``markdown``, ``csv``, ``json`` and ``plots``.
    """
    from .output import OutputDir

    out = OutputDir(out_dir, "compare --out", inputs=inputs)
    out.check(output_names([r["problem"] for r in rows], plots))
    text = markdown_table(rows)
    if command:
        text = f"Made by `{command}`\n\n" + text
    with out.batch() as b:
        b.write_text("table.md", text)
        write_csv(rows, b.path("table.csv"))
        b.write_text("results.json",
                     json.dumps([_json_row(r) for r in rows], indent=1, allow_nan=True) + "\n")
        pngs = plot_histories(rows, out.path, batch=b) if plots else []
    return {"markdown": out.path / "table.md", "csv": out.path / "table.csv",
            "json": out.path / "results.json", "plots": pngs}


def _json_row(r):
    from .jsonable import jsonable

    out = jsonable({k: v for k, v in r.items() if k != "history"})
    out["history_points"] = len(r.get("history") or [])
    return out
