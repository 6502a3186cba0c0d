"""The ``hsis`` command line: thin wrappers around the library.

Each sub-command is one :class:`Command` in :data:`COMMANDS`: a function that
adds its arguments to an ``argparse`` sub-parser and a function that runs it
and returns the exit code. To add one::

    def _foo_arguments(parser):
        parser.add_argument("input")

    @register("foo", "one-line help", _foo_arguments)
    def _foo(args):
        ...
        return 0

Library modules never import this one. Every :class:`~hsis_nlp.errors.HsisError`
is reported as ``hsis: error: <message>`` on stderr with exit code 2 (the
code argparse uses for usage errors), without a traceback.
"""

import argparse
import contextlib
import errno
import json
import os
import sys
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

from . import __version__
from .errors import HsisError


@dataclass(frozen=True)
class Command:
    """One sub-command of ``hsis``.

    Parameters
    ----------
    name : str
        What the user types after ``hsis``.
    help : str
        One line for ``hsis --help``.
    add_arguments : callable
        ``add_arguments(parser)`` adds the sub-command's arguments.
    run : callable
        ``run(args) -> int`` does the work and returns the exit code.
    """

    name: str
    help: str
    add_arguments: Callable[[argparse.ArgumentParser], None]
    run: Callable[[argparse.Namespace], int]


#: the sub-commands, by name, in the order ``hsis --help`` lists them
COMMANDS = {}


def register(name, help, add_arguments):
    """Decorator registering ``run(args) -> int`` as the sub-command ``name``."""

    def deco(run):
        if name in COMMANDS:
            raise RuntimeError(f"hsis sub-command {name!r} registered twice")
        COMMANDS[name] = Command(name, help, add_arguments, run)
        return run

    return deco


def _poses_spec(values):
    """What to hand ``load_animation`` for the POSES arguments.

    One value (a folder or a quoted glob) is passed on as it is; several (a
    glob the shell expanded) as a list of files in the order given.
    """
    return values[0] if len(values) == 1 else list(values)


# ---------------------------------------------------------------------------
# hsis evaluate


def _evaluate_arguments(parser):
    parser.add_argument("rest", metavar="REST", help="rest-pose mesh (OBJ)")
    parser.add_argument(
        "poses",
        metavar="POSES",
        nargs="+",
        help="deformed poses: a folder, a quoted glob ('dir/*.obj') or files; "
        "sorted in natural order (2.obj before 10.obj) unless several files are given",
    )
    parser.add_argument(
        "rig", metavar="RIG", help="rig file: .npz (hsis_nlp) or SSD skin text (.txt)"
    )
    parser.add_argument("--json", action="store_true", help="print the metrics as JSON")


def _fmt(x, spec=".4f"):
    return "n/a" if x is None else format(x, spec)


def _print_report(res, rest, poses, pose_names, rig_path, out):
    w = out.write
    where = poses[0] if len(poses) == 1 else f"{poses[0]} ... {poses[-1]}"
    w(f"rest      {rest}  ({res['n_vertices']} vertices)\n")
    w(f"poses     {where}  ({res['n_poses']} poses)\n")
    w(
        f"rig       {rig_path}  ({res['n_handles']} handles, "
        f"{res['weights_per_vertex']} weights per vertex)\n\n"
    )
    w(f"E_RMS              {_fmt(res['e_rms'])}\n")
    w(
        f"max distance       {_fmt(res['max_distance'])}   (pose {res['max_distance_pose']}, "
        f"vertex {res['max_distance_vertex']})\n"
    )
    w(f"KG distortion (%)  {_fmt(res['kg_distortion'])}\n")
    w(f"compression ratio  {_fmt(res['compression_ratio'], '.2f')}\n")
    w("(E_RMS and distances in thousandths of half the rest bounding-box diagonal)\n\n")
    width = max([4] + [len(n) for n in pose_names])
    w(f"{'pose':>4}  {'file':<{width}}  {'E_RMS':>10}  {'max dist':>10}\n")
    for p, (e, m) in enumerate(zip(res["per_pose"], res["per_pose_max_distance"])):
        w(f"{p:>4}  {pose_names[p]:<{width}}  {e:>10.4f}  {m:>10.4f}\n")


def _pose_names(anim, n_poses):
    paths = getattr(anim, "pose_paths", None)
    if paths is None or len(paths) != n_poses:
        return [str(p) for p in range(n_poses)], None
    return [Path(p).name for p in paths], [str(p) for p in paths]


@register(
    "evaluate",
    "E_RMS, max distance, KG distortion of a rig on an animation",
    _evaluate_arguments,
)
def _evaluate(args):
    from .mesh import load_animation
    from .metrics import evaluate
    from .rig import load_rig

    rig = load_rig(args.rig)
    anim = load_animation(args.rest, _poses_spec(args.poses))
    rest, _faces, poses = anim
    res = evaluate(rest, poses, rig)
    names, paths = _pose_names(anim, res["n_poses"])
    if args.json:
        res = dict(res)
        res["inputs"] = {
            "rest": str(args.rest),
            "poses": paths if paths is not None else list(args.poses),
            "rig": str(args.rig),
        }
        json.dump(res, sys.stdout, indent=2, allow_nan=False)
        sys.stdout.write("\n")
    else:
        _print_report(res, args.rest, args.poses, names, args.rig, sys.stdout)
    return 0


