"""The linear-blend-skinning rig: weights and per-pose handle transformations.

A rig reconstructs pose ``p`` of vertex ``i`` as

.. math:: v'_{i,p} = \\sum_h w_{ih} T_{p,h} \\bar v_i, \\qquad \\bar v_i = [v_i; 1].

Files
-----
``.npz`` (:func:`save_rig` / :func:`load_rig`)
    The project's own format: arrays ``weights`` (N, H) and ``transforms``
    (P, H, 3, 4), plus ``metadata_json``, a 0-d unicode array holding the
    metadata as JSON. No object arrays; read with ``allow_pickle=False``.
SSD skin text (:func:`read_skin_text` / :func:`write_skin_text`)
    The text format of Le and Deng's SSD/SSDR program::

        # comments (anything after '#' on a line)
        *OBJFILENAME
        ..\\Data\\cat-poses.obj
        *BONEANIMATION, BONEINDEX=b, NFRAMES=P
        f  m00 m01 m02 m03  m10 ... m33          (P lines, f = 0 .. P-1)
        ...                                     (one block per bone b = 0 .. H-1)
        *VERTEXWEIGHTS, NVERTICES=N
        i  b w  b w ...                         (N lines, i = 0 .. N-1)

    Frame ``f`` is the ``f``-th *deformed* pose (the rest pose is not a
    frame); the 16 numbers are the row-major 4x4 matrix taking homogeneous
    rest positions to that frame (last row ``0 0 0 1``); vertex and bone
    indices are 0-based; a vertex lists only its non-zero weights (here at
    most four, in any order). Files from the SSD program have CRLF line ends.
OBJ sequences (:func:`write_obj_sequence`)
    One OBJ per pose, with the rest mesh's faces.

Every file is written to a temporary file in the destination folder and
moved into place with :func:`os.replace` (:func:`hsis_nlp.output.atomic_open`),
so a reader never sees a half-written file.
"""

import contextlib
import json
import re
import zipfile
import zlib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .errors import RigError
from .jsonable import jsonable
from .output import atomic_open


@dataclass
class Rig:
    """An LBS rig.

    Parameters
    ----------
    weights : (N, H) float array
        Per-vertex skinning weights (rows usually sum to one).
    transforms : (P, H, 3, 4) float array
        ``transforms[p, h]`` maps a rest position in homogeneous coordinates
        to pose ``p``.
    metadata : dict
        Free-form JSON-serialisable information (method, options ...).
    """

    weights: np.ndarray
    transforms: np.ndarray
    metadata: dict = field(default_factory=dict)

    def __post_init__(self):
        self.weights = np.asarray(self.weights, dtype=float)
        self.transforms = np.asarray(self.transforms, dtype=float)
        if self.weights.ndim != 2:
            raise RigError(
                f"Rig.weights: expected an (N, H) array, got shape {self.weights.shape}"
            )
        if self.transforms.ndim != 4 or self.transforms.shape[2:] != (3, 4):
            raise RigError(
                "Rig.transforms: expected a (P, H, 3, 4) array, got shape "
                f"{self.transforms.shape}"
            )
        if self.transforms.shape[1] != self.weights.shape[1]:
            raise RigError(
                f"Rig: weights have {self.weights.shape[1]} handles but transforms "
                f"have {self.transforms.shape[1]}; both must use the same H"
            )
        if not (np.isfinite(self.weights).all() and np.isfinite(self.transforms).all()):
            raise RigError("Rig: weights and transforms must be finite (found NaN or Inf)")
        (N, H), P = self.weights.shape, self.transforms.shape[0]
        if min(N, H, P) == 0:
            raise RigError(f"Rig: empty ({N} vertices, {H} handles, {P} poses); a rig needs "
                           "at least one of each")

    @property
    def n_vertices(self):
        """int: N."""
        return self.weights.shape[0]

    @property
    def n_handles(self):
        """int: H."""
        return self.weights.shape[1]

    @property
    def n_poses(self):
        """int: P."""
        return self.transforms.shape[0]

    def nonzeros_per_vertex(self, tol=0.0):
        """Largest number of weights above ``tol`` in any vertex (the k stored per vertex)."""
        return int((np.abs(self.weights) > tol).sum(axis=1).max())

    def reconstruct(self, rest):
        """Deformed positions of every pose; see :func:`lbs`."""
        return lbs(rest, self.weights, self.transforms)

    def save(self, path):
        """Write the rig to ``path``; see :func:`save_rig`.

        Parameters
        ----------
        path : str or os.PathLike
            ``.npz`` (the project's own format) or ``.txt`` (SSD skin text).

        Returns
        -------
        pathlib.Path
            The file written.
        """
        return save_rig(path, self)


