"""skin(): the HSIS stages in order, and the report.

files -> mesh -> Stage 1 (per-vertex transforms) -> Stage 2 (closest flat,
a CasADi NLP) -> Stage 3 (MVES, a CasADi NLP on a growing working set: the
barrier back-end solves its rounds, IPOPT any final round the barrier leaves
unconverged) -> Stage 4
(weights QP) -> Stage 5 (refinement) -> Rig.
All stages work in normalised coordinates (:mod:`hsis_nlp.normalised`:
rest centroid at the origin, half the rest bounding-box diagonal = 1); the
Rig is returned in the input's units.

Every stage is one function of :data:`STAGES`, called in order::

    value, entry = stage(values, options, log)

``values`` maps the names of the stages run so far to their values
(``values["inputs"]`` is the :class:`SkinInputs`), ``options`` is the
:class:`SkinOptions`, ``log`` the :class:`StageLog` (progress lines,
warnings, problems solved). ``entry`` is the stage's dict in
``report["stages"]`` (None: the stage did nothing and has none); the runner
adds its ``seconds``. A stage that makes an LBS estimate returns an
:class:`LbsFit`; the rig is made from the last one. To add a stage, write
the function and put it in :data:`STAGES` (and a field in
:class:`SkinOptions` for each option it takes).
"""

import dataclasses
import difflib
import time
from dataclasses import dataclass

import numpy as np

from . import __version__
from .backends import check_options, solve, time_option
from .bilinear import flat_coordinates, orthonormal_gauge
from .errors import HsisError
from .metrics import evaluate
from .memory import estimate_peak_mib, memory_warning
from .mesh import animation_arrays, one_ring
from .normalised import normalisation, transforms_to_input_units
from .result import Status
from .rig import Rig
from .shown_warnings import merge, shown_warnings
from .stages.closest_flat import closest_flat_problem, initial_flat
from .stages.mves import enclosing_simplex
from .stages.per_vertex import homogeneous, per_vertex_transforms, stacked_positions
from .stages.refine import refine as refine_fit
from .stages.weights import solve_weights_lbs
from .threads import limited_threads
from .versions import versions

#: default solver options of each stage (merged under the user's)
FLAT_DEFAULTS = {
    # warm-up sweeps on a quarter of the vertices, then a few on all (backends/alternating);
    # the sweep counts trade flat E_RMS for time (see TUNING.md)
    "alternating": {"max_iter": 10, "tol": 1e-6, "max_time": 60.0, "warmup_fraction": 0.25,
                    "warmup_iter": 250},
    "ipopt": {"hessian_approximation": "limited-memory", "max_iter": 300, "tol": 1e-8},
    # L-BFGS after a short ALS start: up to 600 L-BFGS iterations on its subsample (a
    # quarter of the vertices), 200 on half of them, then up to 120 on every vertex (30
    # after those on half, VARPRO_MAX_ITER_AFTER_MID) unless it converges first (tol on
    # the optimality measure); where that quarter holds at least 1.3 M values of the
    # poses (vertices x 3P), 1200 on ten chunks of the vertices in turn instead of those
    # on the quarter and the half, then the same 30 on every vertex (see TUNING.md)
    "varpro": {"max_time": 60.0, "max_iter": 120, "sub_iter": 600, "mid_iter": 200,
               "chunk_values": 1_300_000},
}
#: varpro's iterations on every vertex after those on half of them, or on the chunks that
#: replace them on large data (unless the user sets max_iter): a mesh too small for the
#: subsamples gets FLAT_DEFAULTS' 120
VARPRO_MAX_ITER_AFTER_MID = 30
#: the closest flat's back-end of a dense rig: variable projection (a lower flat than ALS
#: in the same time on every shared case, results/flat-benchmark.md); of a K-sparse or
#: rigid rig the alternating back-end, whose shorter flat those rigs were tuned on
DENSE_FLAT_SOLVER, SHIPPABLE_FLAT_SOLVER = "varpro", "alternating"
#: the flat of a rigid rig's dense start (``skin(rigid=True)``), over FLAT_DEFAULTS: fewer
#: warm-up sweeps (see TUNING.md: lower K=4 rigid E_RMS on every shared case)
RIGID_FLAT_DEFAULTS = {"alternating": {"warmup_iter": 100}}
#: the constraints are linear: IPOPT may keep their Jacobians (faster, see TUNING.md)
MVES_IPOPT = {"max_iter": 500, "tol": 1e-8, "mu_strategy": "adaptive",
              "jac_c_constant": "yes", "jac_d_constant": "yes"}
#: rounds that grow the working set only need violators, not the optimum: capped (TUNING.md)
MVES_LOOSE = {"tol": 1e-4, "acceptable_tol": 1e-3, "max_iter": 30}
#: first round: IPOPT from the regular initial simplex (interior), so a small monotone mu
#: (fewer first-round iterations than the adaptive default, see TUNING.md)
MVES_FIRST = {"mu_init": 1e-2, "mu_strategy": "monotone"}
#: later rounds: from the last simplex, enlarged to be interior, with its multipliers
MVES_WARM = {"warm_start_init_point": "yes", "warm_start_bound_push": 1e-6,
             "warm_start_slack_bound_push": 1e-6, "warm_start_mult_bound_push": 1e-6,
             "mu_init": 1e-4, "mu_strategy": "monotone"}
#: with ``mves_rounds="barrier"`` (default) the growing rounds are solved by the structured
#: barrier back-end (loosely, like MVES_LOOSE) and each strict round (the final one, or one
#: that leaves points outside and is followed by growing ones) by it to ``tol``; IPOPT,
#: warm-started there, finishes a strict round only when the barrier stops short of ``tol``
#: (much faster iterations on the same working sets). The final barrier solve may take 600
#: iterations: cut earlier, IPOPT went on far longer from its unconverged point (TUNING.md)
MVES_BARRIER_LOOSE = {"tol": 1e-5, "max_iter": 15, "mu_init": 1e-2}
#: a warm round's first mu is its start's complementarity (``mu_warm``: far fewer
#: iterations in the final rounds and fewer in all, TUNING.md); mu_init without multipliers
MVES_BARRIER_WARM = {"mu_init": 1e-4, "mu_warm": True}
MVES_BARRIER_FINAL = {"tol": 1e-9, "max_iter": 600, "mu_init": 1e-5, "mu_warm": True}
MVES_ROUNDS = ("barrier", "ipopt")
#: a barrier point violating the constraints by at most this is a usable start for IPOPT
#: (its iterates are strictly feasible: more means it failed)
BARRIER_FEASIBLE = 1e-9
#: largest vertex motion (in normalised units) below which an animation counts as static
STATIC_MOTION = 1e-9


#: defaults of skin() that the command line shows too
REFINE_TOL = 1e-3
#: stopping rule of the K-sparse / rigid alternation (stages/shippable.py)
SHIPPABLE_TOL = 1e-4
#: its iterations on every vertex, by handle kind (``shippable_max_iter=None``; see TUNING.md)
SHIPPABLE_MAX_ITER = {"affine": 60, "rigid": 60}
#: warm-up iterations on a quarter of the vertices first, by handle kind
#: (``shippable_warmup_iter=None``): a lower E_RMS in less time than as many iterations on
#: every vertex; rigid rigs gain more from a longer one (see TUNING.md)
SHIPPABLE_WARMUP_ITER = {"affine": 40, "rigid": 150}
MVES_TIME_LIMIT = 180.0


#: largest |coordinate| accepted: squares (distances, energies) stay far from overflow
MAX_COORDINATE = 1e100