# ---------------------------------------------------------------------------
# hsis skin, hsis demo (the pipeline; see hsis_nlp.pipeline)


def _handles_arg(text):
    if text.strip().lower() == "auto":
        return "auto"
    try:
        return int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer or 'auto', got {text!r}") from None


def _check_handles_args(args):
    """-H auto needs --target-erms, and --target-erms needs -H auto (before any work)."""
    if args.handles == "auto" and args.target_erms is None:
        raise HsisError("-H auto: give the E_RMS to reach with --target-erms E (e.g. 1.0)")
    if args.handles != "auto" and args.target_erms is not None:
        raise HsisError(f"--target-erms: only with -H auto (got -H {args.handles}); "
                        "use -H auto --target-erms E or leave --target-erms out")
    if args.target_erms is not None and not 0 < args.target_erms < float("inf"):
        raise HsisError(f"--target-erms: expected a finite E_RMS > 0, got {args.target_erms}")


def _skin_options(parser):
    parser.add_argument("-H", "--handles", type=_handles_arg, default=10, metavar="H|auto",
                        help="number of handles (default 10), or auto with --target-erms: the "
                        "smallest H whose closest flat reaches that E_RMS")
    parser.add_argument("--target-erms", type=float, default=None, metavar="E",
                        help="with -H auto: the E_RMS to reach (thousandths of half the rest "
                        "bounding-box diagonal)")
    parser.add_argument("--no-refine", action="store_true",
                        help="skip Stage 5 (the plain HSIS pipeline)")
    parser.add_argument("--flat-solver", default=None,
                        help="back-end of the closest-flat NLP: varpro (quasi-Newton / "
                        "Gauss-Newton on the reduced problem; the default for dense rigs), "
                        "alternating (the default with --max-influences or --rigid), ipopt, "
                        "nlopt:ALGORITHM")
    parser.add_argument("--flat-option", action="append", default=[], metavar="KEY=VALUE",
                        help="option of the flat back-end (repeatable), e.g. max_iter=400")
    parser.add_argument("--outlier-fraction", type=float, default=0.0,
                        help="robust MVES: fraction of flat points discarded before enclosing "
                        "(for noisy captures; default 0 = hard constraints)")
    # defaults None: skin()'s own defaults apply (kept out of here so that
    # `hsis --help` does not import the numerical stack)
    parser.add_argument("--mves-time-limit", type=float, default=None, metavar="SECONDS",
                        help="seconds after which the MVES grows its working set no more and "
                        "encloses the remaining points by enlarging the simplex (default: "
                        "hsis_nlp.pipeline.MVES_TIME_LIMIT, 180)")
    parser.add_argument("--mves-rounds", choices=("barrier", "ipopt"), default="barrier",
                        help="solver of the MVES rounds that grow the working set: barrier "
                        "(default; a structured interior-point method, IPOPT then finishes "
                        "from its point) or ipopt (IPOPT throughout)")
    parser.add_argument("--refine-tol", type=float, default=None,
                        help="Stage 5 stops when one iteration lowers the error by less than "
                        "this fraction (default: hsis_nlp.pipeline.REFINE_TOL, 1e-3)")
    parser.add_argument("--max-influences", type=int, default=None, metavar="K",
                        help="at most K non-zero weights per vertex (4 for glTF and game "
                        "engines), found jointly with the handles; default dense")
    parser.add_argument("--rigid", action="store_true",
                        help="handles that rotate and translate only (det +1, no shear), "
                        "as glTF joints and game engines take them")
    parser.add_argument("--seed", type=int, default=0, help="seed (default 0)")
    parser.add_argument("--no-pictures", action="store_true",
                        help="skip the pictures (regions.png, error.png, per_pose.png)")
    parser.add_argument("-q", "--quiet", action="store_true", help="no progress lines")


def _skin_arguments(parser):
    parser.add_argument("rest", metavar="REST", help="rest-pose mesh (OBJ, PLY, OFF)")
    parser.add_argument("poses", metavar="POSES", nargs="+",
                        help="deformed poses: a folder, a quoted glob or files")
    parser.add_argument("-o", "--out", required=True, metavar="OUT",
                        help="output folder: rig.npz, report.json (and poses/)")
    parser.add_argument("--write-poses", action="store_true",
                        help="also write the reconstructed poses as OBJ files in OUT/poses/, "
                        "named like the pose files given, each a copy of the rest OBJ "
                        "(texture coordinates, materials, skinned normals) with new positions")
    parser.add_argument("--save-problems", metavar="DIR",
                        help="save the stage problems solved as problem files in DIR")
    parser.add_argument("--reference-time", type=float, metavar="SECONDS",
                        help="with --save-problems: give the saved closest-flat problem a "
                        "reference, the objective of one long varpro run (tol 0) of SECONDS "
                        "(takes that long; hsis_nlp.reference)")
    _skin_options(parser)


def _progress(quiet):
    """The progress of a skin run on stderr (None with -q): see hsis_nlp.progress."""
    if quiet:
        return None
    from .progress import Progress

    return Progress(sys.stderr)


