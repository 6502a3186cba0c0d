"""Saved problem files: a JSON manifest beside an NPZ of the builder's inputs.

A problem file is solver-agnostic. ``NAME.json`` (the manifest) says which
stage builder made the problem and with which options; ``NAME.npz`` holds
the builder's input arrays (``problem.inputs``, stored as ``inputs.KEY``)
and the initial point (``x0``). Loading re-runs the builder on the stored
arrays, so the CasADi expressions are rebuilt by the code that reads them,
never unpickled. The manifest::

    {
      "format": "hsis_nlp.problem",
      "format_version": 1,
      "stage": "closest_flat",
      "name": "...",
      "options": {... builder options ...},
      "npz": "NAME.npz",
      "arrays": {"inputs.rest": {"shape": [N, 3], "dtype": "float64",
                                 "sha256": "..."}, ..., "x0": {...}},
      "size": {"n": ..., "m": ..., "equalities": ...},
      "recommended_options": {"ipopt": {"hessian_approximation": "limited-memory"}},
      "reference": {"objective": f, "objective_tol": t,
                    "e_rms": e, "e_rms_tol": te, "solver": "...", "status": "..."},
      "provenance": {"created": "...", "hsis_nlp": "...", ...}
    }

``recommended_options`` are the back-end options the problem recommends
(``problem.recommended_options``; applied by ``hsis solve``, ``hsis compare``
and :func:`hsis_nlp.backends.solve` unless the user sets them). A manifest
written before they were declared has none: the rebuilt problem then keeps
what its stage's builder recommends for it (the closest flat: by its size).

The checksum of an array is the SHA-256 of ``"<dtype>|<shape>|"`` followed
by its C-ordered bytes (:func:`array_sha256`). NPZ files are read with
``allow_pickle=False``: no pickle anywhere.

A *recipe* (``"format": "hsis_nlp.recipe"``) names a shared dataset and H
instead of holding arrays; :func:`load_problem` compiles it on demand into a
problem file in the cache folder (:func:`cache_dir`) and loads that.
"""

import datetime
import hashlib
import importlib
import json
import os
import re
import zipfile
import zlib
from pathlib import Path

import numpy as np

from . import __version__
from .errors import HsisError, ProblemError
from .jsonable import NotJSON, jsonable
from .normalised import normalise_animation
from .output import atomic_open, cache_folder, check_folder
from .problem import check_recommended
from .versions import versions

#: the manifest format this module writes (and the only one it reads)
FORMAT_VERSION = 1
FORMAT = "hsis_nlp.problem"
RECIPE_FORMAT = "hsis_nlp.recipe"
RECIPE_VERSION = 1

#: stage name -> "module:function" of its builder, ``builder(**inputs, **options)``
BUILDERS = {
    "closest_flat": "hsis_nlp.stages.closest_flat:closest_flat_problem",
    "mves": "hsis_nlp.stages.mves:mves_problem",
    "weights": "hsis_nlp.stages.weights:weights_problem",
    "sparse_weights": "hsis_nlp.stages.sparse_weights:sparse_weights_problem",
    "rigid_handles": "hsis_nlp.stages.rigid_handles:rigid_handles_problem",
}

_INPUT_PREFIX = "inputs."

#: default reference tolerances: ``rtol * |value| + atol``
OBJECTIVE_RTOL, OBJECTIVE_ATOL = 1e-6, 1e-10
E_RMS_RTOL, E_RMS_ATOL = 1e-4, 1e-6
#: a result reaches a reference only at a point feasible to this (max-norm violation)
FEASIBILITY_TOL = 1e-6


def register_builder(stage, builder):
    """Register (or replace) the builder of a stage.

    Parameters
    ----------
    stage : str
        The ``problem.stage`` it builds.
    builder : callable or str
        ``builder(**inputs, **options) -> Problem``, or ``"module:function"``.
    """
    BUILDERS[str(stage)] = builder