def _real_array(a, name, what):
    """``a`` as a float array, or HsisError naming ``name`` (strings, ragged lists, complex
    numbers: never silently cut to their real part)."""
    try:
        arr = np.asarray(a)
        if np.iscomplexobj(arr):
            raise TypeError("complex numbers")
        return np.asarray(arr, dtype=float)
    except (TypeError, ValueError) as exc:
        raise HsisError(f"{name}: expected {what} of real numbers, got {type(a).__name__} "
                        f"that is not one ({exc})") from None


def _face_array(faces):
    """``faces`` as an integer array: integer values only (a float array of whole numbers
    passes), never bools, fractions or NaN."""
    try:
        arr = np.asarray(faces)
    except (TypeError, ValueError) as exc:
        raise HsisError(f"faces: expected an (F, 3) array of vertex indices ({exc})") from None
    if arr.dtype.kind in "iu":
        return arr
    if arr.dtype.kind == "f" and arr.size and np.isfinite(arr).all() \
            and (arr == np.round(arr)).all():
        return arr.astype(np.int64)
    if arr.dtype.kind == "f" and not arr.size:
        return arr.astype(np.int64)
    raise HsisError(f"faces: expected whole-number vertex indices (an integer array), got "
                    f"dtype {arr.dtype}" + (" with fractions or NaN" if arr.dtype.kind == "f"
                                            else ""))


def handle_count(handles):
    """``handles`` as an int: an integer, or a float with a whole value; HsisError else."""
    if isinstance(handles, np.ndarray) and handles.ndim == 0:
        handles = handles.item()
    ok = (isinstance(handles, (int, np.integer)) and not isinstance(handles, (bool, np.bool_))) \
        or (isinstance(handles, (float, np.floating)) and np.isfinite(handles)
            and float(handles).is_integer())
    if not ok:
        raise HsisError(f"handles: expected a whole number of handles (>= 2) or 'auto', got "
                        f"{handles!r}")
    return int(handles)


def check_inputs(rest, poses, faces, handles):
    """Validate the arrays and H; raise HsisError with what to do."""
    rest = _real_array(rest, "rest", "an (N, 3) array")
    poses = _real_array(poses, "poses", "a (P, N, 3) array")
    faces = _face_array(faces)
    if rest.ndim != 2 or rest.shape[1] != 3:
        raise HsisError(f"rest: expected an (N, 3) array, got shape {rest.shape}")
    N = rest.shape[0]
    if poses.ndim != 3 or poses.shape[1:] != (N, 3):
        raise HsisError(
            f"poses: expected a (P, {N}, 3) array (same vertices as the rest mesh), "
            f"got shape {poses.shape}"
        )
    P = poses.shape[0]
    if P < 1:
        raise HsisError("poses: no deformed pose given; pass at least one")
    if faces.ndim != 2 or faces.shape[1] != 3 or faces.size == 0:
        raise HsisError(f"faces: expected an (F, 3) triangle array, got shape {faces.shape}")
    if faces.min() < 0 or faces.max() >= N:
        raise HsisError(f"faces: indices must be in 0..{N - 1}, got {faces.min()}..{faces.max()}")
    for name, a in (("rest", rest), ("poses", poses)):
        if not np.isfinite(a).all():
            raise HsisError(f"{name}: holds NaN or Inf coordinates; fix the input meshes")
        big = float(np.abs(a).max())
        if big > MAX_COORDINATE:
            raise HsisError(
                f"{name}: coordinates as large as {big:.3g}; squared distances of such "
                f"numbers overflow double precision (beyond about {MAX_COORDINATE:.0e}): "
                "rescale the meshes (every pose by the same factor)"
            )
    H = handle_count(handles)
    if H < 2:
        raise HsisError(f"handles: need at least 2 handles, got {H}")
    # both bounds in one message: H <= N (a handle per vertex at most) and H - 1 < 3P
    # (a flat of dimension >= 3P meets every vertex flat: degenerate)
    h_max = min(N, 3 * P)
    if H > h_max:
        raise HsisError(
            f"handles: H={H} is too many for {N} vertices and P={P} poses: H can be at most "
            f"{h_max} here (H <= N={N}, and H <= 3P={3 * P} because a flat of dimension "
            f"H-1 >= 3P meets every vertex flat); use H <= {h_max}"
            + (" or give more poses" if 3 * P < N else "")
        )
    _, scale = normalisation(rest)
    if scale == 0:
        raise HsisError("rest: all rest vertices coincide; the mesh is degenerate")
    motion = np.abs(poses - rest[None]).max() / scale
    if motion < STATIC_MOTION:
        raise HsisError(
            "poses: every pose equals the rest pose (a static animation): there is no "
            "motion to skin; check that the right pose files were given"
        )
    return rest, poses, faces.astype(np.int64), H




@dataclass
class SkinOptions:
    """The options of :func:`skin` (see its docstring), one field each."""

    handles: int = 10
    refine: bool = True
    flat_solver: str = None
    flat_options: dict = None
    mves_options: dict = None
    outlier_fraction: float = 0.0
    refine_tol: float = REFINE_TOL
    refine_max_iter: int = 50
    seed: int = 0
    mves_time_limit: float = MVES_TIME_LIMIT
    mves_rounds: str = "barrier"
    max_influences: int = None
    rigid: bool = False
    shippable_tol: float = SHIPPABLE_TOL
    shippable_max_iter: int = None
    shippable_warmup_iter: int = None


def _is_count(v):
    return not isinstance(v, bool) and isinstance(v, (int, np.integer)) and v >= 0


def _check_numbers(opts):
    """Refuse, before any work, a seed, tolerance, count or time limit that means nothing
    (negative, NaN, not a number): each would fail deep in a stage or silently skip it."""
    def real(v):
        return not isinstance(v, bool) and isinstance(v, (int, float, np.number))

    checks = [
        ("seed", "--seed", opts.seed, _is_count(opts.seed), "an integer >= 0"),
        ("refine_tol", "--refine-tol", opts.refine_tol,
         real(opts.refine_tol) and 0 <= opts.refine_tol < np.inf,
         f"a fraction >= 0 (default {REFINE_TOL:g})"),
        ("refine_max_iter", None, opts.refine_max_iter, _is_count(opts.refine_max_iter),
         "an integer >= 0"),
        ("mves_time_limit", "--mves-time-limit", opts.mves_time_limit,
         opts.mves_time_limit is None
         or (real(opts.mves_time_limit) and opts.mves_time_limit >= 0),
         f"seconds >= 0 (default {MVES_TIME_LIMIT:g}; None or inf for none, 0 for one "
         "round)"),
        ("shippable_tol", None, opts.shippable_tol,
         real(opts.shippable_tol) and 0 <= opts.shippable_tol < np.inf,
         f"a fraction >= 0 (default {SHIPPABLE_TOL:g})"),
        ("shippable_max_iter", None, opts.shippable_max_iter,
         opts.shippable_max_iter is None or _is_count(opts.shippable_max_iter),
         "an integer >= 0 or None (the default)"),
        ("shippable_warmup_iter", None, opts.shippable_warmup_iter,
         opts.shippable_warmup_iter is None or _is_count(opts.shippable_warmup_iter),
         "an integer >= 0 or None (the default)"),
    ]
    for name, flag, value, ok, what in checks:
        if not ok:  # (NaN fails every comparison)
            raise HsisError(f"{name}{f' ({flag})' if flag else ''}: expected {what}, "
                            f"got {value!r}")


