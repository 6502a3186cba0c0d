#!/usr/bin/env python
"""Benchmark `hsis skin` against Dem Bones and the published HSIS / SSD values.

Run from the repository root::

    python benchmarks/run.py --quick            # cat-poses 10, lion-poses 10
    python benchmarks/run.py                    # every case of issue 5
    python benchmarks/run.py --cases cat-poses:10,15 lion-poses:10
    python benchmarks/run.py --methods hsis --cases horse-gallop:10
    python benchmarks/run.py --repeat 3         # each run three times, interleaved

Every run (one method on one case) is a separate subprocess of this script
(``--worker``), so that its wall time and its peak resident memory
(``ru_maxrss`` of that child, read with ``os.wait4``) are its own. The E_RMS,
max error and weights per vertex of every method come from
:func:`hsis_nlp.evaluate` on the rig that method produced.

Dem Bones (PyPI ``py-dem-bones``, the ``bench`` extra) is run through
``py_dem_bones.solve_skinning`` with its default iteration counts, with at most
4 and at most 8 influences, and with ``OMP_NUM_THREADS=1`` and ``=2``; the
faster thread setting is kept in the table (both are in the CSV). Its
transforms are column-vector 4x4 matrices that map rest positions to each
frame (global, no inverse bind matrix): ``Rig.transforms = M[..., :3, :4]``.
Every Dem Bones run checks that conversion: the RMS vertex distance of our LBS
reconstruction must equal Dem Bones' own ``rmse()`` (relative 1e-6).

With ``--repeat N`` every run is done N times, the methods of a case taking
turns (hsis, Dem Bones, hsis, ...), and the table keeps each method's median
run by wall time (the faster thread setting by its median); the settings
column gives the range of the N times. On a shared machine one run of each
is often not enough to tell two methods apart.

Outputs (rewritten after every run, so an interrupted benchmark leaves a
partial table marked as such): ``OUT/NAME.md``, ``OUT/NAME.csv`` and
``OUT/NAME.json`` (machine, package versions, every run with its per-stage
seconds), NAME = ``benchmark`` or ``benchmark-quick``.
"""

import argparse
import csv
import datetime
import json
import os
import platform
import resource
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent

#: cases of issue 5
FULL_CASES = [
    ("cat-poses", 10), ("cat-poses", 15), ("cat-poses", 20), ("cat-poses", 25),
    ("lion-poses", 10), ("lion-poses", 21),
    ("horse-gallop", 10), ("horse-gallop", 20), ("horse-gallop", 30),
]
QUICK_CASES = [("cat-poses", 10), ("lion-poses", 10)]

#: long and large animations from the project's own generator (hsis_nlp.synthetic,
#: creature shape, a ground-truth affine rig of 20 handles, noise 1e-4 of the diagonal):
#: name -> make_animation arguments. Use as cases, e.g. ``--cases gen-10k-400:20``.
GENERATED = {
    "gen-10k-400": {"resolution": 62, "n_poses": 400, "n_handles": 20, "noise": 1e-4,
                    "seed": 1},  # 10,069 vertices x 400 poses
    "gen-40k-50": {"resolution": 124, "n_poses": 50, "n_handles": 20, "noise": 1e-4,
                   "seed": 1},  # 40,892 vertices x 50 poses
}
GENERATED_CASES = [("gen-10k-400", 20), ("gen-40k-50", 20)]
#: the full benchmark runs the cases that the targets name first, so that a
#: partial run still checks them; the table keeps the FULL_CASES order
RUN_ORDER = [
    ("cat-poses", 10), ("lion-poses", 10), ("horse-gallop", 10), ("horse-gallop", 30),
    ("cat-poses", 15), ("cat-poses", 20), ("cat-poses", 25), ("lion-poses", 21),
    ("horse-gallop", 20),
]

#: method name -> settings shown in the table
METHODS = {
    "hsis": "dense, affine, defaults",
    "dembones-4": "nnz=4, default iterations",
    "dembones-8": "nnz=8, default iterations",
    "hsis-k4-affine": "K=4 influences, affine (--max-influences 4)",
    "hsis-k4-rigid": "K=4 influences, rigid (--max-influences 4 --rigid)",
}
#: skin() options of each hsis method
HSIS_METHODS = {
    "hsis": {},
    "hsis-k4-affine": {"max_influences": 4},
    "hsis-k4-rigid": {"max_influences": 4, "rigid": True},
}
#: issue 12 targets: case -> (K=4 affine E_RMS, K=4 rigid E_RMS)
SHIP_TARGETS = {
    ("cat-poses", 10): (5.3, 7.5), ("cat-poses", 20): (2.55, 3.8),
    ("lion-poses", 10): (5.3, 7.6), ("horse-gallop", 10): (5.1, 6.8),
}
#: issue 12: hsis-k4-rigid at most Dem Bones' (4 influences) time on these cases
SHIP_TIME_CASES = [("cat-poses", 10), ("lion-poses", 10)]