def get_builder(stage):
    """The builder function of ``stage``.

    Raises
    ------
    ProblemError
        Unknown stage, or a builder that cannot be imported.
    """
    if stage not in BUILDERS:
        raise ProblemError(
            f"problem file: unknown stage {stage!r}; this hsis_nlp builds "
            f"{', '.join(sorted(BUILDERS))} (a newer hsis_nlp may know this stage)"
        )
    b = BUILDERS[stage]
    if callable(b):
        return b
    mod, _, fun = b.partition(":")
    try:
        return getattr(importlib.import_module(mod), fun)
    except (ImportError, AttributeError) as exc:
        raise ProblemError(
            f"problem file: the builder of stage {stage!r} ({b}) is not available: {exc}"
        ) from exc


def array_sha256(a):
    """SHA-256 of an array's dtype, shape and C-ordered bytes.

    Parameters
    ----------
    a : (...) array
        Any non-object array, of any shape.

    Returns
    -------
    str
        Hex digest.
    """
    a = np.ascontiguousarray(a)
    h = hashlib.sha256(f"{a.dtype.str}|{list(a.shape)}|".encode())
    h.update(a.tobytes())
    return h.hexdigest()


def _jsonable(v, where):
    try:
        return jsonable(v, strict=True)
    except NotJSON as exc:
        raise ProblemError(
            f"save_problem: {where} holds a {type(exc.value).__name__} ({exc.value!r}), which "
            "is not JSON data; builder options must be numbers, strings, booleans, lists or "
            "dicts"
        ) from None


def _paths(path):
    """(manifest, npz) paths of a stem, a ``.json`` or a ``.npz`` path."""
    p = Path(path)
    if p.suffix in (".json", ".npz"):
        p = p.with_suffix("")
    return p.with_name(p.name + ".json"), p.with_name(p.name + ".npz")


def _safe_name(s):
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", str(s)).strip("_.") or "problem"


def problem_stem(stage, name=None):
    """The file stem :func:`save_problem` gives a problem saved into a directory."""
    return _safe_name(f"{stage}-{name}" if name else stage)


def reference_from(problem, result, objective_tol=None, e_rms_tol=None):
    """A manifest reference made from a (well-converged) Result.

    Parameters
    ----------
    problem : Problem
    result : Result
    objective_tol, e_rms_tol : float, optional
        Absolute tolerances; default ``rtol * |value| + atol`` with
        :data:`OBJECTIVE_RTOL`, :data:`OBJECTIVE_ATOL`, :data:`E_RMS_RTOL`,
        :data:`E_RMS_ATOL`.

    Returns
    -------
    dict
    """
    f = problem.evaluate(result.x)
    ref = {
        "objective": f,
        "objective_tol": float(objective_tol if objective_tol is not None
                               else OBJECTIVE_RTOL * abs(f) + OBJECTIVE_ATOL),
        "constraint_violation": problem.constraint_violation(result.x),
        "solver": result.solver,
        "status": getattr(result.status, "value", str(result.status)),
        "options": result.summary()["options"],
    }
    e = problem.stage_metrics(result.x).get("e_rms")
    if e is not None:
        ref["e_rms"] = float(e)
        ref["e_rms_tol"] = float(e_rms_tol if e_rms_tol is not None
                                 else E_RMS_RTOL * abs(e) + E_RMS_ATOL)
    return ref