def lbs(rest, weights, transforms):
    """Linear blend skinning.

    Parameters
    ----------
    rest : (N, 3) float array
        Rest positions ``v_i``.
    weights : (N, H) float array
        Skinning weights ``w_ih``.
    transforms : (P, H, 3, 4) float array
        Handle transformations ``T_{p,h}``.

    Returns
    -------
    (P, N, 3) float array
        :math:`v'_{i,p} = \\sum_h w_{ih} T_{p,h} [v_i; 1]`.
    """
    rest = np.asarray(rest, dtype=float)
    weights = np.asarray(weights, dtype=float)
    transforms = np.asarray(transforms, dtype=float)
    if rest.ndim != 2 or rest.shape[1] != 3:
        raise RigError(f"lbs: rest must be (N, 3), got shape {rest.shape}")
    if weights.shape[0] != rest.shape[0]:
        raise RigError(
            f"lbs: the rig has {weights.shape[0]} vertices but the mesh has "
            f"{rest.shape[0]}; use the rig made for this mesh"
        )
    vbar = np.hstack([rest, np.ones((rest.shape[0], 1))])
    # per-vertex blended transform (P, N, 3, 4), applied to vbar
    blended = np.einsum("nh,phrc->pnrc", weights, transforms, optimize=True)
    return np.einsum("pnrc,nc->pnr", blended, vbar, optimize=True)


# ---------------------------------------------------------------------------
# atomic writing (hsis_nlp.output)


def _atomic_open(path, binary=False):
    return atomic_open(path, "wb" if binary else "w", error=RigError)


# ---------------------------------------------------------------------------
# .npz


def save_rig(path, rig):
    """Write a rig to a file, choosing the format by the file's extension.

    Parameters
    ----------
    path : str or os.PathLike
        ``*.npz``: arrays ``weights`` (N, H), ``transforms`` (P, H, 3, 4) and
        ``metadata_json`` (0-d unicode array, the metadata as JSON).
        ``*.txt``: SSD skin text, see :func:`write_skin_text`.
    rig : Rig
        The rig to write.

    Returns
    -------
    pathlib.Path
        The file written.

    Raises
    ------
    RigError
        Unknown extension, metadata that is not JSON-serialisable, or a
        missing destination folder.
    """
    path = Path(path)
    if not isinstance(rig, Rig):
        raise RigError(f"save_rig: rig must be a Rig, got {type(rig).__name__}")
    suffix = path.suffix.lower()
    if suffix == ".txt":
        return write_skin_text(path, rig)
    if suffix != ".npz":
        raise RigError(
            f"save_rig: {path}: unknown rig file extension {path.suffix!r}; "
            "use .npz (hsis_nlp's format) or .txt (SSD skin text)"
        )
    try:
        meta = json.dumps(jsonable(rig.metadata, strict=True), sort_keys=True)
    except (TypeError, ValueError) as exc:
        raise RigError(
            f"save_rig: {path}: Rig.metadata must be JSON-serialisable ({exc}); "
            "store only str, numbers, lists and dicts there"
        ) from None
    with _atomic_open(path, binary=True) as f:
        np.savez_compressed(
            f,
            weights=rig.weights,
            transforms=rig.transforms,
            metadata_json=np.array(meta, dtype=str),
        )
    return path