def _status_words(solver, status):
    """A solver status as a user reads it: the alternating flat's sweep budget is its schedule."""
    if solver == "alternating" and status == "iteration_limit":
        return "all sweeps of its schedule done"
    return {"success": "converged", "acceptable": "converged (acceptable level)",
            "iteration_limit": "stopped at its iteration limit",
            "time_limit": "stopped at its time limit"}.get(status, status)


def _mves_convergence(m):
    """How the MVES's last solve ended, for the summary ('' for old reports without it)."""
    if not m.get("complete") or "final_solver" not in m:
        return ""
    if "optimality" in m:
        return (f"{m['final_solver']} {_status_words(m['final_solver'], m['status'])} "
                f"(KKT error {m['optimality']:.0e}), ")
    return f"{m['final_solver']} {_status_words(m['final_solver'], m['status'])}, "


def _summary_table(report, out):
    st = report["stages"]
    w = out.write
    w(f"\n{'stage':<14}{'seconds':>9}  result\n")
    w(f"{'per-vertex':<14}{st['per_vertex']['seconds']:>9.2f}  "
      f"{st['per_vertex']['degenerate_vertices']} degenerate rings\n")
    f = st["closest_flat"]
    sched = f["solver"] == "alternating" and f["status"] == "iteration_limit"
    w(f"{'closest flat':<14}{f['seconds']:>9.2f}  {f['solver']}: "
      f"{_status_words(f['solver'], f['status'])}"
      f"{'' if sched else ' (' + str(f['iterations']) + ' iterations)'}, "
      f"flat E_RMS {f['e_rms']:.4f}\n")
    m = st["mves"]
    w(f"{'mves':<14}{m['seconds']:>9.2f}  {m['rounds']} rounds "
      f"({m['barrier_iterations']} barrier + {m['ipopt_iterations']} IPOPT iterations), "
      f"{m['working_set']} points in the working set, "
      f"{'every point enclosed' if m['complete'] else 'NOT every point enclosed'}, "
      f"{_mves_convergence(m)}log volume {m['log_volume']:.4f}\n")
    w(f"{'weights':<14}{st['weights']['seconds']:>9.2f}  {st['weights']['sweeps']} active-set sweeps\n")
    for name in ("refine", "shippable"):
        if name in st:
            w(f"{name:<14}{st[name]['seconds']:>9.2f}  {st[name]['iterations']} iterations\n")
    w(f"\nE_RMS {report['e_rms']:.4f}   max distance {report['max_distance']:.4f}   "
      f"(thousandths of half the rest bounding-box diagonal)\n"
      f"flat E_RMS {report['flat_lower_bound_e_rms']:.4f}   "
      f"compression {report['compression_ratio']:.2f}   total {report['seconds']:.1f} s\n")
    auto = report.get("auto_handles")
    if auto:
        tried = ", ".join(f"H={h}: {e:.4f}" for h, e in auto["flat_e_rms"].items())
        w(f"handles chosen: H={auto['chosen']} for target E_RMS {auto['target_e_rms']:g} "
          f"(flat E_RMS tried: {tried})\n")
    for msg in report.get("warnings", []):
        w(f"\n*** warning: {msg}\n")


def _problem_stems(n_vertices, handles):
    """Stems of the problem files ``--save-problems`` writes (see problem_file.problem_stem)."""
    from .problem_file import problem_stem

    H = int(handles)
    return [problem_stem("closest_flat", f"H={H}"),
            problem_stem("mves", f"N={n_vertices},k={H - 1}"),
            problem_stem("weights", f"N={n_vertices},H={H}")]


def _shippable_problem_stems(args, n_poses, n_vertices):
    """Stems of the problems the K-sparse / rigid stage saves (none when it does not run)."""
    from .problem_file import problem_stem

    K, rigid, H = getattr(args, "max_influences", None), getattr(args, "rigid", False), args.handles
    if K is None and not rigid:
        return []
    K = H if K is None else min(K, H)
    stems = [problem_stem("sparse_weights", f"N={n_vertices},H={H},K={K}")]
    if rigid:
        stems.append(problem_stem("rigid_handles", f"N={n_vertices},P={n_poses},H={H}"))
    return stems


def _check_skin_outputs(args, out_dir, anim):
    """Check every output of a skin run before the work: OutputDir of OUT (and --save-problems)."""
    from .output import OutputDir

    inputs = list(anim.paths) if hasattr(anim, "paths") else []
    out = OutputDir(out_dir, "-o", inputs=inputs)
    out.check(_skin_output_names(args, anim))
    pout = None
    if getattr(args, "save_problems", None):
        pout = OutputDir(args.save_problems, "--save-problems", inputs=inputs)
        stems = _problem_stems(anim.rest.shape[0], args.handles)
        stems += _shippable_problem_stems(args, *anim.poses.shape[:2])
        pout.check([stem + ext for stem in stems for ext in (".json", ".npz")])
    return out, pout


def _skin_output_names(args, anim):
    """Every file a skin run writes in OUT (relative names)."""
    from .pose_files import pose_file_names

    names = ["rig.npz", "rig.glb", "report.json"]
    if getattr(args, "write_poses", False):
        names += [f"poses/{n}" for n in pose_file_names(getattr(anim, "pose_paths", None),
                                                        anim.poses.shape[0])]
    if not getattr(args, "no_pictures", False):
        from .pictures import NAMES

        names += list(NAMES)
    return names