def _check_call(progress, problems_out, blas_threads):
    """:func:`skin`'s own arguments, checked before anything runs (also with handles='auto')."""
    if progress is not None and not callable(progress):
        raise HsisError(f"progress: expected a function progress(stage, message), or None; "
                        f"got {progress!r}")
    if problems_out is not None and not isinstance(problems_out, list):
        raise HsisError(f"problems_out: expected a list (the problems solved are appended) or "
                        f"None, got {problems_out!r}")
    if blas_threads is not None and (not _is_count(blas_threads) or blas_threads < 1):
        raise HsisError(f"blas_threads: expected a thread count >= 1 or None, got "
                        f"{blas_threads!r}")


def check_outlier_fraction(n_points, handles, fraction):
    """Refuse an ``outlier_fraction`` that leaves fewer than ``handles`` of the ``n_points``
    flat points: the MVES needs H of them (before any work; it would fail after the flat)."""
    kept = n_points - int(np.floor(fraction * n_points))
    if kept < handles:
        raise HsisError(f"outlier_fraction (--outlier-fraction): {fraction:g} discards all but "
                        f"{kept} of the {n_points} vertices' flat points, and a simplex of "
                        f"H={handles} handles needs at least {handles}; use a small fraction "
                        "such as 0.01")


def skin_options(**given):
    """A :class:`SkinOptions` of keyword arguments; an unknown name is refused with the closest.

    Raises
    ------
    HsisError
        An option :class:`SkinOptions` does not have, an ``mves_rounds``
        that is not one of :data:`MVES_ROUNDS`, or a flat or MVES back-end
        option that back-end does not take (SolverError, naming the closest
        valid name), all before any work.
    """
    names = [f.name for f in dataclasses.fields(SkinOptions)]
    for key in given:
        if key not in names:
            close = difflib.get_close_matches(key, names, n=1)
            raise HsisError(f"skin: unknown option {key!r}"
                            + (f"; did you mean {close[0]!r}?" if close else "")
                            + f" (options: {', '.join(names)})")
    opts = SkinOptions(**given)
    for name, value, kinds, what in (
            ("refine", opts.refine, (bool, np.bool_), "True or False"),
            ("rigid", opts.rigid, (bool, np.bool_), "True or False"),
            ("flat_solver", opts.flat_solver, (str, type(None)), "a back-end name or None"),
            ("flat_options", opts.flat_options, (dict, type(None)), "a dict or None"),
            ("mves_options", opts.mves_options, (dict, type(None)), "a dict or None")):
        if not isinstance(value, kinds):
            raise HsisError(f"{name}: expected {what}, got {value!r}")
    K = opts.max_influences
    if opts.flat_solver is None:
        opts.flat_solver = (DENSE_FLAT_SOLVER if K is None and not opts.rigid
                            else SHIPPABLE_FLAT_SOLVER)
    if K is not None and (isinstance(K, bool) or not isinstance(K, (int, np.integer)) or K < 1):
        raise HsisError(f"max_influences: expected an integer >= 1 (4 for game engines) or "
                        f"None (dense), got {K!r}")
    if K is not None or opts.rigid:
        from .stages import kernels

        kernels.require_compiler()
    if opts.mves_rounds not in MVES_ROUNDS:
        raise HsisError(f"mves_rounds: expected one of {', '.join(MVES_ROUNDS)}, "
                        f"got {opts.mves_rounds!r}")
    f = opts.outlier_fraction
    if isinstance(f, bool) or not isinstance(f, (int, float, np.number)) or not 0 <= f < 1:
        raise HsisError(f"outlier_fraction (--outlier-fraction): expected a fraction of the "
                        f"flat points in [0, 1) (e.g. 0.01 for a noisy capture, 0 for none), "
                        f"got {f!r}")
    _check_numbers(opts)
    check_options(opts.flat_solver, flat_options(opts))
    if opts.mves_options:  # IPOPT's options, for every IPOPT solve of the MVES
        check_options("ipopt", opts.mves_options)
    return opts


def flat_options(options, n_vertices=None, handles=None, columns=None):
    """The closest flat's back-end options: :data:`FLAT_DEFAULTS` under the user's.

    A K-sparse rigid rig (``rigid`` with ``max_influences``) starts its
    alternation from the regions of a dense rig on a shorter flat
    (:data:`RIGID_FLAT_DEFAULTS`): those rigs had lower E_RMS, in less time,
    than from the dense default's. With ``n_vertices`` and ``handles``, varpro's default
    ``max_iter`` is :data:`VARPRO_MAX_ITER_AFTER_MID` where its phase on half
    the vertices runs (:func:`~hsis_nlp.backends.varpro.mid_size`) or, with the poses'
    ``columns`` (3P), the chunks taken in turn that replace it on large data
    (:func:`~hsis_nlp.backends.varpro.chunk_count`).
    """
    base = options.flat_solver.partition(":")[0]
    shippable_rigid = options.rigid and options.max_influences is not None
    rigid = RIGID_FLAT_DEFAULTS.get(base, {}) if shippable_rigid else {}
    given = options.flat_options or {}
    opts = {**FLAT_DEFAULTS.get(base, {}), **rigid, **given}
    if base == "varpro" and n_vertices is not None and handles is not None \
            and "max_iter" not in given:
        from .backends.varpro import check_options as varpro_options, chunk_count, mid_size

        vo = varpro_options(opts)
        if mid_size(int(n_vertices), int(handles), vo) or (
                columns is not None and chunk_count(int(n_vertices), int(handles),
                                                    int(columns), vo)):
            opts["max_iter"] = VARPRO_MAX_ITER_AFTER_MID
    return opts


@dataclass
class SkinInputs:
    """The checked animation, in the input's units and in normalised coordinates.

    Attributes
    ----------
    rest : (N, 3) float array
    poses : (P, N, 3) float array
    faces : (F, 3) int array
    H : int
    centre : (3,) float array
    scale : float
        The normalisation (:func:`hsis_nlp.normalised.normalisation`).
    rest_n : (N, 3) float array
    poses_n : (P, N, 3) float array
    vb : (N, 4) float array
        Homogeneous normalised rest positions.
    Y : (N, 3P) float array
        Stacked normalised deformed positions.
    """

    rest: np.ndarray
    poses: np.ndarray
    faces: np.ndarray
    H: int
    centre: np.ndarray
    scale: float
    rest_n: np.ndarray
    poses_n: np.ndarray
    vb: np.ndarray
    Y: np.ndarray

    @classmethod
    def of(cls, rest, poses, faces, handles):
        """Check the arrays (:func:`check_inputs`) and normalise them."""
        rest, poses, faces, H = check_inputs(rest, poses, faces, handles)
        centre, scale = normalisation(rest)
        rest_n = (rest - centre) / scale
        poses_n = (poses - centre) / scale
        return cls(rest, poses, faces, H, centre, scale, rest_n, poses_n,
                   homogeneous(rest_n), stacked_positions(poses_n))

    def e_rms(self, energy):
        """The E_RMS-like number of a squared residual ``energy`` (progress lines)."""
        return 1000 * np.sqrt(energy / self.Y.size)


@dataclass
class LbsFit:
    """An LBS estimate in normalised coordinates.

    Attributes
    ----------
    X : (12P, H) float array
        Handle matrix: column h stacks handle h's 3x4 transforms of every pose.
    w : (N, H) float array
        Weights.
    """

    X: np.ndarray
    w: np.ndarray