def _load_npz(path):
    fix = "write it again with hsis_nlp.save_rig (or Rig.save)"
    try:
        z = np.load(path, allow_pickle=False)
        if not isinstance(z, np.lib.npyio.NpzFile):
            raise RigError(f"{path}: holds a single .npy array, not an .npz rig; {fix}")
        with z:
            names = set(z.files)
            missing = [n for n in ("weights", "transforms") if n not in names]
            if missing:
                raise RigError(
                    f"{path}: missing array(s) {missing} (found {sorted(names)}); an "
                    f".npz rig holds 'weights' (N, H) and 'transforms' (P, H, 3, 4); {fix}"
                )
            weights = z["weights"]
            transforms = z["transforms"]
            meta_arr = z["metadata_json"] if "metadata_json" in names else None
    except RigError:
        raise
    except (zipfile.BadZipFile, zlib.error, ValueError, OSError, EOFError, KeyError) as exc:
        raise RigError(
            f"{path}: not a readable .npz rig ({type(exc).__name__}: {exc}); {fix}"
        ) from None
    if isinstance(weights, np.ndarray) and (
        weights.dtype.kind not in "fiu" or transforms.dtype.kind not in "fiu"
    ):
        raise RigError(
            f"{path}: 'weights' and 'transforms' must be numeric arrays, got dtypes "
            f"{weights.dtype} and {transforms.dtype}; {fix}"
        )
    metadata = {}
    if meta_arr is not None:
        if meta_arr.ndim != 0 or meta_arr.dtype.kind != "U":
            raise RigError(
                f"{path}: 'metadata_json' must be a 0-d unicode array, got dtype "
                f"{meta_arr.dtype} and shape {meta_arr.shape}; {fix}"
            )
        try:
            metadata = json.loads(str(meta_arr[()]))
        except ValueError as exc:
            raise RigError(f"{path}: 'metadata_json' is not valid JSON ({exc}); {fix}") from None
        if not isinstance(metadata, dict):
            raise RigError(
                f"{path}: 'metadata_json' must hold a JSON object, got "
                f"{type(metadata).__name__}; {fix}"
            )
    try:
        return Rig(weights, transforms, metadata)
    except RigError as exc:
        raise RigError(f"{path}: {exc}; {fix}") from None


def load_rig(path):
    """Read a rig file.

    Parameters
    ----------
    path : str or os.PathLike
        ``*.npz`` is read as hsis_nlp's format (see :func:`save_rig`); any
        other extension (``.txt`` ...) as SSD skin text
        (:func:`read_skin_text`).

    Returns
    -------
    Rig

    Raises
    ------
    RigError
        The file is missing or unreadable, lacks an array or section, or holds
        arrays of the wrong shape or non-finite values. The message names the
        file.
    """
    path = Path(path)
    if not path.exists():
        raise RigError(f"rig file {path} not found; check the path")
    if not path.is_file():
        raise RigError(f"rig file {path} is not a file; give an .npz or skin .txt rig file")
    if path.suffix.lower() == ".npz":
        return _load_npz(path)
    if zipfile.is_zipfile(path):
        raise RigError(
            f"{path}: looks like an .npz (zip) file but is named {path.suffix!r}; "
            "rename it to end in .npz"
        )
    return read_skin_text(path)


# ---------------------------------------------------------------------------
# SSD skin text

_KEYVAL = re.compile(r"([A-Za-z_]+)\s*=\s*([-+]?\d+)")
_RUNNING_TIME = re.compile(r"Running time\s*:\s*([-+0-9.eE]+)")


def _parse_header(path, lineno, text, keys):
    vals = {k.upper(): int(v) for k, v in _KEYVAL.findall(text)}
    out = []
    for k in keys:
        if k not in vals:
            raise RigError(
                f"{path}:{lineno}: section header {text.strip()!r} lacks {k}=<integer>"
            )
        out.append(vals[k])
    return out