def _pose_file_names(n_poses):
    width = max(4, len(str(n_poses)))  # write_obj_sequence's default names
    return [f"{p + 1:0{width}d}.obj" for p in range(n_poses)]


def _gltf_of(rest, faces, rig, report):
    """The rig as .glb bytes, or None (and why, in ``report["gltf"]``) if glTF cannot hold it."""
    from .export import export_problems, glb_bytes

    problems = export_problems(rig)
    data = None
    if not problems:
        try:
            data = glb_bytes(rest, faces, rig)
        except HsisError as exc:  # the mesh (no faces ...): the rig itself is kept
            problems = [str(exc)]
    report["gltf"] = {"file": None if problems else "rig.glb", "problems": problems}
    return data


def _gltf_line(out_dir, report):
    g = report.get("gltf") or {}
    if g.get("file"):
        return f"wrote {Path(out_dir) / g['file']} (glTF 2.0)\n"
    return ("no rig.glb: glTF cannot hold this rig (" + "; ".join(g.get("problems", []))
            + ")\n")


def _skin_options_of(args):
    """The :class:`~hsis_nlp.pipeline.SkinOptions` fields the command line sets (its
    defaults left to :func:`~hsis_nlp.pipeline.skin` where the flag is not given)."""
    return dict(
        refine=not args.no_refine, flat_solver=args.flat_solver,
        flat_options=_key_values(args.flat_option, "--flat-option"),
        outlier_fraction=args.outlier_fraction, seed=args.seed, mves_rounds=args.mves_rounds,
        max_influences=args.max_influences, rigid=args.rigid,
        **{k: v for k, v in (("mves_time_limit", args.mves_time_limit),
                             ("refine_tol", args.refine_tol)) if v is not None})


def _run_skin(rest, faces, poses, args, out, pose_sources=None, problems_out=None, anim=None):
    """Run the pipeline, then write rig.npz, rig.glb (when glTF can hold the rig; see
    hsis_nlp.export), report.json, the pictures (and poses/) into ``out`` together.

    ``out`` and ``problems_out`` are the :class:`~hsis_nlp.output.OutputDir` of
    OUT and of ``--save-problems`` (None: none), checked before the work;
    ``anim`` the loaded Animation (pose file names, the rest file). Returns the
    rig, the report and the names written in OUT.
    """
    from .jsonable import jsonable
    from .pipeline import skin
    from .rig import save_rig
    from .shown_warnings import merge

    problems = [] if problems_out is not None else None
    before = list(getattr(args, "_shown_warnings", []))  # e.g. the mesh loader's
    rig, report = skin(
        rest, faces, poses, handles=args.handles, target_e_rms=args.target_erms,
        progress=_progress(args.quiet), problems_out=problems, **_skin_options_of(args))
    report["inputs"] = pose_sources or {}
    import shlex

    report["summary"]["inputs"] = pose_sources or {}
    report["summary"]["command"] = "hsis " + shlex.join(getattr(args, "_argv", None) or [])
    # every warning printed, the loader's included, is in report.json
    report["warnings"] = merge(before, report.get("warnings", []))
    gltf = _gltf_of(rest, faces, rig, report)
    from .pictures import NAMES as PICTURES

    # what an earlier run wrote here and this one does not (poses of a longer animation or
    # of a run with --write-poses, pictures before --no-pictures, a rig.glb glTF cannot
    # hold now) goes, where unchanged since: it would not belong to the new rig
    with out.batch(replace_stale=["poses", "rig.glb", *PICTURES]) as b:
        save_rig(b.path("rig.npz"), rig)
        if gltf is not None:
            b.write_bytes("rig.glb", gltf)
        if getattr(args, "write_poses", False):
            from .pose_files import pose_file_names, write_pose_files

            names = pose_file_names(getattr(anim, "pose_paths", None), len(poses))
            _, kept = write_pose_files(lambda n: b.path(f"poses/{n}"), rig, rest, faces,
                                       rest_path=getattr(anim, "rest_path", None),
                                       names=names)
            report["written_poses"] = {"files": names, "kept": kept}
        if not getattr(args, "no_pictures", False):
            from .pictures import write_pictures

            write_pictures(b.path, rest, faces, rig, poses,
                           names=_pose_names(anim, len(poses))[0] if anim is not None else None)
        report["warnings"] = merge(report["warnings"], getattr(args, "_shown_warnings", []))
        if isinstance(report.get("summary"), dict):
            report["summary"]["warnings"] = list(report["warnings"])
        b.write_text("report.json", json.dumps(jsonable(report), indent=1))
        out_written = list(b.staged)
    if problems:
        from .problem_file import problem_stem, save_problem

        from .reference import LONG_RUN, long_run_reference

        written = []
        seconds = getattr(args, "reference_time", None)
        for prob in problems:
            prov = {"command": "hsis skin", **(pose_sources or {})}
            ref = None
            if seconds and prob.stage in LONG_RUN:
                ref, prov["reference"] = long_run_reference(prob, seconds)
            m = save_problem(problems_out.path / problem_stem(prob.stage, prob.name), prob,
                             reference=ref, provenance=prov)
            written += [m.name, m.with_suffix(".npz").name]
        problems_out.adopt(written)
    return rig, report, out_written