def _is_hsis(method):
    return method in HSIS_METHODS

#: issue 5 targets
ERMS_RATIO_TARGET = 0.6
TIME_TARGET_CASES = [("cat-poses", 10), ("lion-poses", 10)]
HORSE10_SECONDS = 40.0
HORSE30_MIB = 2048.0

#: a second Dem Bones thread setting still running when the first one's whole
#: process time (times this factor, plus a few seconds) has passed is stopped:
#: it cannot be the faster one
THREAD_RACE_FACTOR = 1.0
THREAD_RACE_SLACK = 5.0


def log(msg):
    print(f"[bench {time.strftime('%H:%M:%S')}] {msg}", file=sys.stderr, flush=True)


# --------------------------------------------------------------------------
# worker: one method on one case, in this process
# --------------------------------------------------------------------------

def _maxrss_mib():
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def _run_hsis(rest, poses, faces, H, out, **options):
    from hsis_nlp import skin

    def progress(stage, message):
        print(f"    [hsis {stage}] {message}", file=sys.stderr, flush=True)

    t = time.perf_counter()
    rig, report = skin(rest, faces, poses, handles=H, progress=progress, **options)
    out["method_seconds"] = time.perf_counter() - t
    out["stages"] = {
        name: {k: v for k, v in st.items() if isinstance(v, (int, float, str, bool)) or v is None}
        for name, st in report["stages"].items()
    }
    out["report_seconds"] = report.get("seconds")
    out["report_e_rms"] = report.get("e_rms")
    out["warnings"] = report.get("warnings", [])
    out["bones"] = rig.weights.shape[1]
    return rig


def _run_dembones(rest, poses, faces, H, nnz, out):
    import numpy as np
    from py_dem_bones import solve_skinning
    from py_dem_bones._py_dem_bones import DemBones

    from hsis_nlp import Rig, lbs

    solver = DemBones()
    out["dembones_defaults"] = {
        k: getattr(solver, k)
        for k in ("nIters", "nInitIters", "nTransIters", "nWeightsIters", "weightsSmooth",
                  "weightsSmoothStep", "transAffine", "transAffineNorm")
    }
    face_list = [list(map(int, f)) for f in faces]
    t = time.perf_counter()
    res = solve_skinning(rest, poses, H, faces=face_list, max_influences=nnz,
                         iterations=solver.nIters, solver=solver)
    out["method_seconds"] = time.perf_counter() - t
    W = np.asarray(res.weights)  # (B, N)
    M = np.asarray(res.transforms)  # (P, B, 4, 4), column-vector, rest -> frame
    B = W.shape[0]
    out["bones"] = int(B)
    out["dembones_iterations"] = int(solver.iter)
    out["dembones_nnz"] = int(solver.nnz)
    rig = Rig(W.T, M[..., :3, :4], metadata={"method": "dembones", "nnz": nnz})
    # the conversion check: our reconstruction against Dem Bones' own error
    rec = lbs(rest, rig.weights, rig.transforms)
    ours = float(np.sqrt((np.sum((rec - poses) ** 2, axis=-1)).mean()))
    theirs = float(solver.rmse())
    out["dembones_rmse"] = theirs
    out["lbs_rmse"] = ours
    last_row_ok = bool(np.allclose(M[..., 3, :], [0.0, 0.0, 0.0, 1.0]))
    rel = abs(ours - theirs) / max(theirs, 1e-300)
    problems = []
    if not last_row_ok:
        problems.append("last row not [0 0 0 1]")
    if rel > 1e-6:
        problems.append(f"LBS rmse {ours:.3g} != Dem Bones rmse {theirs:.3g}")
    if B < H:
        problems.append(f"FAILED: returned {B} of {H} bones")
    out["check"] = "; ".join(problems) if problems else "ok"
    return rig


def _library_revision():
    """Git revision of the library as this run imports it (others may commit meanwhile)."""
    try:
        rev = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=REPO,
                             capture_output=True, text=True, timeout=10).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "hsis_nlp"], cwd=REPO,
                               capture_output=True, text=True, timeout=10).stdout.strip()
        return rev + ("+uncommitted" if dirty else "")
    except (OSError, subprocess.SubprocessError):
        return None