class StageLog:
    """What the stages tell the user and the report besides their values.

    Parameters
    ----------
    progress : callable, optional
        ``progress(stage, message)``.
    problems : list, optional
        If a list, the stage Problems solved are appended to it.
    """

    def __init__(self, progress=None, problems=None):
        self.progress = progress
        self.say = progress or (lambda stage, message: None)
        self.warnings = []
        self.problems = problems

    def _call(self, method, *args):
        f = getattr(self.progress, method, None)
        if f is not None:
            f(*args)
            return True
        return False

    def flush(self):
        """Show the last message now, where the progress object holds it back
        (:meth:`hsis_nlp.progress.Progress.flush`)."""
        self._call("flush")

    def warn(self, stage, message):
        """A warning: into ``report["warnings"]`` and to the progress lines (standing out
        where the progress object has ``warn``, see :class:`hsis_nlp.progress.Progress`)."""
        self.warnings.append(message)
        if not self._call("warn", stage, message):
            self.say(stage, message)

    def count(self, stage, done, total=None, message=None):
        """A stage's counter: ``done`` of ``total`` (None: not known), with a message."""
        if not self._call("count", stage, done, total, message) and message:
            self.say(stage, message)

    def start(self, stage):
        """A stage begins (called by :func:`run_stages`)."""
        self._call("start", stage)

    def finish(self, stage, seconds):
        """A stage ended after ``seconds`` (called by :func:`run_stages`)."""
        self._call("finish", stage, seconds)

    def keep_problem(self, make):
        """Append ``make()`` to the problems solved, when they are kept."""
        if self.problems is not None:
            self.problems.append(make())


def last_fit(values):
    """The last :class:`LbsFit` among the stage values (stage order)."""
    fits = [v for v in values.values() if isinstance(v, LbsFit)]
    if not fits:
        raise HsisError("skin: no stage made an LBS estimate")  # pragma: no cover
    return fits[-1]


#: iterations over which a flat stopped by its budget reports how fast E was still falling
RECENT_ITERATIONS = 10
#: the same for the alternating back-end's full sweeps (its default schedule has 10)
ALS_RECENT_SWEEPS = 5


def recent_decrease(history, n=RECENT_ITERATIONS):
    """Relative decrease of the objective per iteration over the last ``n`` iterations of a
    solver's ``history`` of ``(seconds, objective)``, ``(f_{-n-1} - f_{-1}) / f_{-n-1} / n``,
    and that ``n`` (fewer when the history is shorter); None with fewer than two entries."""
    h = [f for _, f in history[-(n + 1):]]
    if len(h) < 2:
        return None
    return (h[0] - h[-1]) / max(abs(h[0]), 1e-300) / (len(h) - 1), len(h) - 1


# ---------------------------------------------------------------------------
# the stages: (values, options, log) -> (value, report entry)


def per_vertex_stage(values, options, log):
    """Stage 1: per-vertex transformations over each one-ring."""
    inp = values["inputs"]
    N = inp.rest.shape[0]
    adj = one_ring(inp.faces, N)
    pv = per_vertex_transforms(inp.rest_n, inp.poses_n, adj, faces=inp.faces)
    log.say("per-vertex", f"{N} vertices, {int(pv.degenerate.sum())} degenerate rings enlarged")
    return pv, {
        "degenerate_vertices": int(pv.degenerate.sum()),
        "normal_augmented_vertices": int(pv.augmented.sum()),
        "median_ring_residual": float(np.median(pv.residual)),
    }


def closest_flat_stage(values, options, log):
    """Stage 2: the closest (H-1)-flat from the weighted-PCA start; returns its W (12P, H)."""
    inp = values["inputs"]
    # its batched solves, else numpy's; a K-sparse or rigid run needs them later: fail here
    _load_kernels(log, "closest flat",
                  required=options.max_influences is not None or options.rigid)
    flat = closest_flat_problem(inp.rest_n, inp.poses_n, inp.H,
                                initial_flat(values["per_vertex"], inp.H))
    base = options.flat_solver.partition(":")[0]
    fopts = flat_options(options, inp.rest.shape[0], inp.H, 3 * inp.poses.shape[0])
    if base == "alternating":
        # the sweeps of the default schedule (see backends/alternating): a warm-up on a
        # subsample of the vertices, whose E_RMS is the subsample's (said so), then full ones
        from .backends.alternating import DEFAULTS as ALS
        frac = float(fopts.get("warmup_fraction", ALS["warmup_fraction"]))
        n_warm = int(fopts.get("warmup_iter", ALS["warmup_iter"]))
        N = inp.rest.shape[0]
        warm = (0 < frac < 1 and n_warm > 0
                and int(round(frac * N)) >= int(fopts.get("warmup_min_vertices",
                                                          ALS["warmup_min_vertices"])))
        n_full = int(fopts.get("max_iter", ALS["max_iter"])) + (
            0 if warm or not 0 < frac < 1 else int(round(n_warm * frac)))
        total = (n_warm if warm else 0) + n_full

        def cb(it, E):
            where = (f"on the warm-up's {100 * frac:.0f}% of the vertices" if warm and it <= n_warm
                     else "on all vertices")
            log.count("closest flat", it, total, f"E_RMS ~ {inp.e_rms(E):.4f} {where}")
        res = solve(flat, options.flat_solver, fopts, callback=cb)
    elif base == "varpro":
        from .backends.varpro import check_options as varpro_options, chunk_count, mid_size, \
            subsample_size
        vo = varpro_options(fopts)
        N = inp.rest.shape[0]
        n_sub = int(round(float(vo["als_warmup_fraction"]) * N))
        n_chunks = chunk_count(N, inp.H, 3 * inp.poses.shape[0], vo)
        if n_chunks:
            start = (f"{vo['als_warmup_iter']} ALS sweeps on {n_sub} of the {N} vertices, up "
                     f"to {vo['chunk_iter']} L-BFGS iterations on {n_chunks} chunks of about "
                     f"{N // n_chunks} vertices in turn ({vo['chunk_every']} on each)")
        elif subsample_size(N, inp.H, vo):
            n_mid = mid_size(N, inp.H, vo)
            start = (f"{vo['als_warmup_iter']} ALS sweeps and up to {vo['sub_iter']} L-BFGS "
                     f"iterations on {n_sub} of the {N} vertices"
                     + (f", up to {vo['mid_iter']} on {n_mid}" if n_mid else ""))
        elif 0 < n_sub < N and n_sub >= int(vo["warmup_min_vertices"]):
            start = f"{vo['als_warmup_iter']} ALS sweeps on {n_sub} of the {N} vertices"
        else:
            start = "ALS sweeps on all vertices (too few for a subsample)"
        log.say("closest flat", f"varpro ({vo['method']}) on {flat.n} variables: {start}, "
                f"then up to {vo['max_iter']} iterations on all or until optimality < "
                f"{vo['tol']:g} ...")

        def cb(it, E):
            log.count("closest flat", it, int(vo["max_iter"]), f"E_RMS ~ {inp.e_rms(E):.4f}")

        def phase(done, total, E, where):  # the sample's E_RMS, an estimate of all's
            log.count("closest flat", done, total, f"E_RMS ~ {inp.e_rms(E):.4f} {where}")
        res = solve(flat, options.flat_solver, fopts, callback=cb, phase_callback=phase)
    else:
        log.say("closest flat", f"{options.flat_solver} on {flat.n} variables ...")
        res = solve(flat, options.flat_solver, fopts)
    # a budget's stop: how fast E was still falling, so that the user can judge more
    # iterations (the optimality of single iterations jumps about: TUNING.md); the window
    # stays within the last steps, after the history's first entries (the start, the ALS
    # start, the subsample phases, the warm-up's end), which each stand for many
    rate = None
    if res.status is Status.ITERATION_LIMIT and base == "varpro":
        rate = recent_decrease(res.history, min(RECENT_ITERATIONS, res.iterations))
    elif res.status is Status.ITERATION_LIMIT and base == "alternating":
        rate = recent_decrease(res.history, min(ALS_RECENT_SWEEPS, n_full))
    falling = ""
    if rate is not None:
        rate, n_rate = rate
        per = "iteration" if base == "varpro" else "sweep"
        falling = f"; E was still falling by {rate:.1e} per {per} over the last {n_rate}"
    if base == "varpro" and res.status is Status.ITERATION_LIMIT:
        # the iteration budget of the default: said with how far from stationary it stopped
        log.say("closest flat", f"{res.iterations} iterations (the budget; "
                f"--flat-option max_iter=N for more), optimality {res.optimality:.1e} "
                f"(converged below {vo['tol']:g}){falling}")
    elif base == "alternating" and res.status is Status.ITERATION_LIMIT:
        # the sweep budget is the designed stop of ALS (it has no optimality test)
        log.say("closest flat", f"{res.iterations} sweeps (the schedule){falling} "
                f"(--flat-option max_iter=N for more)")
    elif not res.ok:
        log.warn("closest flat", f"closest flat: {res.solver} stopped with status "
                 f"{res.status.value} ({res.message}); continuing from its best point")
    x_flat = res.x if np.isfinite(res.objective) else flat.x0
    # the chart's gauge can be ill-conditioned far from its centre: the stages below
    # work in an orthonormal basis of the same flat
    W = orthonormal_gauge(flat.structure.to_W(x_flat))[0]
    fm = flat.stage_metrics(x_flat)
    entry = {"initial_objective": flat.evaluate(flat.x0), **res.summary(), "e_rms": fm["e_rms"]}
    entry.pop("seconds", None)  # the solver's; the stage's is added by the runner
    if rate is not None:
        entry["recent_decrease"] = rate
    done = (f"all {total} sweeps of the schedule" if base == "alternating"
            and res.status is Status.ITERATION_LIMIT else
            (f"converged in {res.iterations} iterations" if res.iterations
             else "converged in its start (no iteration on all vertices needed)")
            + (" (at the rounding level of E)" if "rounding level" in res.message else "")
            if res.status is Status.SUCCESS else res.status.value)
    if res.optimality is not None:
        done += f" (optimality {res.optimality:.1e})"
    pc = getattr(flat.structure, "last_principal", None)
    if pc is not None and base in ("varpro", "alternating"):
        done += (f", on {pc.U.shape[1]} of the poses' {pc.U.shape[0]} coordinates (principal "
                 "directions; the others hold almost none of the energy)")
    log.say("closest flat", f"{done}, flat E_RMS "
            f"{fm['e_rms']:.4f} on all vertices (no rig on this flat does better)")
    log.keep_problem(lambda: flat)
    return W, entry