def save_problem(path, problem, reference=None, provenance=None):
    """Write ``problem`` as a manifest ``STEM.json`` and arrays ``STEM.npz``.

    Parameters
    ----------
    path : str or os.PathLike
        A stem (``problems/flat``; a ``.json`` or ``.npz`` suffix is dropped)
        or an existing directory (the stem is then the problem's stage and
        name, e.g. ``DIR/closest_flat-H_4``).
    problem : Problem
        Made by a registered builder (:data:`BUILDERS`): its ``inputs`` and
        ``options`` must rebuild it.
    reference : Result or dict, optional
        A Result (turned into a reference by :func:`reference_from`) or a
        dict with ``objective`` and ``objective_tol`` (and optionally
        ``e_rms``, ``e_rms_tol``, ``solver``).
    provenance : dict, optional
        Where the problem came from (generator, seed, dataset ...); the
        creation time and library versions are added.

    Returns
    -------
    pathlib.Path
        The manifest path.
    """
    from .problem import Problem

    if not isinstance(problem, Problem):
        raise ProblemError(f"save_problem: expected a Problem, got {type(problem).__name__}")
    if problem.stage not in BUILDERS:
        raise ProblemError(
            f"save_problem: stage {problem.stage!r} has no registered builder "
            f"(known: {', '.join(sorted(BUILDERS))}); register_builder() it first"
        )
    if not str(path).strip():
        raise ProblemError("save_problem: got an empty path; give a stem such as "
                           "problems/flat, or a folder")
    if provenance is not None and not isinstance(provenance, dict):
        raise ProblemError(f"save_problem: provenance must be a dict, got {provenance!r}")
    p = Path(path)
    if p.is_dir():
        stem = problem_stem(problem.stage, problem.name)
        p = p / stem
    manifest_path, npz_path = _paths(p)
    arrays = {}
    for k, v in problem.inputs.items():
        a = np.asarray(v)
        if a.dtype == object or a.dtype.kind not in "biuf":
            raise ProblemError(
                f"save_problem: input {k!r} has dtype {a.dtype}; only numeric arrays are "
                "stored (no object arrays, no pickle)"
            )
        arrays[_INPUT_PREFIX + k] = a
    arrays["x0"] = np.asarray(problem.x0, dtype=float)
    if reference is not None and not isinstance(reference, dict):
        reference = reference_from(problem, reference)
    if reference is not None:
        if "objective" not in reference:
            raise ProblemError("save_problem: reference needs an 'objective' entry")
        reference = dict(reference)
        reference.setdefault(
            "objective_tol", OBJECTIVE_RTOL * abs(float(reference["objective"])) + OBJECTIVE_ATOL
        )
        if "e_rms" in reference:
            reference.setdefault(
                "e_rms_tol", E_RMS_RTOL * abs(float(reference["e_rms"])) + E_RMS_ATOL
            )
    prov = {
        "created": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        **versions(),
    }
    prov.update(provenance or {})
    manifest = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "stage": problem.stage,
        "name": problem.name,
        "options": _jsonable(problem.options, "problem.options"),
        "npz": npz_path.name,
        "arrays": {
            k: {"shape": list(a.shape), "dtype": a.dtype.str, "sha256": array_sha256(a)}
            for k, a in arrays.items()
        },
        "size": {"n": problem.n, "m": problem.m, "equalities": problem.n_equalities},
        "recommended_options": _jsonable(problem.recommended_options or {},
                                         "problem.recommended_options"),
        "reference": _jsonable(reference, "reference"),
        "provenance": _jsonable(prov, "provenance"),
    }
    try:  # the manifest's text first: a value JSON cannot hold stops it before any file
        text = _dumps(manifest) + "\n"
    except ValueError as exc:
        raise ProblemError(f"save_problem: the manifest cannot be written as JSON ({exc}); "
                           "check the reference and provenance for NaN or Inf") from None
    check_folder(manifest_path.parent, "save_problem")
    manifest_path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_open(npz_path, "wb", error=ProblemError) as f:
        np.savez_compressed(f, **arrays)
    with atomic_open(manifest_path, "w", error=ProblemError) as f:
        f.write(text)
    return manifest_path


_NUM_LIST = re.compile(r"\[\s*((?:-?[0-9.eE+-]+,\s*)*-?[0-9.eE+-]+)\s*\]")