def worker(spec_path, result_path):
    spec = json.loads(Path(spec_path).read_text())
    out = {"ok": False, "library": _library_revision()}
    try:
        from hsis_nlp import evaluate, load_animation
        from hsis_nlp.data import dataset_paths

        t = time.perf_counter()
        if spec["dataset"] in GENERATED:
            from hsis_nlp.synthetic import make_animation

            anim = make_animation(**GENERATED[spec["dataset"]])
            rest, faces, poses = anim.rest, anim.faces, anim.poses
            del anim
        else:
            rest, faces, poses = load_animation(*dataset_paths(spec["dataset"]))
        out["load_seconds"] = time.perf_counter() - t
        out["n_vertices"], out["n_poses"] = int(rest.shape[0]), int(poses.shape[0])
        out["rss_before_method_mib"] = _maxrss_mib()
        H = int(spec["handles"])
        if _is_hsis(spec["method"]):
            opts = dict(HSIS_METHODS[spec["method"]])
            if "flat_solver" in spec:  # benchmarks/flat.py
                opts.update(flat_solver=spec["flat_solver"], flat_options=spec.get("flat_options"))
            rig = _run_hsis(rest, poses, faces, H, out, **opts)
        else:
            rig = _run_dembones(rest, poses, faces, H, int(spec["nnz"]), out)
        out["rss_after_method_mib"] = _maxrss_mib()
        ev = evaluate(rest, poses, rig)
        out["e_rms"] = ev["e_rms"]
        out["max_distance"] = ev["max_distance"]
        out["weights_per_vertex"] = ev["weights_per_vertex"]
        if _is_hsis(spec["method"]):
            # the pipeline's own E_RMS must agree with the evaluator's
            same = abs(out["report_e_rms"] - ev["e_rms"]) <= 1e-6 * max(1.0, ev["e_rms"])
            out["check"] = "ok" if same else f"report E_RMS {out['report_e_rms']:.4f} != evaluator"
            if out.get("warnings"):
                out["check"] += f"; {len(out['warnings'])} warning(s)"
        out["ok"] = True
    except Exception as exc:  # reported in the table, not raised
        import traceback

        traceback.print_exc()
        out["error"] = f"{type(exc).__name__}: {exc}"
    Path(result_path).write_text(json.dumps(out))


# --------------------------------------------------------------------------
# parent: subprocesses, measurement, table
# --------------------------------------------------------------------------

def run_child(spec, env_extra, timeout=None):
    """Run one worker; return its result dict with wall seconds and peak RSS."""
    with tempfile.TemporaryDirectory(prefix="hsis-bench-") as tmp:
        spec_path, result_path = Path(tmp) / "spec.json", Path(tmp) / "result.json"
        spec_path.write_text(json.dumps(spec))
        env = dict(os.environ)
        env.update(env_extra)
        library = _library_revision()  # kept for runs stopped before they report
        t0 = time.perf_counter()
        proc = subprocess.Popen(
            [sys.executable, str(Path(__file__).resolve()), "--worker", str(spec_path),
             "--result", str(result_path)],
            env=env, cwd=str(REPO), start_new_session=True,
        )
        timed_out = False
        while True:
            pid, status, ru = os.wait4(proc.pid, os.WNOHANG)
            if pid == proc.pid:
                break
            if timeout is not None and time.perf_counter() - t0 > timeout and not timed_out:
                timed_out = True
                os.killpg(proc.pid, signal.SIGKILL)
                pid, status, ru = os.wait4(proc.pid, 0)
                break
            time.sleep(0.1)
        proc.returncode = os.waitstatus_to_exitcode(status)
        wall = time.perf_counter() - t0
        try:
            res = json.loads(result_path.read_text())
        except (OSError, ValueError):
            res = {"ok": False}
        if timed_out:
            res["ok"] = False
            res["error"] = f"stopped after {timeout:.0f} s"
            res["timed_out"] = True
        elif not res.get("ok") and "error" not in res:
            res["error"] = f"worker exited with code {proc.returncode}"
        res.setdefault("library", library)
        res["process_seconds"] = wall
        res["peak_mib"] = ru.ru_maxrss / 1024.0
        res["env"] = env_extra
        return res


def plan(cases, methods, threads, repeat=1):
    """The runs in the order they are done: per case, ``repeat`` rounds of every method."""
    runs = []
    for dataset, H in cases:
        for k in range(1, repeat + 1):
            for m in methods:
                if _is_hsis(m):
                    runs.append({"dataset": dataset, "handles": H, "method": m, "repeat": k})
                else:
                    nnz = int(m.split("-")[1])
                    for th in threads:
                        runs.append({"dataset": dataset, "handles": H, "method": m, "nnz": nnz,
                                     "omp_threads": th, "repeat": k})
    return runs


def run_key(r):
    """What tells two runs apart (a run of an older JSON without ``repeat`` is the first)."""
    return (r["dataset"], r["handles"], r["method"], r.get("omp_threads"), r.get("repeat", 1))