def mves_stage(values, options, log):
    """Stage 3: the minimum-volume simplex enclosing the flat coordinates; an LbsFit."""
    inp = values["inputs"]
    W = values["closest_flat"]
    H = inp.H
    z, _ = flat_coordinates(W, inp.vb, inp.Y)
    solves = []  # every solve of every round, both back-ends
    limit = options.mves_time_limit
    deadline = None if limit is None else time.perf_counter() + limit
    simplex = enclosing_simplex(
        z, lambda prob, x0, loose, lam_g0: _mves_round(prob, x0, loose, lam_g0,
                                                       options.mves_rounds, options.mves_options,
                                                       solves, deadline),
        outlier_fraction=options.outlier_fraction, seed=options.seed, max_time=limit,
        # barrier rounds: every facet of a point (fewer rounds; an iteration costs mostly
        # the factorisation, of a size fixed by H); IPOPT's rounds, which pay per
        # constraint, the near facets only (TUNING.md)
        whole_points=options.mves_rounds == "barrier",
        progress=lambda m: log.count("mves", None, None, m),
    )
    if not simplex.complete:
        log.warn("mves", f"mves: {simplex.message}")
    last = simplex.results[-1]
    # the last solve is the strict final one only when every point was enclosed; after the
    # time limit it may be a capped growing round, and the time-limit warning says it all
    if simplex.complete and not last.ok:
        log.warn("mves", f"mves: {last.solver} stopped with status {last.status.value} "
                 f"({last.message})")
    # the convergence of the last solve, stated: its solver's own stopping test
    final = (f"last solve {last.solver} {last.status.value} ({last.message})"
             if simplex.complete else "")
    log.say("mves", f"{simplex.message}, {final + ', ' if final else ''}log volume "
            f"{-np.linalg.slogdet(simplex.A)[1]:.4f}")
    S = np.column_stack([np.ones(H), simplex.corners])  # (H, H): [1, s_h]
    entry = {
        "rounds": len(simplex.results),
        "complete": bool(simplex.complete),
        "message": simplex.message,
        "working_set": int(simplex.working_set.size),
        "constraints": simplex.constraints,
        "excluded": int(simplex.excluded.size),
        "status": last.status.value,
        "final_solver": last.solver,
        "final_message": last.message,
        **({} if last.optimality is None else {"optimality": float(last.optimality)}),
        "round_solver": options.mves_rounds,
        "iterations": int(sum(r.iterations for r in solves)),
        "ipopt_solves": sum(r.solver == "ipopt" for r in solves),
        "ipopt_iterations": int(sum(r.iterations for r in solves if r.solver == "ipopt")),
        "barrier_iterations": int(sum(r.iterations for r in solves if r.solver == "barrier")),
        "log_volume": float(-np.linalg.slogdet(simplex.A)[1]),
        "min_barycentric": float(simplex.weights.min()),
    }

    def problem():
        from .stages.mves import mves_problem
        return mves_problem(z)
    log.keep_problem(problem)
    return LbsFit(W @ S.T, simplex.weights), entry


def weights_stage(values, options, log):
    """Stage 4: the least-squares weights on the simplex for the handles found."""
    inp = values["inputs"]
    fit = last_fit(values)
    # from per-vertex Gram terms, a block of vertices at a time: no (N, 3P, H) array
    w, sweeps, conv, E4 = solve_weights_lbs(fit.X, inp.vb, inp.Y, w0=fit.w)
    log.say("weights", f"{sweeps} active-set sweeps, E_RMS ~ {inp.e_rms(E4):.4f}")

    def problem():
        from .stages.weights import weights_problem
        return weights_problem(inp.rest_n, inp.poses_n, fit.X, w0=fit.w)
    log.keep_problem(problem)
    return LbsFit(fit.X, w), {"sweeps": int(sweeps), "converged": bool(conv.all()),
                              "energy": E4}


def refine_stage(values, options, log):
    """Stage 5: alternating refinement of handles and weights (skipped with ``refine=False``)."""
    if not options.refine:
        return None, None
    inp = values["inputs"]
    fit = last_fit(values)
    X, w, hist = refine_fit(
        inp.vb, inp.Y, fit.X, fit.w, tol=options.refine_tol, max_iter=options.refine_max_iter,
        progress=lambda it, E: log.count("refine", it, options.refine_max_iter,
                                         f"E_RMS {inp.e_rms(E):.4f} (stops when an iteration "
                                         f"gains < {options.refine_tol:g})"),
    )
    if len(hist) == 1:  # the first iteration did not lower E (an exact fit, to round-off)
        log.say("refine", f"E_RMS {inp.e_rms(hist[0]):.4f}: no iteration lowered it")
    return LbsFit(X, w), {"iterations": len(hist) - 1, "initial_energy": hist[0],
                          "energy": hist[-1]}