def read_skin_text(path):
    """Read an SSD skin text rig (Le and Deng's SSD/SSDR program).

    Parameters
    ----------
    path : str or os.PathLike
        The text file; see the module docstring for the format. ``#`` starts
        a comment; blank lines and CRLF line ends are fine.

    Returns
    -------
    Rig
        ``transforms[p, h]`` is the top 3x4 block of bone ``h``'s matrix in
        the ``p``-th frame listed (frame indices must be consecutive and
        increasing; the first one is kept as ``metadata['first_frame']``).
        ``weights[i, h]`` is the weight of bone ``h`` at vertex ``i``, zero
        where not listed (the weights are kept as written, not renormalised).
        ``metadata`` holds ``format``, ``source_file``, ``obj_filename`` (if
        present), ``first_frame``, ``running_time_s`` (if the header states
        it) and the header ``comments``.

    Raises
    ------
    RigError
        Missing or non-text file, missing sections, wrong line counts,
        out-of-range or duplicate indices, a matrix whose last row is not
        ``0 0 0 1``, or non-finite numbers; the message names file and line.
    """
    path = Path(path)
    if not path.is_file():
        raise RigError(f"rig file {path} not found; check the path")
    try:
        raw = path.read_text(encoding="utf-8")
    except UnicodeDecodeError:
        raise RigError(
            f"{path}: not a text file; a rig file is .npz (hsis_nlp) or SSD skin "
            "text (*BONEANIMATION / *VERTEXWEIGHTS sections)"
        ) from None

    comments = []
    lines = []  # (lineno, content without comment), non-empty only
    seen_section = False
    for lineno, line in enumerate(raw.splitlines(), start=1):
        content, _, comment = line.partition("#")
        content = content.strip()
        if not seen_section and comment.strip("# \t"):
            comments.append(comment.strip())
        if content:
            seen_section = seen_section or content.startswith("*")
            lines.append((lineno, content))

    metadata = {"format": "ssd-skin-text", "source_file": str(path)}
    for c in comments:
        m = _RUNNING_TIME.search(c)
        if m:
            with contextlib.suppress(ValueError):
                metadata["running_time_s"] = float(m.group(1))
    bones = {}  # bone index -> (frame indices, (P, 4, 4))
    weights_rows = None
    n_vertices = None
    k = 0

    def take(count, what, lineno):
        nonlocal k
        block = lines[k : k + count]
        if len(block) < count or any(t.startswith("*") for _, t in block):
            got = next((i for i, (_, t) in enumerate(block) if t.startswith("*")), len(block))
            raise RigError(
                f"{path}:{lineno}: the {what} section announces {count} lines but "
                f"only {got} follow; the file is truncated or the count is wrong"
            )
        k += count
        return block

    def numbers(lineno, text, conv=float):
        try:
            vals = [conv(t) for t in text.split()]
        except ValueError:
            raise RigError(f"{path}:{lineno}: expected numbers, got {text!r}") from None
        return vals

    while k < len(lines):
        lineno, text = lines[k]
        k += 1
        if not text.startswith("*") and not bones and weights_rows is None:
            raise RigError(
                f"{path}: not a rig file: line {lineno} ({text[:60]!r}) comes before any "
                "section; a rig file is .npz (hsis_nlp) or SSD skin text "
                "(*BONEANIMATION / *VERTEXWEIGHTS sections)"
            )
        if not text.startswith("*"):
            raise RigError(
                f"{path}:{lineno}: unexpected line {text[:60]!r} outside any section; "
                "expected *OBJFILENAME, *BONEANIMATION or *VERTEXWEIGHTS"
            )
        name = text[1:].split(",")[0].strip().upper()
        if name == "OBJFILENAME":
            if k < len(lines) and not lines[k][1].startswith("*"):
                metadata["obj_filename"] = lines[k][1]
                k += 1
        elif name == "BONEANIMATION":
            bone, n_frames = _parse_header(path, lineno, text, ("BONEINDEX", "NFRAMES"))
            if bone in bones:
                raise RigError(f"{path}:{lineno}: bone {bone} appears twice")
            if n_frames < 1:
                raise RigError(f"{path}:{lineno}: NFRAMES must be positive, got {n_frames}")
            frames, mats = [], []
            for ln, row in take(n_frames, f"*BONEANIMATION BONEINDEX={bone}", lineno):
                vals = numbers(ln, row)
                if len(vals) != 17:
                    raise RigError(
                        f"{path}:{ln}: expected a frame index and 16 matrix entries "
                        f"(17 numbers), got {len(vals)}"
                    )
                if vals[0] != int(vals[0]):
                    raise RigError(f"{path}:{ln}: frame index {vals[0]} is not an integer")
                frames.append(int(vals[0]))
                mats.append(vals[1:])
            mats = np.array(mats).reshape(n_frames, 4, 4)
            if not np.isfinite(mats).all():
                raise RigError(f"{path}:{lineno}: bone {bone} has non-finite matrix entries")
            bottom = np.abs(mats[:, 3, :] - [0.0, 0.0, 0.0, 1.0]).max()
            if bottom > 1e-6:
                raise RigError(
                    f"{path}:{lineno}: bone {bone}: a matrix's last row is not 0 0 0 1 "
                    f"(off by {bottom:g}); only affine transformations are supported"
                )
            if frames != list(range(frames[0], frames[0] + n_frames)):
                raise RigError(
                    f"{path}:{lineno}: bone {bone}: frame indices must be consecutive "
                    f"and increasing, got {frames[:5]}..."
                )
            bones[bone] = (frames[0], mats[:, :3, :])
        elif name == "VERTEXWEIGHTS":
            if weights_rows is not None:
                raise RigError(f"{path}:{lineno}: a second *VERTEXWEIGHTS section")
            (n_vertices,) = _parse_header(path, lineno, text, ("NVERTICES",))
            weights_rows = []
            for ln, row in take(n_vertices, "*VERTEXWEIGHTS", lineno):
                weights_rows.append((ln, row))
        else:
            raise RigError(
                f"{path}:{lineno}: unknown section *{name}; expected *OBJFILENAME, "
                "*BONEANIMATION or *VERTEXWEIGHTS"
            )

    if not bones:
        raise RigError(
            f"{path}: no *BONEANIMATION section; this is not an SSD skin text rig "
            "(a rig file is .npz or skin text)"
        )
    if weights_rows is None:
        raise RigError(f"{path}: no *VERTEXWEIGHTS section; the file is incomplete")
    n_handles = len(bones)
    if sorted(bones) != list(range(n_handles)):
        raise RigError(
            f"{path}: bone indices must be 0 .. {n_handles - 1} (0-based), got "
            f"{sorted(bones)}"
        )
    firsts = {b: f for b, (f, _) in bones.items()}
    counts = {b: m.shape[0] for b, (_, m) in bones.items()}
    if len(set(counts.values())) != 1 or len(set(firsts.values())) != 1:
        raise RigError(
            f"{path}: every bone must have the same frames; NFRAMES per bone "
            f"{counts}, first frame per bone {firsts}"
        )
    transforms = np.stack([bones[b][1] for b in range(n_handles)], axis=1)
    metadata["first_frame"] = firsts[0]

    weights = np.zeros((n_vertices, n_handles))
    seen = np.zeros(n_vertices, dtype=bool)
    for ln, row in weights_rows:
        toks = row.split()
        try:
            vertex = int(toks[0])
        except ValueError:
            raise RigError(f"{path}:{ln}: vertex index {toks[0]!r} is not an integer") from None
        if not 0 <= vertex < n_vertices:
            raise RigError(
                f"{path}:{ln}: vertex index {vertex} out of range 0 .. {n_vertices - 1} "
                "(vertex indices are 0-based)"
            )
        if seen[vertex]:
            raise RigError(f"{path}:{ln}: vertex {vertex} is listed twice")
        seen[vertex] = True
        pairs = toks[1:]
        if len(pairs) % 2:
            raise RigError(
                f"{path}:{ln}: expected 'vertex bone weight bone weight ...', got an "
                f"odd number ({len(pairs)}) of entries after the vertex index"
            )
        for j in range(0, len(pairs), 2):
            try:
                bone = int(pairs[j])
                w = float(pairs[j + 1])
            except ValueError:
                raise RigError(
                    f"{path}:{ln}: bad bone/weight pair {pairs[j]!r} {pairs[j + 1]!r}"
                ) from None
            if not 0 <= bone < n_handles:
                raise RigError(
                    f"{path}:{ln}: bone index {bone} out of range 0 .. {n_handles - 1}"
                )
            if weights[vertex, bone] != 0.0:
                raise RigError(f"{path}:{ln}: bone {bone} is listed twice for vertex {vertex}")
            if not np.isfinite(w):
                raise RigError(f"{path}:{ln}: weight {pairs[j + 1]!r} is not finite")
            weights[vertex, bone] = w
    if not seen.all():
        missing = np.flatnonzero(~seen)
        raise RigError(
            f"{path}: {missing.size} vertices have no weight line (first: {missing[0]}); "
            "every vertex 0 .. N-1 needs one"
        )
    metadata["comments"] = comments
    try:
        return Rig(weights, transforms, metadata)
    except RigError as exc:  # an empty rig (NVERTICES=0 ...); the rest is checked above
        raise RigError(f"{path}: {exc}") from None