def _say_written(out_dir, written, report, out):
    """Tell the user every file written into out_dir (names relative to it)."""
    out_dir = Path(out_dir)
    top = [n for n in written if "/" not in n and n != "rig.glb"]  # rig.glb: _gltf_line
    order = ["rig.npz", "report.json", "regions.png", "error.png", "per_pose.png"]
    top = [n for n in order if n in top] + sorted(n for n in top if n not in order)
    out.write(f"wrote {out_dir}/: {', '.join(top)}\n")
    wp = report.get("written_poses")
    if wp:
        f = wp["files"]
        span = f[0] if len(f) == 1 else f"{f[0]} ... {f[-1]}"
        keep = f"; kept from the rest mesh: {', '.join(wp['kept'])}" if wp["kept"] else ""
        out.write(f"wrote {out_dir / 'poses'}/: {len(f)} OBJ files, {span}{keep}\n")


@register("skin", "recover an LBS rig (handles and weights) from an animation", _skin_arguments)
def _skin(args):
    from .mesh import load_animation

    from .output import check_folder

    _check_handles_args(args)
    if args.handles == "auto" and args.save_problems:
        raise HsisError("--save-problems: not with -H auto (the problems' names depend on H); "
                        "run once with -H auto, then with the H it chose and --save-problems")
    check_folder(args.out, "-o")
    if args.save_problems:
        check_folder(args.save_problems, "--save-problems")
    if getattr(args, "reference_time", None) is not None:
        if not args.save_problems:
            raise HsisError("--reference-time: only with --save-problems DIR (it gives the "
                            "saved flat problem its reference)")
        if not args.reference_time > 0:
            raise HsisError(f"--reference-time: expected seconds > 0, got {args.reference_time}")
    anim = load_animation(args.rest, _poses_spec(args.poses))
    rest, faces, poses = anim
    out, pout = _check_skin_outputs(args, args.out, anim)
    _, report, written = _run_skin(rest, faces, poses, args, out,
                                   {"rest": str(args.rest), "poses": list(args.poses)}, pout,
                                   anim=anim)
    _summary_table(report, sys.stdout)
    _say_written(args.out, written, report, sys.stdout)
    sys.stdout.write(_gltf_line(args.out, report))
    return 0


def _demo_arguments(parser):
    parser.add_argument("-o", "--out", default="hsis-demo", metavar="DIR",
                        help="folder for the example animation and the result (default hsis-demo)")
    _skin_options(parser)
    parser.set_defaults(handles=6)


@register("demo", "make a synthetic animation with ground truth and skin it", _demo_arguments)
def _demo(args):
    from .metrics import evaluate
    from .synthetic import demo_animation, write_animation

    _check_handles_args(args)
    from .output import OutputDir

    out = Path(args.out)
    anim_out = OutputDir(out / "animation", "-o")
    res_out = OutputDir(out / "result", "-o")
    from .pipeline import check_inputs, check_outlier_fraction, skin_options

    # every option and H checked before the example is written (skin checks them again)
    least_h = 2 if args.handles == "auto" else args.handles  # the search starts at 2
    skin_options(handles=least_h, **_skin_options_of(args))
    anim = demo_animation(seed=args.seed)
    if args.handles != "auto":
        check_inputs(anim.rest, anim.poses, anim.faces, args.handles)
    check_outlier_fraction(anim.rest.shape[0], least_h, args.outlier_fraction)
    anim_names = (["rest.obj", "rig.npz"]
                  + [f"poses/{n}" for n in _pose_file_names(len(anim.poses))])
    anim_out.check(anim_names)
    res_out.check(_skin_output_names(args, anim))
    paths = write_animation(out / "animation", anim)
    anim_out.adopt(anim_names)
    sys.stdout.write(f"{anim.summary()}\nwrote the example to {out / 'animation'}\n")
    gt = evaluate(anim.rest, anim.poses, anim.rig)
    rig, report, written = _run_skin(
        anim.rest, anim.faces, anim.poses, args, res_out,
        {"rest": str(paths.rest), "poses": [str(p) for p in paths.poses]})
    _summary_table(report, sys.stdout)
    _say_written(out / "result", written, report, sys.stdout)
    sys.stdout.write(f"\n{'rig':<22}{'handles':>8}{'E_RMS':>12}{'max dist':>12}\n")
    sys.stdout.write(f"{'ground truth':<22}{gt['n_handles']:>8}{gt['e_rms']:>12.2e}"
                     f"{gt['max_distance']:>12.2e}\n")
    sys.stdout.write(f"{'hsis skin':<22}{rig.n_handles:>8}{report['e_rms']:>12.2e}"
                     f"{report['max_distance']:>12.2e}\n")
    sys.stdout.write("\n" + _gltf_line(out / "result", report))
    sys.stdout.write(f"try: hsis evaluate {paths.rest} {Path(paths.rest).parent / 'poses'} "
                     f"{out / 'result' / 'rig.npz'}\n")
    return 0


# ---------------------------------------------------------------------------
# hsis export (glTF 2.0; see hsis_nlp.export)