def shippable_stage(values, options, log):
    """K-sparse weights and rigid or affine handles from the dense rig (``max_influences``,
    ``rigid``; skipped when neither is asked for)."""
    if options.max_influences is None and not options.rigid:
        return None, None
    from .stages.shippable import shippable_rig

    inp = values["inputs"]
    fit = last_fit(values)
    H = fit.w.shape[1]
    K = H if options.max_influences is None else min(int(options.max_influences), H)
    kind = "rigid" if options.rigid else "affine"
    if options.max_influences is not None and options.max_influences >= H and not options.rigid:
        log.warn("shippable", f"max_influences {options.max_influences} is not fewer than the "
                 f"{H} handles: every vertex may use all {H}, so the rig is dense, from the "
                 "shippable rigs' flat; leave out max_influences (--max-influences) for the "
                 "dense default, whose flat is lower")
    log.say("shippable", f"at most {K} influences, {kind} handles")
    _load_kernels(log)
    max_iter = options.shippable_max_iter
    if max_iter is None:
        max_iter = SHIPPABLE_MAX_ITER[kind]
    warmup_iter = options.shippable_warmup_iter
    if warmup_iter is None:
        warmup_iter = SHIPPABLE_WARMUP_ITER[kind]
    res = shippable_rig(
        inp.vb, inp.Y, fit.X, fit.w, K, rigid=options.rigid, tol=options.shippable_tol,
        max_iter=max_iter,
        warmup_iter=warmup_iter,
        progress=lambda it, E: log.say("shippable", f"iteration {it}: E_RMS ~ "
                                       f"{inp.e_rms(E):.4f}") if it % 5 == 0 else None)

    def weights_problem():
        from .stages.sparse_weights import sparse_weights_problem
        u = np.take_along_axis(res.weights, res.support, axis=1)
        return sparse_weights_problem(inp.rest_n, inp.poses_n, res.handles, res.support, w0=u)
    log.keep_problem(weights_problem)
    if options.rigid:
        def handles_problem():
            from .stages.rigid_handles import rigid_handles_problem
            return rigid_handles_problem(inp.rest_n, inp.poses_n, res.weights, res.handles)
        log.keep_problem(handles_problem)
    return LbsFit(res.handles, res.weights), {
        "max_influences": K, "handles": kind, "iterations": len(res.history) - 1,
        "max_iter": max_iter, "warmup_iter": warmup_iter,
        "initial_energy": res.history[0], "energy": res.history[-1],
        "e_rms_history": [float(inp.e_rms(E)) for E in res.history]}


#: the stages of :func:`skin`, in order: (name in the report, function)
STAGES = (
    ("per_vertex", per_vertex_stage),
    ("closest_flat", closest_flat_stage),
    ("mves", mves_stage),
    ("weights", weights_stage),
    ("refine", refine_stage),
    ("shippable", shippable_stage),
)


def run_stages(inputs, options, log, stages=STAGES):
    """Run ``stages`` in order; their values and report entries (with each stage's seconds).

    Returns
    -------
    values : dict
        ``"inputs"`` and each stage's value, by name, in order.
    entries : dict
        Each stage's report entry (stages that returned None have none).
    """
    values, entries = {"inputs": inputs}, {}
    for name, stage in stages:
        t = time.perf_counter()
        log.start(name)
        value, entry = stage(values, options, log)
        values[name] = value
        if entry is not None:
            entries[name] = {**entry, "seconds": time.perf_counter() - t}
            log.finish(name, entries[name]["seconds"])
    return values, entries


def choose_handles(inputs, options, log, target_e_rms):
    """The smallest H whose closest flat reaches ``target_e_rms``, by the flat's error alone.

    The closest flat's E_RMS bounds every rig whose handles lie on that flat
    (section 3 of DESIGN.md), and it falls as H grows; so H is searched on
    that number only (stage 1 once, stage 2 per H tried; no simplex): H =
    2, 4, 8, ... until a flat reaches the target, then bisection between the
    last H that did not and the first that did.

    Parameters
    ----------
    inputs : SkinInputs
        The checked animation (its ``H`` is ignored).
    options : SkinOptions
        Flat solver and options used for every H tried.
    log : StageLog
    target_e_rms : float
        E_RMS to reach, in thousandths of half the rest bounding-box diagonal.

    Returns
    -------
    H : int
        The smallest H tried whose flat E_RMS is at most the target (the
        largest allowed H, with a warning, if none is).
    tried : dict
        ``{H: flat E_RMS}`` of every H tried, in the order tried.
    """
    N, P = inputs.rest.shape[0], inputs.poses.shape[0]
    h_max = min(N, 3 * P)
    pv, _ = per_vertex_stage({"inputs": inputs}, options, log)
    tried = {}
    quiet = StageLog(None, None)

    def flat_e(h):
        if h not in tried:
            values = {"inputs": dataclasses.replace(inputs, H=h), "per_vertex": pv}
            _, entry = closest_flat_stage(values, options, quiet)
            tried[h] = float(entry["e_rms"])
            log.say("handles", f"H={h}: flat E_RMS {tried[h]:.4f} "
                    f"{'reaches' if tried[h] <= target_e_rms else 'is above'} the target "
                    f"{target_e_rms:g}")
        return tried[h]

    lo, hi = 1, None  # lo: largest H known not to reach; hi: smallest known to reach
    h = 2
    while hi is None:
        if flat_e(h) <= target_e_rms:
            hi = h
        else:
            lo = h
            if h == h_max:
                break
            h = min(2 * h, h_max)
    if hi is None:
        log.warn("handles", f"handles: no H up to {h_max} (at most min(N, 3P)) has a flat "
                 f"E_RMS <= {target_e_rms:g} (H={h_max}: {tried[h_max]:.4f}); using H={h_max}")
        return h_max, tried
    while hi - lo > 1:
        mid = (lo + hi) // 2
        if flat_e(mid) <= target_e_rms:
            hi = mid
        else:
            lo = mid
    return hi, tried