def _median_run(group):
    """The run of median wall time (the lower middle of an even count: a run that
    happened). A run that was stopped or failed counts as slower than any that finished,
    so a median that falls on one is not a time (the run returned is not ``ok``)."""
    ranked = sorted(group, key=lambda g: (not g.get("ok"), g.get("method_seconds") or 0.0))
    return ranked[(len(ranked) - 1) // 2]


def _spread(group):
    """``"median of N (a-b s)"`` for repeated runs, with how many did not finish; "" for
    one run."""
    if len(group) < 2:
        return ""
    secs = sorted(g["method_seconds"] for g in group if g.get("ok"))
    text = f"median of {len(group)}" + (f" ({secs[0]:.1f}-{secs[-1]:.1f} s)" if secs else "")
    if len(secs) < len(group):
        text += f", {len(group) - len(secs)} not finished"
    return text


def _by_threads(group):
    """The runs of one case and method by their Dem Bones thread setting (None for hsis)."""
    out = {}
    for g in group:
        out.setdefault(g.get("omp_threads"), []).append(g)
    return out


def kept_runs(runs_done):
    """The runs the table shows: hsis's median run of each case and method, and Dem Bones'
    median run at its faster thread setting (by that median)."""
    keyed = {}
    for r in runs_done:
        keyed.setdefault((r["dataset"], r["handles"], r["method"]), []).append(r)
    kept = {}
    for k, group in keyed.items():
        medians = [_median_run(g) for g in _by_threads(group).values()]
        ok = [m for m in medians if m.get("ok")]
        kept[k] = min(ok, key=lambda g: g["method_seconds"]) if ok else medians[0]
    return kept


def references():
    from hsis_nlp.data import data_dir

    ref = json.loads((data_dir() / "reference" / "references.json").read_text())
    return {(c["dataset"], c["handles"]): c for c in ref["cases"]}


def machine_info():
    info = {
        "date": datetime.datetime.now().astimezone().isoformat(timespec="seconds"),
        "nproc": os.cpu_count(),
        "affinity": len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else None,
        "platform": platform.platform(),
        "python": platform.python_version(),
    }
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                info["cpu"] = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemTotal"):
                info["memory_gib"] = round(int(line.split()[1]) / 1024 ** 2, 1)
    except OSError:
        pass
    info["loadavg_start"] = list(os.getloadavg())
    versions = {}
    from importlib import metadata

    for pkg in ("hsis_nlp", "numpy", "scipy", "casadi", "pymeshlab", "nlopt", "py-dem-bones"):
        try:
            versions[pkg] = metadata.version(pkg)
        except metadata.PackageNotFoundError:
            versions[pkg] = None
    try:
        import py_dem_bones

        versions["dem-bones (native)"] = getattr(py_dem_bones, "__dem_bones_version__", None)
    except ImportError:
        pass
    info["versions"] = versions
    try:
        rev = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=REPO,
                             capture_output=True, text=True).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "hsis_nlp"], cwd=REPO,
                               capture_output=True, text=True).stdout.strip()
        info["git"] = rev + (" (hsis_nlp/ has uncommitted changes)" if dirty else "")
    except OSError:
        pass
    return info


def _f(x, fmt="{:.2f}"):
    return "" if x is None else fmt.format(x)


def summarise(runs_done, refs, kept=None):
    """Table rows: per case and method the run :func:`kept_runs` keeps (hsis's median run,
    Dem Bones' median run at its faster thread setting), the others noted in ``settings``."""
    rows = []
    keyed = {}
    for r in runs_done:
        keyed.setdefault((r["dataset"], r["handles"], r["method"]), []).append(r)
    order = []
    for r in runs_done:
        k = (r["dataset"], r["handles"], r["method"])
        if k not in order:
            order.append(k)
    rank = {c: i for i, c in enumerate(FULL_CASES)}
    kept = kept_runs(runs_done) if kept is None else kept
    methods = list(METHODS)
    order.sort(key=lambda k: (rank.get((k[0], k[1]), len(rank)), k[0], k[1], methods.index(k[2])))
    for k in order:
        group = keyed[k]
        dataset, H, method = k
        best = kept[k]
        if _is_hsis(method):
            settings = METHODS[method]
            spread = _spread(group)
            if spread:
                settings += f"; {spread}"
        else:
            others, kept_spread = [], ""
            for th, runs in _by_threads(group).items():
                g = _median_run(runs)
                spread = _spread(runs)
                if th == best["omp_threads"]:
                    kept_spread = spread
                    continue
                if g.get("ok"):
                    text = f"{th} thr {g['method_seconds']:.1f} s"
                elif g.get("timed_out"):
                    text = f"{th} thr stopped at {g['process_seconds']:.0f} s"
                else:
                    text = f"{th} thr failed"
                others.append(text + (f", {spread}" if spread else ""))
            settings = f"{METHODS[method]}, OMP {best.get('omp_threads')} thr"
            if kept_spread:
                settings += f", {kept_spread}"
            if others:
                settings += " (" + "; ".join(others) + ")"
        ref = refs.get((dataset, H), {})
        row = {
            "case": f"{dataset} {H}", "dataset": dataset, "H": H, "method": method,
            "settings": settings,
            "seconds": best.get("method_seconds"),
            "process_seconds": best.get("process_seconds"),
            "peak_mib": best.get("peak_mib"),
            "e_rms": best.get("e_rms"),
            "max_error": best.get("max_distance"),
            "weights_per_vertex": best.get("weights_per_vertex"),
            "bones": best.get("bones"),
            "check": best.get("check") if best.get("ok") else best.get("error"),
            "hsis_published": ref.get("hsis"),
            "ssd_affine": ref.get("ssd_affine"),
            "ssdr": ref.get("ssdr"),
            "ok": bool(best.get("ok")),
        }
        pub = ref.get("hsis") if ref.get("hsis") is not None else ref.get("ssd_affine")
        row["published_basis"] = "HSIS" if ref.get("hsis") is not None else ("SSD affine" if pub else None)
        row["e_rms_over_published"] = (row["e_rms"] / pub) if (pub and row["e_rms"] is not None) else None
        rows.append(row)
    # hsis_time / dembones_time at the same case (Dem Bones 4 influences, faster threads)
    by = {(r["dataset"], r["H"], r["method"]): r for r in rows}
    for r in rows:
        if _is_hsis(r["method"]):
            db = by.get((r["dataset"], r["H"], "dembones-4"))
            if db and db["ok"] and r["ok"] and db["seconds"]:
                r["time_over_dembones4"] = r["seconds"] / db["seconds"]
    return rows