def _export_arguments(parser):
    parser.add_argument("rest", metavar="REST", help="rest-pose mesh (OBJ, PLY, OFF): "
                        "the vertices and faces the rig was made for")
    parser.add_argument("rig", metavar="RIG", help="rig file: .npz (hsis_nlp) or SSD skin text")
    parser.add_argument("-o", "--out", required=True, metavar="FILE.glb",
                        help="the glTF 2.0 binary file to write")
    parser.add_argument("--fps", type=float, default=24.0,
                        help="poses per second of the animation (default 24)")
    parser.add_argument("--up", choices=("y", "z"), default="y",
                        help="the input's up axis: y (default; written as it is, glTF is Y up) "
                        "or z (turned to Y up)")


@register("export", "write a rig and its rest mesh as a glTF 2.0 (.glb) file", _export_arguments)
def _export(args):
    from .export import check_exportable, check_glb_name, glb_bytes
    from .mesh import load_mesh
    from .output import check_output_file
    from .rig import load_rig

    target = check_glb_name(args.out, "-o")
    out = check_output_file(target, "-o", inputs=[args.rest, args.rig])
    rig = load_rig(args.rig)
    enc = check_exportable(rig)
    rest, faces = load_mesh(args.rest)
    data = glb_bytes(rest, faces, rig, fps=args.fps, up=args.up)
    with out.batch() as b:
        b.write_bytes(target.name, data)
    sys.stdout.write(
        f"wrote {args.out}: {rig.n_vertices} vertices, {rig.n_handles} joints ({enc.kind}), "
        f"{rig.n_poses} keyframes at {args.fps:g} fps, at most {enc.influences} "
        f"influences per vertex\n"
    )
    return 0


# ---------------------------------------------------------------------------
# hsis show (pictures of any rig; see hsis_nlp.pictures)


def _show_arguments(parser):
    parser.add_argument("rest", metavar="REST", help="rest-pose mesh (OBJ, PLY, OFF)")
    parser.add_argument("rig", metavar="RIG",
                        help="rig file: .npz (hsis_nlp, Dem Bones via hsis_nlp.Rig) or SSD skin "
                        "text (.txt)")
    parser.add_argument("poses", metavar="POSES", nargs="*",
                        help="the deformed poses the rig was made from (a folder, a quoted "
                        "glob or files): adds error.png and per_pose.png")
    parser.add_argument("-o", "--out", required=True, metavar="DIR",
                        help="folder for regions.png (error.png, per_pose.png)")
    parser.add_argument("--title", help="first line of every picture's title "
                        "(default: the rig file's name)")


@register("show", "pictures of a rig: handle regions, error per vertex and per pose",
          _show_arguments)
def _show(args):
    from .mesh import load_animation, load_mesh
    from .output import OutputDir, check_folder
    from .pictures import NAMES, write_pictures
    from .rig import load_rig

    check_folder(args.out, "-o")
    rig = load_rig(args.rig)
    names = anim = None
    if args.poses:
        anim = load_animation(args.rest, _poses_spec(args.poses))
        rest, faces, poses = anim
        names = _pose_names(anim, anim.n_poses)[0]
    else:
        rest, faces = load_mesh(args.rest)
        poses = None
    inputs = [args.rest, args.rig] + [str(p) for p in getattr(anim, "pose_paths", [])]
    out = OutputDir(args.out, "-o", inputs=inputs)
    names_out = list(NAMES) if poses is not None else [NAMES[0]]
    out.check(names_out)
    with out.batch() as b:
        write_pictures(b.path, rest, faces, rig, poses, names=names,
                       title=args.title or Path(args.rig).name)
        written = list(b.staged)
    sys.stdout.write(f"wrote {out.path}/: {', '.join(written)}\n")
    if poses is None:
        sys.stdout.write("(give the poses too for error.png and per_pose.png)\n")
    return 0


# ---------------------------------------------------------------------------
# hsis solve, hsis compare (saved problem files; see hsis_nlp.problem_file)


def _key_values(items, arg="--option"):
    """``["max_iter=100", ...]`` -> ``{"max_iter": "100", ...}`` (back-ends coerce)."""
    out = {}
    for item in items or []:
        key, eq, value = item.partition("=")
        if not eq or not key.strip():
            raise HsisError(f"{arg}: expected KEY=VALUE, got {item!r}")
        out[key.strip()] = value.strip()
    return out


def _option_target(item):
    """``"SOLVER/KEY=VALUE"`` -> ``(SOLVER, "KEY=VALUE")``, ``(None, item)`` without one.

    SOLVER may be a spec with options of its own, ``ipopt[tol=1e-9]/max_iter=5``:
    it then ends at its ``]/``; else at the first ``/`` before the first ``=``.
    """
    eq = item.find("=")
    bracket = item.find("[")
    if 0 <= bracket < (eq if eq >= 0 else len(item)) and "]/" in item:
        cut = item.index("]/") + 1
    else:
        cut = item.find("/", 0, eq if eq >= 0 else len(item))
    return (item[:cut], item[cut + 1:]) if cut > 0 else (None, item)


def _time_limit(seconds):
    """``--time-limit``: seconds >= 0 (0 for none, then None), checked before any work."""
    if seconds is not None and not 0 <= seconds < float("inf"):
        raise HsisError(f"--time-limit: expected finite seconds >= 0 (0 for none), "
                        f"got {seconds}")
    return seconds or None