def skin(animation, faces=None, poses=None, handles=10, *, progress=None, problems_out=None,
         blas_threads=1, target_e_rms=None, **options):
    """Inverse LBS: recover a rig with ``handles`` affine handles from an animation.

    ``skin(anim, handles=10)`` with ``anim = load_animation(rest_file, poses)``,
    or ``skin(rest, faces, poses, handles=10)`` with the arrays in the same
    order as :func:`~hsis_nlp.mesh.load_animation` returns them. (The old
    order ``skin(rest, poses, faces)`` still works, with a
    DeprecationWarning; :func:`~hsis_nlp.mesh.animation_arrays`.)

    Parameters
    ----------
    animation : Animation, or (N, 3) float array
        A loaded animation (``rest``, ``faces``, ``poses``), or the rest
        positions.
    faces : (F, 3) int array, optional
        With rest positions: the triangles of the rest mesh (for the one-ring).
    poses : (P, N, 3) float array, optional
        With rest positions: the deformed positions, same vertex order.
    handles : int or "auto"
        Number of handles H; ``"auto"``: the smallest H whose rig reaches
        ``target_e_rms``, searched with the closest flat's E_RMS
        (:func:`choose_handles`); if the rig of that H misses the target,
        H + 1 is tried (at most twice). ``report["auto_handles"]`` lists the
        H tried and their flat E_RMS.
    target_e_rms : float, optional
        With ``handles="auto"``: the E_RMS to reach (thousandths of half the
        rest bounding-box diagonal).
    progress : callable, optional
        ``progress(stage, message)``.
    problems_out : list, optional
        If a list, the stage Problems solved are appended to it (for saving).
    blas_threads : int or None
        BLAS threads while skinning (:func:`hsis_nlp.threads.limited_threads`;
        one by default: the products here are small and many, see TUNING.md).
        None leaves BLAS alone. The C kernels' vertex loops run on OpenMP's
        threads (``OMP_NUM_THREADS``, default one per core), which this does
        not limit.
    **options
        The fields of :class:`SkinOptions`:

        refine : bool
            Run Stage 5 (alternating refinement); False gives the plain HSIS
            pipeline.
        flat_solver : str, optional
            Back-end of the closest-flat NLP: ``"varpro"``, ``"alternating"``,
            ``"ipopt"`` or ``"nlopt:..."``. Default (None): ``"varpro"`` for a
            dense rig, ``"alternating"`` for a K-sparse or rigid one
            (:data:`DENSE_FLAT_SOLVER`, :data:`SHIPPABLE_FLAT_SOLVER`, chosen by
            measurement).
        flat_options, mves_options : dict, optional
            Options of those back-ends.
        outlier_fraction : float
            Robust MVES: fraction of points discarded before enclosing (0 =
            hard).
        refine_tol, refine_max_iter : float, int
            Stopping rule of Stage 5.
        seed : int
            Seed of the MVES working-set directions (the result is
            deterministic).
        mves_time_limit : float or None
            Seconds after which the MVES starts no new working-set round;
            points still outside are then enclosed by enlarging the simplex
            (exact weights, not the minimum volume; reported as a warning).
        mves_rounds : str
            Solver of the MVES rounds that grow the working set:
            ``"barrier"`` (default; the structured barrier back-end, also
            for the final rounds; IPOPT finishes a final round from its
            point when it stops short of its tolerance) or ``"ipopt"``
            (IPOPT throughout, loose while growing). The report's
            ``final_solver``, ``final_message`` (and ``optimality``, the
            barrier's KKT error) say how the last solve ended.
        max_influences : int or None
            At most this many non-zero weights per vertex (4 for glTF and
            game engines), found jointly with the handles from the dense rig
            (``hsis_nlp.stages.shippable``); None keeps the dense weights.
        rigid : bool
            Handles that are a rotation (det +1) and a translation per pose
            (SSDR's Procrustes update, alternated with the weights).
        shippable_tol, shippable_max_iter : float, int or None
            Stopping rule of that alternation (iterations on every vertex;
            None: :data:`SHIPPABLE_MAX_ITER` of the handle kind).
        shippable_warmup_iter : int or None
            Its iterations on a random quarter of the vertices first (None:
            :data:`SHIPPABLE_WARMUP_ITER` of the handle kind).

    Returns
    -------
    rig : Rig
        In the input's units.
    report : dict
        JSON-ready: per-stage seconds, objectives, solver statuses, E_RMS, max
        error, flat lower bound, compression ratio, options and versions.
    """
    rest, faces, poses = animation_arrays(animation, faces, poses, "skin")
    _check_call(progress, problems_out, blas_threads)
    if isinstance(handles, str) and handles == "auto":
        if target_e_rms is None or not np.isfinite(float(target_e_rms)) or target_e_rms <= 0:
            raise HsisError(f"target_e_rms: handles='auto' needs a target E_RMS > 0 (e.g. 1.0), "
                            f"got {target_e_rms!r}")
        return _skin_auto(rest, faces, poses, float(target_e_rms), progress=progress,
                          problems_out=problems_out, blas_threads=blas_threads, **options)
    if target_e_rms is not None:
        raise HsisError(f"target_e_rms: only with handles='auto' (got handles={handles!r}); "
                        "give handles='auto' or leave target_e_rms out")
    if isinstance(handles, str):
        raise HsisError(f"handles: expected an integer >= 2 or 'auto', got {handles!r}")
    opts = skin_options(handles=handles, **options)
    with limited_threads(blas_threads), shown_warnings() as shown:
        t_all = time.perf_counter()
        inputs = SkinInputs.of(rest, poses, faces, opts.handles)
        log = StageLog(progress, problems_out)
        P, N, _ = inputs.poses.shape
        check_outlier_fraction(N, inputs.H, opts.outlier_fraction)
        too_big = memory_warning(N, P, inputs.H)
        if too_big:  # before any work: the user can stop it now
            log.warn("memory", too_big)
        else:
            log.say("memory", f"about {estimate_peak_mib(N, P, inputs.H):,.0f} MiB estimated")
        values, entries = run_stages(inputs, opts, log)
        fit = last_fit(values)
        P = inputs.poses.shape[0]
        transforms = transforms_to_input_units(_transforms(fit.X, P), inputs.centre,
                                               inputs.scale)
        rig = Rig(fit.w, transforms, metadata={
            "method": "hsis_nlp", "version": __version__, "handles": inputs.H,
            "refine": bool(opts.refine),
            "influences": int(rig_influences(fit.w)),
            "handle_kind": "rigid" if opts.rigid else "affine",
        })
        ev = evaluate(inputs.rest, inputs.poses, rig)
        report = _report(inputs, opts, entries, log, ev, time.perf_counter() - t_all)
        # every warning shown while skinning is in the report too
        report["warnings"] = merge(report["warnings"], shown)
        if isinstance(report.get("summary"), dict):
            report["summary"]["warnings"] = list(report["warnings"])
        return rig, report


def _load_kernels(log, stage="shippable", required=True):
    """Load (or, the first time, compile) the C kernels (:mod:`hsis_nlp.stages.kernels`),
    saying so first when they have to be compiled (a few seconds); with ``required``
    False, a failure leaves the callers their numpy code."""
    from .stages import kernels

    if kernels.would_compile():
        log.say(stage, "compiling the C kernels (a few seconds, once after an install or "
                "upgrade; cached under $HSIS_CACHE or ~/.cache/hsis_nlp)")
        log.flush()
    if required:
        kernels.load()
    elif kernels.available() is None and kernels.compiled.compiler() is not None:
        log.say(stage, f"numpy in place of the C kernels ({kernels._failed})")


def _skin_auto(rest, faces, poses, target, progress, problems_out, blas_threads, **options):
    """skin(handles="auto"): :func:`choose_handles`, then skin with that H (H + 1 if missed)."""
    opts = skin_options(handles=2, **options)
    t0 = time.perf_counter()
    with limited_threads(blas_threads):
        inputs = SkinInputs.of(rest, poses, faces, 2)
        check_outlier_fraction(inputs.rest.shape[0], 2, opts.outlier_fraction)
        log = StageLog(progress, None)
        H, tried = choose_handles(inputs, opts, log, target)
    search = time.perf_counter() - t0
    h_max = min(inputs.rest.shape[0], 3 * inputs.poses.shape[0])
    runs = {}
    for attempt in range(3):
        rig, report = skin(rest, faces, poses, handles=H, progress=progress,
                           problems_out=problems_out, blas_threads=blas_threads, **options)
        runs[str(H)] = report["e_rms"]
        if report["e_rms"] <= target or H >= h_max or attempt == 2:
            break
        if progress:
            progress("handles", f"H={H}: E_RMS {report['e_rms']:.4f} misses the target "
                     f"{target:g}; trying H={H + 1}")
        H += 1
    report["warnings"] = log.warnings + report["warnings"]
    if report["e_rms"] > target:
        report["warnings"].append(f"handles: the rig with H={H} has E_RMS {report['e_rms']:.4f}, "
                                  f"above the target {target:g}")
    report["auto_handles"] = {
        "target_e_rms": target, "chosen": H,
        "flat_e_rms": {str(h): e for h, e in tried.items()},
        "rig_e_rms": runs, "search_seconds": search,
        "means": "H tried by the closest flat's E_RMS (a bound for rigs on that flat), then "
                 "the smallest H that reached the target skinned in full",
    }
    report["seconds"] = time.perf_counter() - t0
    summary = report_summary({k: v for k, v in report.items() if k != "summary"})
    summary["seconds"]["choosing H"] = round(search, 3)
    summary["handles_chosen"] = (f"H={H}, the smallest whose flat reaches E_RMS {target:g} "
                                 f"(H tried: {', '.join(f'{h}: {e:.4f}' for h, e in tried.items())})")
    return rig, {"summary": summary, **{k: v for k, v in report.items() if k != "summary"}}