def _dumps(obj):
    """JSON with one key per line but short number lists (shapes) on one line."""
    text = json.dumps(obj, indent=1, allow_nan=False)
    return _NUM_LIST.sub(lambda m: "[" + ", ".join(v.strip() for v in m.group(1).split(",")) + "]",
                         text)


def input_files(path):
    """The files that loading the problem at ``path`` reads: the manifest and its NPZ.

    For the output checks that run before the problem is loaded, so a manifest
    that cannot be read yet only gives the paths its name implies (the NPZ
    beside it); a readable one adds the NPZ it names.

    Returns
    -------
    list of pathlib.Path
    """
    manifest_path, npz_path = _paths(path)
    files = [manifest_path, npz_path]
    try:
        m = read_manifest(manifest_path)
        if m.get("format") != RECIPE_FORMAT:
            files.append(_npz_path(manifest_path, m["npz"]))
    except ProblemError:
        pass  # load_problem says what is wrong with it, after the checks
    return files


def read_manifest(path):
    """The manifest (or recipe) dict of ``path``, checked for format and version.

    Raises
    ------
    ProblemError
        Missing or unreadable file, not JSON, unknown format or version.
    """
    manifest_path, _ = _paths(path)
    if Path(path).is_dir() and not manifest_path.is_file():
        found = sorted(p.name for p in Path(path).glob("*.json"))[:1]
        raise ProblemError(f"problem file: {path} is a folder; give one of its problem "
                           "manifests (.json)"
                           + (f", e.g. {Path(path) / found[0]}" if found else ""))
    if not manifest_path.exists():
        raise ProblemError(f"problem file: {manifest_path} does not exist")
    try:
        m = json.loads(manifest_path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ProblemError(f"problem file: {manifest_path} is not a JSON manifest: {exc}") from exc
    if not isinstance(m, dict):
        raise ProblemError(f"problem file: {manifest_path} holds no JSON object")
    fmt = m.get("format")
    if fmt == RECIPE_FORMAT:
        if m.get("format_version") != RECIPE_VERSION:
            raise ProblemError(
                f"recipe {manifest_path}: unknown format version {m.get('format_version')!r}; "
                f"this hsis_nlp reads recipe version {RECIPE_VERSION}"
            )
        return m
    if fmt != FORMAT:
        raise ProblemError(
            f"problem file: {manifest_path} has format {fmt!r}; expected {FORMAT!r} "
            f"(a problem manifest) or {RECIPE_FORMAT!r} (a recipe)"
        )
    if m.get("format_version") != FORMAT_VERSION:
        raise ProblemError(
            f"problem file {manifest_path}: unknown format version "
            f"{m.get('format_version')!r}; this hsis_nlp {__version__} reads version "
            f"{FORMAT_VERSION} (write the file again with this version, or upgrade)"
        )
    for key in ("stage", "arrays", "npz"):
        if key not in m:
            raise ProblemError(f"problem file {manifest_path}: the manifest has no {key!r} entry")
    _check_fields(m, manifest_path)
    return m


def _check_fields(m, manifest_path):
    """Refuse a manifest whose entries have the wrong types (before any of them is used)."""
    def bad(key, expected, got):
        raise ProblemError(
            f"problem file {manifest_path}: the manifest's {key} must be {expected}, got "
            f"{got!r:.80}; save the problem again (hsis skin --save-problems, save_problem)"
        )

    if not isinstance(m["stage"], str):
        bad("'stage'", "a stage name", m["stage"])
    if m.get("name") is not None and not isinstance(m["name"], str):
        bad("'name'", "a string", m["name"])
    for key in ("options", "size"):
        if m.get(key) is not None and not isinstance(m[key], dict):
            bad(f"{key!r}", "an object", m[key])
    for k, v in (m.get("size") or {}).items():
        if isinstance(v, bool) or not isinstance(v, int):
            bad(f"size {k!r}", "an integer", v)
    if "recommended_options" in m:
        try:
            check_recommended(m["recommended_options"], "recommended_options")
        except ProblemError as exc:
            bad("'recommended_options'", f"solver name -> options ({exc})",
                m["recommended_options"])
    ref = m.get("reference")
    if ref is not None:
        if not isinstance(ref, dict):
            bad("'reference'", "an object or null", ref)
        for k in ("objective", "objective_tol", "e_rms", "e_rms_tol"):
            if k in ref and (isinstance(ref[k], bool) or not isinstance(ref[k], (int, float))):
                bad(f"reference {k!r}", "a number", ref[k])
        for k in ("objective", "objective_tol"):
            if k not in ref:
                bad(f"reference {k!r}", "present (the reference's value and tolerance)", None)
        if ("e_rms" in ref) != ("e_rms_tol" in ref):
            bad("reference 'e_rms' and 'e_rms_tol'", "given together", sorted(ref))
    arrays = m["arrays"]
    if not isinstance(arrays, dict) or not arrays:
        bad("'arrays'", "an object of name: {shape, dtype, sha256}", arrays)
    for name, meta in arrays.items():
        if not isinstance(meta, dict):
            bad(f"array {name!r}", "an object {shape, dtype, sha256}", meta)
        shape = meta.get("shape")
        if (not isinstance(shape, list)
                or not all(isinstance(d, int) and not isinstance(d, bool) and d >= 0
                           for d in shape)):
            bad(f"array {name!r} shape", "a list of sizes", shape)
        if not isinstance(meta.get("dtype"), str):
            bad(f"array {name!r} dtype", "a dtype string such as '<f8'", meta.get("dtype"))
        if not isinstance(meta.get("sha256"), str):
            bad(f"array {name!r} sha256", "a hex digest", meta.get("sha256"))


def _npz_path(manifest_path, name):
    """The NPZ a manifest names: a plain file name in the manifest's own folder."""
    if (not isinstance(name, str) or not name or Path(name).name != name
            or name in (".", "..") or "\\" in name):
        raise ProblemError(
            f"problem file {manifest_path}: the 'npz' entry must be the name of a file "
            f"beside the manifest (e.g. {manifest_path.stem}.npz), got {name!r}; a path "
            "outside the manifest's folder is never read"
        )
    return manifest_path.with_name(name)


def _read_npz(npz_path, manifest):
    if not npz_path.is_file():
        raise ProblemError(
            f"problem file: the NPZ {npz_path} named by the manifest is missing; copy it "
            "beside the manifest or save the problem again"
        )
    with open(npz_path, "rb") as fh:
        magic = fh.read(4)
    if magic != b"PK\x03\x04":
        raise ProblemError(
            f"problem file: {npz_path} is not an NPZ archive (it starts with {magic!r}, "
            "an NPZ with b'PK\\x03\\x04'); name the problem's .npz in the manifest, or "
            "save the problem again"
        )
    arrays = manifest["arrays"]
    if not isinstance(arrays, dict) or not all(isinstance(v, dict) for v in arrays.values()):
        raise ProblemError(f"problem file: the manifest's 'arrays' entry must map names to "
                           f"{{shape, dtype, sha256}}, got {type(arrays).__name__}")
    out = {}
    try:
        with np.load(npz_path, allow_pickle=False) as z:
            for k in z.files:
                out[k] = z[k]
    except ValueError as exc:
        if "pickle" in str(exc):
            raise ProblemError(
                f"problem file: {npz_path} holds object arrays, which are never loaded "
                "(no pickle); store numeric arrays only"
            ) from exc
        raise ProblemError(f"problem file: {npz_path} is corrupt: {exc}") from exc
    except (zipfile.BadZipFile, zlib.error, EOFError, OSError, KeyError) as exc:
        raise ProblemError(
            f"problem file: {npz_path} is truncated or not an NPZ archive "
            f"({type(exc).__name__}: {exc}); save the problem again"
        ) from exc
    want = set(manifest["arrays"])
    if set(out) != want:
        missing, extra = sorted(want - set(out)), sorted(set(out) - want)
        raise ProblemError(
            f"problem file: {npz_path} does not hold the manifest's arrays"
            + (f"; missing {', '.join(missing)}" if missing else "")
            + (f"; unexpected {', '.join(extra)}" if extra else "")
        )
    for k, a in out.items():
        meta = manifest["arrays"][k]
        if a.dtype == object:
            raise ProblemError(f"problem file: {npz_path} array {k!r} is an object array")
        if list(a.shape) != meta["shape"] or a.dtype.str != meta["dtype"]:
            raise ProblemError(
                f"problem file: array {k!r} in {npz_path} has shape {list(a.shape)} and "
                f"dtype {a.dtype.str}, the manifest says shape {meta.get('shape')} and dtype "
                f"{meta.get('dtype')}; the NPZ does not belong to this manifest: save the "
                "problem again"
            )
        digest = array_sha256(a)
        if digest != meta.get("sha256"):
            raise ProblemError(
                f"problem file: checksum mismatch for array {k!r} in {npz_path} (shape "
                f"{list(a.shape)}, manifest says {meta.get('shape')}): expected sha256 "
                f"{str(meta.get('sha256'))[:16]}..., got {digest[:16]}...; the NPZ was "
                "modified or does not belong to this manifest: save the problem again"
            )
    return out


def load_problem(path, cache=None):
    """Read a problem file (or compile a recipe), verify it and rebuild the Problem.

    Parameters
    ----------
    path : str or os.PathLike
        The manifest ``.json`` (or its stem, or the ``.npz``), or a recipe.
    cache : str or os.PathLike, optional
        Where recipes are compiled (default :func:`cache_dir`).

    Returns
    -------
    Problem
        Rebuilt by the stage's builder, with the stored initial point; the
        manifest is attached as ``problem.manifest``, its reference (or None)
        as ``problem.reference`` and the manifest path as ``problem.source``.

    Raises
    ------
    ProblemError
        Unknown format version or stage, a missing, truncated or corrupt NPZ,
        object arrays, a checksum mismatch, or a rebuilt problem of another size.
    """
    manifest_path, _ = _paths(path)
    m = read_manifest(path)
    if m.get("format") == RECIPE_FORMAT:
        return load_problem(compile_recipe(manifest_path, cache=cache))
    builder = get_builder(m["stage"])
    npz_path = _npz_path(manifest_path, m["npz"])
    arrays = _read_npz(npz_path, m)
    inputs = {k[len(_INPUT_PREFIX):]: v for k, v in arrays.items() if k.startswith(_INPUT_PREFIX)}
    options = dict(m.get("options") or {})
    try:
        problem = builder(**inputs, **options)
    except TypeError as exc:
        raise ProblemError(
            f"problem file {manifest_path}: the {m['stage']} builder does not take the "
            f"stored inputs {sorted(inputs)} and options {sorted(options)}: {exc}"
        ) from exc
    except HsisError as exc:
        raise ProblemError(f"problem file {manifest_path}: the builder refused it: {exc}") from exc
    size = m.get("size") or {}
    if size and (size.get("n") != problem.n or size.get("m") != problem.m):
        raise ProblemError(
            f"problem file {manifest_path}: the rebuilt problem has n={problem.n}, m={problem.m}; "
            f"the manifest says n={size.get('n')}, m={size.get('m')} (a different builder "
            "version?)"
        )
    x0 = arrays["x0"]
    if x0.size != problem.n:
        raise ProblemError(
            f"problem file {manifest_path}: x0 has {x0.size} entries, the problem {problem.n}"
        )
    problem.x0 = np.asarray(x0, dtype=float).ravel().copy()
    if m.get("name"):
        problem.name = m["name"]
    if "recommended_options" in m:
        # the file's declaration; a file without one keeps the builder's (stage, size)
        problem.recommended_options = check_recommended(m["recommended_options"],
                                                        "recommended_options")
    problem.manifest = m
    problem.reference = m.get("reference")
    problem.source = str(manifest_path)
    return problem


def check_reference(problem, result):
    """Compare a Result with the reference of a loaded problem.

    Parameters
    ----------
    problem : Problem
        With ``problem.reference`` (None gives None).
    result : Result

    Returns
    -------
    dict or None
        ``objective``, ``reference``, ``tolerance``, ``difference``
        (result - reference), ``reached`` (objective <= reference +
        tolerance and the point is feasible to :data:`FEASIBILITY_TOL`), ``better`` (below the
        reference by more than the tolerance), and the same for ``e_rms``
        where the reference has one.
    """
    ref = problem.reference
    if not ref:
        return None
    f = float(result.objective)
    r, tol = float(ref["objective"]), float(ref["objective_tol"])
    out = {
        "objective": f,
        "reference": r,
        "tolerance": tol,
        "difference": f - r,
        "reached": bool(np.isfinite(f) and f <= r + tol and result.constraint_violation <= FEASIBILITY_TOL),
        "better": bool(np.isfinite(f) and f < r - tol),
    }
    if "e_rms" in ref:
        e = problem.stage_metrics(result.x).get("e_rms")
        if e is not None:
            out["e_rms"] = float(e)
            out["e_rms_reference"] = float(ref["e_rms"])
            out["e_rms_tolerance"] = float(ref["e_rms_tol"])
            out["e_rms_difference"] = float(e) - float(ref["e_rms"])
    return out


# ---------------------------------------------------------------------------
# recipes


def cache_dir():
    """The folder recipes are compiled into, outside the repository.

    ``$HSIS_CACHE/problems`` if that variable is set, else
    ``~/.cache/hsis_nlp/problems``.

    Returns
    -------
    pathlib.Path
    """
    return cache_folder("problems")


def flat_problem_from_animation(rest, faces, poses, n_handles):
    """The closest-flat Problem of an animation, in normalised coordinates, PCA start.

    The same start as :func:`hsis_nlp.pipeline.skin`: Stage-1 transformations
    (with the faces, so planar rings get their normal point) and a PCA
    weighted by the inverse ring residual.

    Parameters
    ----------
    rest : (N, 3) float array
    faces : (F, 3) int array
    poses : (P, N, 3) float array
    n_handles : int

    Returns
    -------
    Problem
    """
    from .mesh import one_ring
    from .stages.closest_flat import closest_flat_problem, initial_flat
    from .stages.per_vertex import per_vertex_transforms

    rest_n, poses_n = normalise_animation(rest, poses)
    faces = np.asarray(faces)
    pv = per_vertex_transforms(rest_n, poses_n, one_ring(faces, rest_n.shape[0]), faces=faces)
    return closest_flat_problem(rest_n, poses_n, int(n_handles), initial_flat(pv, n_handles))


def _recipe_key(recipe, files):
    h = hashlib.sha256(json.dumps(
        {k: v for k, v in recipe.items() if k not in ("reference", "description")},
        sort_keys=True).encode())
    h.update(f"format{FORMAT_VERSION}|{__version__}".encode())
    # the code that turns a dataset into a problem: a change compiles afresh
    import inspect

    here = Path(__file__).resolve().parent
    h.update(inspect.getsource(flat_problem_from_animation).encode())
    for src in ("normalised.py", "stages/per_vertex.py", "stages/closest_flat.py"):
        try:
            h.update((here / src).read_bytes())
        except OSError:  # pragma: no cover
            pass
    for f in files:
        st = os.stat(f)
        h.update(f"{Path(f).name}|{st.st_size}|{st.st_mtime_ns}".encode())
    return h.hexdigest()[:16]


def _reference_provenance(recipe):
    """How the recipe's reference was obtained (its ``obtained`` entry, else its note)."""
    ref = recipe.get("reference") or {}
    return ref.get("obtained") or ref.get("note")


def compile_recipe(path, cache=None, force=False):
    """Compile a recipe into a problem file in the cache (once; reused after).

    A recipe is a JSON object::

        {"format": "hsis_nlp.recipe", "format_version": 1,
         "stage": "closest_flat", "dataset": "cat-poses", "n_handles": 10,
         "reference": {"objective": ..., "objective_tol": ...}}   (optional)

    ``dataset`` is a name of :data:`hsis_nlp.data.DATASETS` (read from
    ``$HSIS_DATA`` or ``../shared/data``). The closest-flat problem is built
    by :func:`flat_problem_from_animation`.

    Parameters
    ----------
    path : str or os.PathLike
        The recipe.
    cache : str or os.PathLike, optional
        Default :func:`cache_dir`.
    force : bool
        Compile again even when the cache holds this recipe.

    Returns
    -------
    pathlib.Path
        The compiled manifest. Its name carries a key of the recipe, the
        dataset files' sizes and times, the library version and the source
        of the modules that build the problem, so a changed input compiles
        afresh.
    """
    from .data import dataset_paths
    from .mesh import load_animation

    rpath, _ = _paths(path)
    recipe = read_manifest(rpath)
    if recipe.get("format") != RECIPE_FORMAT:
        raise ProblemError(f"recipe: {rpath} is a problem manifest, not a recipe")
    stage = recipe.get("stage", "closest_flat")
    if stage != "closest_flat":
        raise ProblemError(
            f"recipe {rpath}: stage {stage!r} cannot be compiled from a dataset yet; "
            "recipes make closest_flat problems (save later stages with hsis skin "
            "--save-problems)"
        )
    for key in ("dataset", "n_handles"):
        if key not in recipe:
            raise ProblemError(f"recipe {rpath}: missing the {key!r} entry")
    # where the recipe is compiled: checked before anything is read or built
    check_folder(Path(cache) if cache is not None else cache_dir(),
                 "the recipe cache (HSIS_CACHE)" if cache is None else "cache")
    rest_path, poses_glob = dataset_paths(recipe["dataset"])
    if not Path(rest_path).exists():
        raise ProblemError(
            f"recipe {rpath}: dataset {recipe['dataset']!r} not found at {rest_path}; "
            "set HSIS_DATA to the folder of the shared animations"
        )
    import glob as _glob

    files = [str(rest_path)] + sorted(_glob.glob(poses_glob))
    out_dir = Path(cache) if cache is not None else cache_dir()
    stem = out_dir / f"{rpath.stem}-{_recipe_key(recipe, files)}"
    manifest_path, npz_path = _paths(stem)
    if manifest_path.exists() and npz_path.exists() and not force:
        # the reference is not part of the key: a recipe's new reference updates the manifest
        m = json.loads(manifest_path.read_text())
        if m.get("reference") != recipe.get("reference"):
            m["reference"] = recipe.get("reference")
            m.setdefault("provenance", {})["reference"] = _reference_provenance(recipe)
            with atomic_open(manifest_path, "w", error=ProblemError) as f:
                f.write(_dumps(m) + "\n")
        return manifest_path
    anim = load_animation(rest_path, poses_glob)
    problem = flat_problem_from_animation(anim.rest, anim.faces, anim.poses, recipe["n_handles"])
    problem.name = rpath.stem
    prov = {
        "recipe": str(rpath),
        "dataset": recipe["dataset"],
        "rest": str(rest_path),
        "poses": poses_glob,
        "n_poses": int(anim.n_poses),
        "n_vertices": int(anim.n_vertices),
        "initial_point": "PCA of the Stage-1 per-vertex transformations",
        "coordinates": "normalised (rest centroid 0, half bbox diagonal 1)",
        "reference": _reference_provenance(recipe),
    }
    return save_problem(stem, problem, reference=recipe.get("reference"), provenance=prov)