def write_skin_text(path, rig, obj_filename=None, first_frame=None, precision=17):
    """Write a rig in SSD skin text (readable by :func:`read_skin_text`).

    Parameters
    ----------
    path : str or os.PathLike
        Destination file (written atomically).
    rig : Rig
        The rig; bone ``h``'s 4x4 matrix of frame ``p`` is ``transforms[p, h]``
        with the row ``0 0 0 1`` appended. Only non-zero weights are written,
        largest first.
    obj_filename : str, optional
        Written under ``*OBJFILENAME``; default ``rig.metadata['obj_filename']``,
        the section is omitted when neither is given.
    first_frame : int, optional
        Index of the first frame; default ``rig.metadata['first_frame']`` or 0.
    precision : int
        Significant digits of every number; 17 round-trips float64 exactly.

    Returns
    -------
    pathlib.Path
        The file written.
    """
    path = Path(path)
    if not isinstance(rig, Rig):
        raise RigError(f"write_skin_text: rig must be a Rig, got {type(rig).__name__}")
    if obj_filename is None:
        obj_filename = rig.metadata.get("obj_filename")
    if first_frame is None:
        first_frame = int(rig.metadata.get("first_frame", 0))
    fmt = f"{{:.{int(precision)}g}}"
    P, H = rig.n_poses, rig.n_handles
    bottom = np.broadcast_to([0.0, 0.0, 0.0, 1.0], (P, 1, 4))
    with _atomic_open(path) as f:
        f.write("#" * 53 + "\n# SSD skin text written by hsis_nlp\n")
        f.write(f"# {rig.n_vertices} vertices, {H} bones, {P} frames\n" + "#" * 53 + "\n")
        if obj_filename:
            f.write(f"*OBJFILENAME\n{obj_filename}\n")
        for h in range(H):
            mats = np.concatenate([rig.transforms[:, h], bottom], axis=1).reshape(P, 16)
            f.write(f"*BONEANIMATION, BONEINDEX={h}, NFRAMES={P}\n")
            for p in range(P):
                f.write(f"{first_frame + p} " + " ".join(fmt.format(v) for v in mats[p]) + "\n")
        f.write(
            f"*VERTEXWEIGHTS, NVERTICES={rig.n_vertices}  "
            "#(vtx0Based bone0 w0 bone1 w1 ... )\n"
        )
        for i, w in enumerate(rig.weights):
            nz = np.flatnonzero(w)
            nz = nz[np.argsort(-w[nz], kind="stable")]
            f.write(str(i) + "".join(f" {b} {fmt.format(w[b])}" for b in nz) + "\n")
    return path


