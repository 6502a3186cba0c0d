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
import json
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
        reported as ``hsis: error: <message>`` on stderr). Usage errors
        exit through argparse (``SystemExit(2)``). Warnings are printed as
        ``hsis: warning: <message>``.
    """
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        with warnings.catch_warnings():
            warnings.showwarning = _show_warning
            return int(args._run(args) or 0)
    except HsisError as exc:
        print(f"hsis: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("hsis: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