def check_targets(rows):
    by = {(r["dataset"], r["H"], r["method"]): r for r in rows}
    lines = []
    for r in rows:
        if r["method"] != "hsis":
            continue
        if r["e_rms_over_published"] is None:
            if not r["ok"]:
                lines.append((f"E_RMS {r['case']} <= {ERMS_RATIO_TARGET} x published", None,
                              f"no result ({r['check']})"))
            continue
        met = r["e_rms_over_published"] <= ERMS_RATIO_TARGET
        lines.append((f"E_RMS {r['case']} <= {ERMS_RATIO_TARGET} x {r['published_basis']}",
                      met, f"{r['e_rms']:.3f} / {r['hsis_published'] or r['ssd_affine']:.4f}"
                           f" = {r['e_rms_over_published']:.2f}"))
    for ds, H in TIME_TARGET_CASES:
        h, d = by.get((ds, H, "hsis")), by.get((ds, H, "dembones-4"))
        if h and d and h["ok"] and d["ok"]:
            lines.append((f"time {ds} {H}: hsis <= Dem Bones (4 infl.)", h["seconds"] <= d["seconds"],
                          f"{h['seconds']:.1f} s vs {d['seconds']:.1f} s (ratio {h['seconds'] / d['seconds']:.1f})"))
    for (ds, H), (t_aff, t_rig) in SHIP_TARGETS.items():
        for method, target in (("hsis-k4-affine", t_aff), ("hsis-k4-rigid", t_rig)):
            r = by.get((ds, H, method))
            if r is None:
                continue
            what = f"E_RMS {ds} {H} {method} <= {target} (issue 12)"
            if r["ok"]:
                lines.append((what, r["e_rms"] <= target, f"{r['e_rms']:.3f}"))
            else:
                lines.append((what, None, f"no result ({r['check']})"))
    for ds, H in SHIP_TIME_CASES:
        h, d = by.get((ds, H, "hsis-k4-rigid")), by.get((ds, H, "dembones-4"))
        if h and d and h["ok"] and d["ok"]:
            lines.append((f"time {ds} {H}: hsis-k4-rigid <= Dem Bones (4 infl.) (issue 12)",
                          h["seconds"] <= d["seconds"],
                          f"{h['seconds']:.1f} s vs {d['seconds']:.1f} s "
                          f"(ratio {h['seconds'] / d['seconds']:.2f})"))
    h = by.get(("horse-gallop", 10, "hsis"))
    if h and h["ok"]:
        lines.append((f"time horse-gallop 10 < {HORSE10_SECONDS:.0f} s", h["seconds"] < HORSE10_SECONDS,
                      f"{h['seconds']:.1f} s"))
    elif h:
        lines.append((f"time horse-gallop 10 < {HORSE10_SECONDS:.0f} s", False, f"no result ({h['check']})"))
    h = by.get(("horse-gallop", 30, "hsis"))
    if h and h["peak_mib"] is not None:
        if h["ok"]:
            lines.append(("peak memory horse-gallop 30 <= 2 GiB", h["peak_mib"] <= HORSE30_MIB,
                          f"{h['peak_mib']:.0f} MiB"))
        else:
            lines.append(("peak memory horse-gallop 30 <= 2 GiB",
                          False if h["peak_mib"] > HORSE30_MIB else None,
                          f"{h['peak_mib']:.0f} MiB until the run stopped after "
                          f"{h['process_seconds']:.0f} s without a rig ({h['check']})"))
    return lines