# ---------------------------------------------------------------------------
# OBJ sequences


def write_obj_sequence(out_dir, poses, faces, names=None, precision=10):
    """Write one OBJ file per pose, all with the rest mesh's faces.

    Parameters
    ----------
    out_dir : str or os.PathLike
        Destination folder, created if missing.
    poses : (P, N, 3) float array
        Vertex positions of every pose.
    faces : (F, 3) int array
        0-based vertex indices of each face (written 1-based, as OBJ wants).
    names : sequence of P str, optional
        File names; ``.obj`` is appended where missing. Default
        ``0001.obj, 0002.obj ...`` (at least four digits), which sorts in
        natural order.
    precision : int
        Significant digits of each coordinate.

    Returns
    -------
    list of pathlib.Path
        The files written, in pose order. Each is written atomically.
    """
    poses = np.asarray(poses, dtype=float)
    faces = np.asarray(faces)
    if poses.ndim == 2 and poses.shape[1] == 3:
        poses = poses[None]
    if poses.ndim != 3 or poses.shape[2] != 3:
        raise RigError(f"write_obj_sequence: poses must be (P, N, 3), got shape {poses.shape}")
    P, N = poses.shape[:2]
    if faces.ndim != 2 or faces.shape[1] < 3 or (faces.size and faces.dtype.kind not in "iu"):
        raise RigError(
            f"write_obj_sequence: faces must be an (F, 3) integer array, got shape "
            f"{faces.shape} and dtype {faces.dtype}"
        )
    if faces.size and (faces.min() < 0 or faces.max() >= N):
        raise RigError(
            f"write_obj_sequence: faces index vertices {faces.min()} .. {faces.max()} "
            f"but the poses have {N} vertices (faces are 0-based)"
        )
    if not np.isfinite(poses).all():
        raise RigError("write_obj_sequence: poses contain NaN or Inf")
    if names is None:
        width = max(4, len(str(P)))
        names = [f"{p + 1:0{width}d}.obj" for p in range(P)]
    else:
        names = [str(n) if str(n).lower().endswith(".obj") else f"{n}.obj" for n in names]
        if len(names) != P:
            raise RigError(f"write_obj_sequence: {len(names)} names given for {P} poses")
        if len(set(names)) != P:
            raise RigError("write_obj_sequence: names must be distinct")
        bad = [n for n in names if Path(n).name != n]
        if bad:
            raise RigError(f"write_obj_sequence: names must be plain file names, got {bad[:3]}")
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    vfmt = " ".join([f"%.{int(precision)}g"] * 3)
    ffmt = " ".join(["%d"] * faces.shape[1])
    written = []
    for p, name in enumerate(names):
        target = out_dir / name
        with _atomic_open(target) as f:
            np.savetxt(f, poses[p], fmt="v " + vfmt)
            if faces.size:
                np.savetxt(f, faces + 1, fmt="f " + ffmt)
        written.append(target)
    return written