def _solve_arguments(parser):
    parser.add_argument("file", metavar="FILE", help="problem manifest (.json) or recipe")
    parser.add_argument(
        "--solver", default="ipopt",
        help="ipopt, nlopt:ALGORITHM (LD_SLSQP, LD_MMA, LD_CCSAQ, LD_LBFGS, AUGLAG[:LOCAL]) "
        "alternating or varpro (closest flat only) or barrier (MVES only); default ipopt",
    )
    parser.add_argument(
        "--option", action="append", default=[], metavar="KEY=VALUE",
        help="a solver option (repeatable), e.g. max_iter=200 or maxtime=60",
    )
    parser.add_argument("--time-limit", type=float, metavar="SECONDS",
                        help="wall-time limit, passed as the back-end's own option "
                        "(0 or none given: the back-end's own default)")
    parser.add_argument("--out", metavar="JSON", help="write the Result (with x) as JSON")


def _print_result(problem, result, ref, out):
    w = out.write
    w(f"problem      {problem.source or problem.name}\n")
    w(f"             {problem.describe()}\n")
    w(f"solver       {result.solver}\n")
    if result.recommended_options:
        from .compare import format_options

        w(f"recommended  {format_options(result.recommended_options)} (the problem's; "
          "--option KEY=VALUE overrides)\n")
    w(f"status       {result.status.value}   (native: {result.native_status})\n")
    if result.message and result.message != str(result.native_status):
        w(f"message      {result.message}\n")
    w(f"objective    {result.objective:.12g}\n")
    w(f"violation    {result.constraint_violation:.3e}\n")
    w(f"iterations   {result.iterations}   evaluations {result.evaluations}\n")
    w(f"seconds      {result.seconds:.3f}   (building the solver {result.build_seconds:.3f})\n")
    from .compare import evaluated_by

    per_s = max(result.seconds, 1e-9)
    w(f"evaluations  f {result.evaluations / per_s:.4g}/s, gradient "
      f"{result.gradient_evaluations / per_s:.4g}/s ({evaluated_by(problem, result.solver)})\n")
    for k, v in problem.stage_metrics(result.x).items():
        w(f"{k:<12} {v:.6g}\n")
    if ref is None:
        w("reference    none in the manifest\n")
    else:
        verdict = "reached" if ref["reached"] else "NOT reached"
        if ref["better"]:
            verdict += " (below the reference)"
        w(f"reference    {ref['reference']:.12g} +- {ref['tolerance']:.3g}: {verdict}, "
          f"difference {ref['difference']:+.3e}\n")
        if "e_rms" in ref:
            w(f"reference    E_RMS {ref['e_rms_reference']:.6g} +- {ref['e_rms_tolerance']:.3g}, "
              f"difference {ref['e_rms_difference']:+.3e}\n")


@register("solve", "solve a saved problem file with one solver", _solve_arguments)
def _solve(args):
    from .backends import solve
    from .compare import parse_spec, solver_options
    from .problem_file import check_reference, input_files, load_problem

    if args.out is not None:
        from .output import check_output_file

        # never the manifest or the NPZ it names, even where hsis wrote them
        check_output_file(args.out, "--out", inputs=input_files(args.file))
    # the solver and its options are checked before the problem is loaded
    opts = solver_options(args.solver, {args.solver: _key_values(args.option)},
                          _time_limit(args.time_limit))
    problem = load_problem(args.file)
    result = solve(problem, parse_spec(args.solver)[0], opts)
    ref = check_reference(problem, result)
    _print_result(problem, result, ref, sys.stdout)
    if args.out is not None:
        d = json.loads(result.to_json())
        d["problem"] = problem.source
        d["stage"] = problem.stage
        d["metrics"] = problem.stage_metrics(result.x)
        d["reference_check"] = ref
        from .output import write_output_file

        write_output_file(args.out, json.dumps(d, indent=1) + "\n", "--out")
    return 0 if result.ok else 1


def _compare_arguments(parser):
    parser.add_argument("files", metavar="FILE", nargs="+",
                        help="problem manifests (.json) or recipes")
    parser.add_argument(
        "--solvers", default="ipopt,nlopt:LD_SLSQP,alternating",
        help="comma-separated solvers (default ipopt,nlopt:LD_SLSQP,alternating); a solver "
        "may carry options, 'ipopt[hessian_approximation=limited-memory]', to appear twice",
    )
    parser.add_argument(
        "--option", action="append", default=[], metavar="[SOLVER/]KEY=VALUE",
        help="a solver option (repeatable); SOLVER is a back-end (nlopt) or a full "
        "name (nlopt:LD_MMA); without it the option goes to every solver",
    )
    parser.add_argument("--time-limit", type=float, default=60.0, metavar="SECONDS",
                        help="wall-time limit of every solve, passed as the back-end's own "
                        "option and recorded in the table (default 60; 0 for none)")
    parser.add_argument("--out", metavar="DIR",
                        help="write table.md, table.csv, results.json and one PNG per problem")
    parser.add_argument("--no-plots", action="store_true", help="skip the PNGs")