COLUMNS = [
    ("case", "case", None), ("method", "method", None), ("settings", "settings", None),
    ("seconds", "s (wall)", "{:.1f}"), ("process_seconds", "process s", "{:.1f}"),
    ("peak_mib", "peak MiB", "{:.0f}"), ("e_rms", "E_RMS", "{:.3f}"),
    ("max_error", "max err", "{:.2f}"), ("weights_per_vertex", "w/vtx", "{}"),
    ("bones", "bones", "{}"),
    ("hsis_published", "HSIS pub.", "{:.4f}"), ("ssd_affine", "SSD aff.", "{:.4f}"),
    ("ssdr", "SSDR", "{:.4f}"),
    ("e_rms_over_published", "E_RMS/pub.", "{:.2f}"),
    ("time_over_dembones4", "t/t_DB4", "{:.2f}"), ("check", "check", None),
]


def _verdict(met):
    return "not judged" if met is None else ("met" if met else "MISSED")


def markdown_table(rows):
    head = "| " + " | ".join(c[1] for c in COLUMNS) + " |"
    sep = "|" + "|".join("---" for _ in COLUMNS) + "|"
    out = [head, sep]
    for r in rows:
        cells = []
        for key, _, fmt in COLUMNS:
            v = r.get(key)
            cells.append("" if v is None else (fmt.format(v) if fmt else str(v)))
        out.append("| " + " | ".join(cells) + " |")
    return "\n".join(out)


def stage_table(runs_done, kept=None):
    names = ["per_vertex", "closest_flat", "mves", "weights", "refine", "shippable"]
    out = ["| case | method | total s | " + " | ".join(names) + " | closest_flat status | refine iters |",
           "|---|---|---|" + "---|" * len(names) + "---|---|"]
    kept = {id(r) for r in (kept_runs(runs_done) if kept is None else kept).values()}
    for r in runs_done:
        if not _is_hsis(r["method"]) or not r.get("ok") or id(r) not in kept:
            continue
        st = r.get("stages", {})
        cells = [_f(st.get(n, {}).get("seconds"), "{:.1f}") for n in names]
        cf = st.get("closest_flat", {})
        out.append(f"| {r['dataset']} {r['handles']} | {r['method']} | {r['method_seconds']:.1f} | "
                   + " | ".join(cells)
                   + f" | {cf.get('status', '')} ({cf.get('iterations', '')} it) | "
                   + f"{st.get('refine', {}).get('iterations', '')} |")
    return "\n".join(out)


def write_outputs(out_dir, name, info, planned, runs_done, refs, complete, argv):
    out_dir.mkdir(parents=True, exist_ok=True)
    kept = kept_runs(runs_done)
    rows = summarise(runs_done, refs, kept)
    targets = check_targets(rows)
    info = dict(info)
    info.setdefault("loadavg_end", list(os.getloadavg()))
    status = "complete" if complete else f"PARTIAL: {len(runs_done)} of {len(planned)} runs done"
    md = [f"# Benchmark: hsis skin vs Dem Bones vs published values ({status})", ""]
    md.append(f"Command: `python benchmarks/run.py {' '.join(argv)}`; {info['date']}"
              + (f" ({info['resumed']})" if info.get("resumed") else "")
              + f"; git {info.get('git', '?')}.")
    md.append("")
    md.append(f"Machine: {info.get('cpu', '?')}, nproc {info['nproc']}, {info.get('memory_gib', '?')} GiB; "
              f"load average at start {', '.join(f'{x:.1f}' for x in info['loadavg_start'])}, at end "
              f"{', '.join(f'{x:.1f}' for x in info['loadavg_end'])} (a shared machine: timings are noisy). "
              f"Python {info['python']}; " + ", ".join(f"{k} {v}" for k, v in info["versions"].items()) + ".")
    md.append("")
    repeats = max((r.get("repeat", 1) for r in runs_done), default=1)
    md.append("`s (wall)`: wall time of the method call alone (`skin(...)` or "
              "`py_dem_bones.solve_skinning(...)`)"
              + (f"; with `--repeat {repeats}` every column is of each method's median run, "
                 "the range of the times in `settings`" if repeats > 1 else "")
              + "; `process s`: the whole subprocess "
              "(imports, reading the OBJ files, evaluation); `peak MiB`: peak resident memory "
              "of that subprocess. E_RMS and max err (thousandths of half the rest bounding-box "
              "diagonal) and w/vtx come from `hsis_nlp.evaluate` on each method's rig. "
              "`E_RMS/pub.`: E_RMS over the published HSIS value, or over SSD affine where there is "
              "none (lion). `t/t_DB4`: hsis time over Dem Bones' (4 influences, faster thread "
              "setting). Dem Bones: `check ok` means its 4x4 matrices, read as column-vector "
              "rest-to-frame transforms, reproduce its own rmse; `bones` is how many it returned.")
    md.append("")
    md.append(markdown_table(rows))
    md.append("")
    md.append("## Targets (issues 5 and 12)")
    md.append("")
    for what, met, detail in targets:
        md.append(f"- {_verdict(met)}: {what} — {detail}")
    md.append("")
    md.append("## Where the time goes in `skin` (report['stages'], seconds)")
    md.append("")
    md.append(stage_table(runs_done, kept))
    md.append("")
    libs = {}
    for r in runs_done:
        if _is_hsis(r["method"]):
            cases = libs.setdefault(r.get("library") or "not recorded", [])
            if f"{r['dataset']} {r['handles']}" not in cases:  # once, whatever --repeat
                cases.append(f"{r['dataset']} {r['handles']}")
    md.append("Library revision of the `skin` runs (read by each run when it started; other "
              "engineers commit meanwhile): "
              + "; ".join(f"{lib}: {', '.join(cs)}" for lib, cs in libs.items()) + ".")
    md.append("")
    warn = list(dict.fromkeys((f"{r['dataset']} {r['handles']}", w) for r in runs_done
                              if _is_hsis(r["method"]) for w in r.get("warnings", [])))
    if warn:
        md.append("Warnings of `skin`: " + "; ".join(f"{c}: {w}" for c, w in warn) + ".")
        md.append("")
    if not complete:
        done = {run_key(r) for r in runs_done}
        left = [p for p in planned if run_key(p) not in done]
        md.append("Not run: " + ", ".join(
            f"{p['dataset']} {p['handles']} {p['method']}" + (f" OMP {p['omp_threads']}" if "omp_threads" in p else "")
            + (f" (run {p['repeat']})" if p.get("repeat", 1) > 1 else "")
            for p in left))
        md.append("")
    (out_dir / f"{name}.md").write_text("\n".join(md))
    with open(out_dir / f"{name}.csv", "w", newline="") as fh:
        fields = ["dataset", "handles", "method", "nnz", "omp_threads", "repeat", "ok",
                  "kept_in_table",
                  "method_seconds", "process_seconds", "peak_mib", "rss_before_method_mib",
                  "e_rms", "max_distance", "weights_per_vertex", "bones", "check", "error",
                  "hsis_published", "ssd_affine", "ssdr", "load_seconds", "library"]
        wr = csv.DictWriter(fh, fieldnames=fields, extrasaction="ignore")
        wr.writeheader()
        kept_ids = {id(r) for r in kept.values()}
        for r in runs_done:
            ref = refs.get((r["dataset"], r["handles"]), {})
            d = dict(r)
            d.update({"hsis_published": ref.get("hsis"), "ssd_affine": ref.get("ssd_affine"),
                      "ssdr": ref.get("ssdr")})
            d["kept_in_table"] = id(r) in kept_ids
            wr.writerow(d)
    (out_dir / f"{name}.json").write_text(json.dumps(
        {"status": status, "argv": argv, "machine": info, "runs": runs_done, "table": rows,
         "targets": [{"target": t, "met": m, "detail": d} for t, m, d in targets]}, indent=1))
    return rows, targets