#: the unit of E_RMS and of every distance in the report
UNIT = "thousandths of half the rest bounding-box diagonal"


def report_summary(report):
    """The part of a report a person reads first (``report["summary"]``).

    Parameters
    ----------
    report : dict
        A :func:`skin` report.

    Returns
    -------
    dict
        ``result`` (one sentence), ``e_rms``, ``max_distance``, ``unit``,
        ``flat_e_rms`` (and what it means), ``handles``, ``handle_kind``
        (rigid or affine), ``influences`` (most weights of a vertex),
        ``vertices``, ``poses``, ``seconds`` (per stage and in total),
        ``warnings``, ``version``; :mod:`hsis_nlp.cli` adds ``inputs`` and
        ``command`` (the command line that reproduces it).
    """
    o = report["options"]
    kind = "rigid" if o.get("rigid") else "affine"
    return {
        "result": (f"{report['n_handles']} {kind} handles, at most "
                   f"{report['weights_per_vertex']} influences per vertex: E_RMS "
                   f"{report['e_rms']:.4f}, max distance {report['max_distance']:.4f} ({UNIT})"),
        "e_rms": report["e_rms"],
        "max_distance": report["max_distance"],
        "unit": UNIT,
        "flat_e_rms": report["flat_lower_bound_e_rms"],
        "flat_e_rms_means": ("E_RMS of the closest flat found (stage 2): a rig whose handles "
                             "lie on that flat cannot do better; refinement may go a little "
                             "below it by leaving the flat"),
        "handles": report["n_handles"],
        "handle_kind": kind,
        "influences": report["weights_per_vertex"],
        "vertices": report["n_vertices"],
        "poses": report["n_poses"],
        "seconds": {**{k: round(v["seconds"], 3) for k, v in report["stages"].items()},
                    "total": round(report["seconds"], 3)},
        "warnings": list(report["warnings"]),
        "version": report["versions"]["hsis_nlp"],
    }


def _report(inputs, opts, entries, log, ev, seconds):
    P, N, _ = inputs.poses.shape
    # solver internals under their stage
    if "closest_flat" in entries:
        entries["closest_flat"]["solver_options"] = flat_options(opts, N, inputs.H, 3 * P)
    if "mves" in entries:
        entries["mves"]["solver_options"] = {
            "ipopt": {**MVES_IPOPT, **(opts.mves_options or {})},
            "barrier": ({"growing": MVES_BARRIER_LOOSE, "warm": MVES_BARRIER_WARM,
                         "final": MVES_BARRIER_FINAL} if opts.mves_rounds == "barrier" else None),
        }
    report = {
        "n_vertices": N, "n_poses": P, "n_handles": inputs.H,
        "warnings": log.warnings,
        "flat_lower_bound_e_rms": entries["closest_flat"]["e_rms"],
        "e_rms": ev["e_rms"],
        "max_distance": ev["max_distance"],
        "kg_distortion": ev["kg_distortion"],
        "compression_ratio": ev["compression_ratio"],
        "weights_per_vertex": ev["weights_per_vertex"],
        "per_pose_e_rms": ev["per_pose"],
        "seconds": seconds,
        "options": {
            "handles": inputs.H, "refine": bool(opts.refine), "flat_solver": opts.flat_solver,
            "flat_options": opts.flat_options or {},
            "mves_options": opts.mves_options or {},
            "outlier_fraction": opts.outlier_fraction, "refine_tol": opts.refine_tol,
            "refine_max_iter": opts.refine_max_iter, "seed": opts.seed,
            "mves_time_limit": opts.mves_time_limit, "mves_rounds": opts.mves_rounds,
            "max_influences": opts.max_influences, "rigid": bool(opts.rigid),
            "shippable_tol": opts.shippable_tol, "shippable_max_iter": opts.shippable_max_iter,
            "shippable_warmup_iter": opts.shippable_warmup_iter,
        },
        "stages": entries,
        "versions": versions(),
    }
    return {"summary": report_summary(report), **report}


def rig_influences(w):
    """Most non-zero weights of a vertex: (N, H) weights -> int."""
    return int((np.asarray(w) > 0).sum(axis=1).max())


def _transforms(X, P):
    """Handle matrix (12P, H) -> (P, H, 3, 4) transforms."""
    H = X.shape[1]
    return X.T.reshape(H, P, 3, 4).transpose(1, 0, 2, 3)


def _mves_round(prob, x0, loose, lam_g0, rounds, user_options, log, deadline=None):
    """One MVES working-set solve (the ``solve`` of :func:`enclosing_simplex`).

    With ``rounds="barrier"``: the barrier back-end solves the round (loosely
    while the set grows); a strict round it solves to its KKT tolerance is
    returned as it is, one it stops short of (its iteration or time limit:
    its iterates are strictly feasible) goes on to IPOPT from the barrier's
    point and multipliers, and IPOPT's result is returned; if the barrier
    fails, IPOPT solves the round from ``x0`` as it would without it.
    ``log`` collects every Result. With a ``deadline``
    (``time.perf_counter()`` seconds) each solve gets the time left, but at
    least a second: a round started before the MVES time limit cannot run
    far beyond it (see TUNING.md).
    """
    def time_left(solver):
        if deadline is None:
            return {}
        return {time_option(solver): max(deadline - time.perf_counter(), 1.0)}

    limit = time_left("barrier")
    ipopt = {**MVES_IPOPT, **(MVES_LOOSE if loose else {}),
             **(MVES_WARM if lam_g0 is not None else MVES_FIRST), **(user_options or {})}
    if rounds == "barrier":
        bopts = ({**MVES_BARRIER_LOOSE, **(MVES_BARRIER_WARM if lam_g0 is not None else {})}
                 if loose else MVES_BARRIER_FINAL)
        bopts = {**bopts, **limit}
        rb = solve(prob, "barrier", bopts, x0=x0, lam_g0=lam_g0)
        log.append(rb)
        # its iterates are strictly feasible: a point cut by a limit is a usable start
        usable = (rb.status in (Status.SUCCESS, Status.ITERATION_LIMIT, Status.TIME_LIMIT)
                  and np.isfinite(rb.objective) and rb.constraint_violation <= BARRIER_FEASIBLE)
        if usable and (loose or rb.status is Status.SUCCESS):
            # a final round the barrier solved to its KKT tolerance needs no second solver
            # (IPOPT agreed within 2-5 iterations at 2.6-4.5 s a call at H = 30, TUNING.md)
            return rb
        if usable:
            x0, lam_g0 = rb.x, rb.multipliers["lam_g"]
            ipopt = {**MVES_IPOPT, **MVES_WARM, **(user_options or {})}
    for key, seconds in time_left("ipopt").items():
        ipopt.setdefault(key, seconds)
    r = solve(prob, "ipopt", ipopt, x0=x0, lam_g0=lam_g0)
    log.append(r)
    return r