@register("compare", "every solver on every saved problem: table and plots", _compare_arguments)
def _compare(args):
    from .compare import compare, markdown_table, split_solvers, write_outputs
    from .problem_file import load_problem

    solvers = split_solvers(args.solvers)
    if not solvers:
        raise HsisError("--solvers: give at least one solver, e.g. ipopt,nlopt:LD_SLSQP")
    options = {}
    for item in args.option:
        target, item = _option_target(item)
        for name, value in _key_values([item]).items():
            for s in ([target] if target else solvers):
                options.setdefault(s, {})[name] = value
    out = None
    if args.out is not None:
        from .output import OutputDir

        out = OutputDir(args.out, "--out", inputs=args.files)
        if not args.no_plots:
            try:
                import matplotlib  # noqa: F401
            except ImportError:
                raise HsisError("--out: the plots need matplotlib, which is not installed; "
                                "pip install matplotlib, or give --no-plots") from None
    time_limit = _time_limit(args.time_limit)
    # every solver and its options checked before the first solve (a bad one would
    # only show as an error row after all the others had run)
    from .backends import parse_solver
    from .compare import parse_spec, solver_options

    names = set()
    for s in solvers:
        name = parse_spec(s)[0]
        names.update([s, name, parse_solver(name)[0]])
    for target in options:
        if target not in names:
            raise HsisError(f"--option {target}/...: {target!r} is none of the solvers "
                            f"({', '.join(solvers)}); name one of them, or leave out "
                            "'SOLVER/' to give the option to every solver")
    for s in solvers:
        solver_options(s, options, time_limit)
    problems = [load_problem(f) for f in args.files]
    if out is not None:
        from .compare import output_names, problem_label

        out.check(output_names([problem_label(p) for p in problems], not args.no_plots))

    def progress(row):
        print(f"{row['problem']:<28} {row['solver']:<22} {row['status']:<18} "
              f"{row['seconds']:8.2f} s", file=sys.stderr)

    rows = compare(problems, solvers, options, time_limit, progress=progress)
    sys.stdout.write(markdown_table(rows))
    if args.out is not None:
        import shlex

        cmd = " ".join(["hsis compare", *args.files, "--solvers", shlex.quote(",".join(solvers))]
                       + [f"--option {shlex.quote(o)}" for o in args.option]
                       + [f"--time-limit {args.time_limit:g}"]
                       + [f"--out {args.out}"])
        written = write_outputs(rows, args.out, command=cmd, plots=not args.no_plots,
                                inputs=args.files)
        print(f"wrote {written['markdown']}, {written['csv']} and "
              f"{len(written['plots'])} plots", file=sys.stderr)
    return 0


# ---------------------------------------------------------------------------
# entry point


def build_parser():
    """The ``hsis`` argument parser with every registered sub-command.

    Returns
    -------
    argparse.ArgumentParser
    """
    parser = argparse.ArgumentParser(
        prog="hsis",
        description="Example-based inverse linear blend skinning (hsis_nlp).",
    )
    parser.add_argument("--version", action="version", version=f"hsis_nlp {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for cmd in COMMANDS.values():
        sp = sub.add_parser(cmd.name, help=cmd.help, description=cmd.help)
        cmd.add_arguments(sp)
        sp.set_defaults(_run=cmd.run)
    return parser


def _show_warning(message, category, filename, lineno, file=None, line=None):
    print(f"hsis: warning: {message}", file=sys.stderr if file is None else file)


#: the OSErrors that are the system's refusal of a write or read, said in one line
_SYSTEM_ERRNOS = {errno.ENOSPC, errno.EDQUOT, errno.EIO, errno.EROFS, errno.EACCES,
                  errno.EPERM, errno.ESTALE, errno.EFBIG, errno.EMFILE, errno.ENFILE}


def main(argv=None):
    """Run ``hsis``.

    Parameters
    ----------
    argv : list of str, optional
        The arguments after the program name; default ``sys.argv[1:]``.

    Returns
    -------
    int
        The exit code: 0 on success, 2 on bad input (an ``HsisError``,
        reported as ``hsis: error: <message>`` on stderr), 1 when the system
        refuses a write or read (an ``OSError`` such as a full disk), 130 on
        Ctrl-C, 141 when the reader of the output goes away. Usage errors
        exit through argparse (``SystemExit(2)``). Warnings are printed as
        ``hsis: warning: <message>``.
    """
    from .interrupt import hard_stop
    from .shown_warnings import shown_warnings

    parser = build_parser()
    args = parser.parse_args(argv)
    args._argv = [str(a) for a in (sys.argv[1:] if argv is None else argv)]
    try:
        # a Ctrl-C inside a native solver that does not return at once ends hsis with 130
        with warnings.catch_warnings(), hard_stop(130, "hsis: interrupted"):
            warnings.showwarning = _show_warning
            with shown_warnings() as args._shown_warnings:
                return int(args._run(args) or 0)
    except HsisError as exc:
        print(f"hsis: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("hsis: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:  # the reader of the output went away (hsis ... | head)
        with contextlib.suppress(OSError):
            os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 141
    except OSError as exc:  # the system's refusal (a full disk, a lost mount), not bad input
        if exc.errno not in _SYSTEM_ERRNOS:
            raise  # a bug's OSError keeps its traceback
        where = f" ({exc.filename})" if exc.filename else ""
        hint = ("free some space and run again" if exc.errno == errno.ENOSPC
                else "check the file system and run again")
        print(f"hsis: error: {exc.strerror or exc}{where}; no file is left half-written "
              f"(each is written whole or not at all): {hint}", file=sys.stderr)
        return 1


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