def parse_cases(items):
    cases = []
    for it in items:
        if ":" in it:
            ds, hs = it.split(":", 1)
            cases += [(ds, int(h)) for h in hs.split(",")]
        else:
            ds, h = it.rsplit("-", 1)
            cases.append((ds, int(h)))
    return cases


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="cat-poses 10 and lion-poses 10 only")
    ap.add_argument("--cases", nargs="+", help="e.g. cat-poses:10,15 lion-poses-10")
    ap.add_argument("--methods", default=",".join(METHODS),
                    help=f"comma list of {', '.join(METHODS)}")
    ap.add_argument("--threads", default="1,2", help="OMP_NUM_THREADS settings for Dem Bones")
    ap.add_argument("--out", default="results", help="output folder (default results/)")
    ap.add_argument("--name", help="output file stem (default benchmark or benchmark-quick)")
    ap.add_argument("--timeout", type=float,
                    help="stop any run after this many seconds (it is reported as stopped, "
                         "with its peak memory so far)")
    ap.add_argument("--repeat", type=int, default=1,
                    help="do every run N times, the methods of a case taking turns; the "
                         "table keeps each median (default 1)")
    ap.add_argument("--resume", action="store_true",
                    help="keep the runs already in OUT/NAME.json and do only the others")
    ap.add_argument("--worker", help=argparse.SUPPRESS)
    ap.add_argument("--result", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.worker:
        worker(args.worker, args.result)
        return 0
    raw_argv = sys.argv[1:] if argv is None else list(argv)
    if args.cases:
        cases = parse_cases(args.cases)
    else:
        cases = QUICK_CASES if args.quick else RUN_ORDER
    methods = [m.strip() for m in args.methods.split(",") if m.strip()]
    for m in methods:
        if m not in METHODS:
            ap.error(f"unknown method {m!r}; expected some of {list(METHODS)}")
    threads = [int(t) for t in args.threads.split(",")]
    if args.repeat < 1:
        ap.error(f"--repeat must be at least 1, got {args.repeat}")
    name = args.name or ("benchmark-quick" if args.quick and not args.cases else "benchmark")
    out_dir = Path(args.out)
    if not out_dir.is_absolute():
        out_dir = Path.cwd() / out_dir
    refs = references()
    info = machine_info()
    planned = plan(cases, methods, threads, args.repeat)
    old = None
    if args.resume and (out_dir / f"{name}.json").exists():
        old = json.loads((out_dir / f"{name}.json").read_text())
        wanted = {run_key(p) for p in planned}
        dropped = [r for r in old["runs"] if run_key(r) not in wanted]
        if dropped:  # rewriting the file would lose them: refuse before any run
            r = dropped[0]
            omp = f" OMP {r['omp_threads']}" if r.get("omp_threads") is not None else ""
            then = f" ({' '.join(old['argv'])})" if old.get("argv") else ""
            ap.error(f"--resume: {out_dir / name}.json holds {len(dropped)} runs that this "
                     f"command does not plan (e.g. {r['dataset']} H={r['handles']} "
                     f"{r['method']}{omp}, run {r.get('repeat', 1)}); resuming would drop "
                     f"them. Give at least the --cases, --methods, --threads and --repeat "
                     f"of the command that wrote it{then}, or another --name or --out")
    if any(_is_hsis(m) for m in methods):
        # built once per install: not a cost of the runs timed below
        from hsis_nlp.stages import kernels

        log("C kernels " + ("ready" if kernels.available() is not None
                            else "not built: numpy in their place"))
    log(f"{len(planned)} runs planned; writing {out_dir / name}.{{md,csv,json}} after each")
    done = []
    first_time = {}

    if old is not None:
        done = list(old["runs"])  # every one planned (checked above)
        now = info["date"]
        info = dict(old["machine"])
        if len({run_key(r) for r in done}) < len(planned):
            info["resumed"] = (info.get("resumed", "") + f"; resumed {now}").lstrip("; ")
            info.pop("loadavg_end", None)
        # the file's runs are all in this plan: this command (without --resume) is its own
        raw_argv = [a for a in raw_argv if a != "--resume"]
        for r in done:
            if not _is_hsis(r["method"]) and r.get("ok"):
                first_time.setdefault((r["dataset"], r["handles"], r["method"], r.get("repeat", 1)),
                                      r["process_seconds"])
        log(f"resuming: {len(done)} runs kept from {out_dir / name}.json")
    have = {run_key(r) for r in done}
    t_all = time.perf_counter()
    for i, spec in enumerate(planned, 1):
        if run_key(spec) in have:
            continue
        env = {}
        timeout = args.timeout
        label = f"{spec['dataset']} H={spec['handles']} {spec['method']}"
        if args.repeat > 1:
            label += f" (run {spec['repeat']} of {args.repeat})"
        if not _is_hsis(spec["method"]):
            env["OMP_NUM_THREADS"] = str(spec["omp_threads"])
            label += f" OMP_NUM_THREADS={spec['omp_threads']}"
            # raced against the first thread setting's run of the same round
            key = (spec["dataset"], spec["handles"], spec["method"], spec["repeat"])
            if key in first_time:
                race = THREAD_RACE_FACTOR * first_time[key] + THREAD_RACE_SLACK
                timeout = race if timeout is None else min(timeout, race)
        log(f"[{i}/{len(planned)}] start {label}" + (f" (stopped after {timeout:.0f} s)" if timeout else ""))
        res = run_child(spec, env, timeout)
        res.update(spec)
        if not _is_hsis(spec["method"]) and res.get("ok"):
            key = (spec["dataset"], spec["handles"], spec["method"], spec["repeat"])
            first_time.setdefault(key, res["process_seconds"])
        done.append(res)
        if res.get("ok"):
            log(f"[{i}/{len(planned)}] end   {label}: {res['method_seconds']:.1f} s "
                f"(process {res['process_seconds']:.1f} s), {res['peak_mib']:.0f} MiB, "
                f"E_RMS {res['e_rms']:.3f}, bones {res.get('bones')}, check {res.get('check')}")
        elif res.get("timed_out"):
            log(f"[{i}/{len(planned)}] end   {label}: {res.get('error')} "
                f"(peak so far {res['peak_mib']:.0f} MiB)")
        else:
            log(f"[{i}/{len(planned)}] end   {label}: FAILED {res.get('error')} "
                f"({res['process_seconds']:.1f} s)")
        write_outputs(out_dir, name, info, planned, done, refs,
                      len({run_key(r) for r in done}) == len(planned), raw_argv)
    rows, targets = write_outputs(out_dir, name, info, planned, done, refs,
                                  len({run_key(r) for r in done}) == len(planned), raw_argv)
    log(f"all {len(planned)} runs in {time.perf_counter() - t_all:.0f} s")
    print(markdown_table(rows))
    print()
    for what, met, detail in targets:
        print(f"{_verdict(met)} {what}: {detail}")
    print(f"\nwritten: {out_dir / name}.md, .csv, .json")
    return 0


if __name__ == "__main__":
    sys.exit(main())
