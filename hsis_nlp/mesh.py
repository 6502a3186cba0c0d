"""Reading animations (rest mesh + deformed poses) and one-ring adjacency.

Meshes are loaded with pymeshlab, but pymeshlab alone is not a safe reader
for animations whose vertex order matters. Measured on pymeshlab 2025.7, it

- silently deletes vertices whose coordinates are NaN or Inf (the indices of
  every later vertex shift by one),
- reads ``v 1 abc 0`` as ``(1, 0, 0)`` (and an OFF ``1 abc 0`` likewise) and
  skips ``v`` lines that start with white space,
- drops OBJ faces with out-of-range, forward-referencing or fewer than three
  indices, and faces that repeat a vertex,
- passes 0-based OBJ indices and out-of-range OFF indices through as
  out-of-range face indices, after which the process crashes
  (segmentation fault) when the mesh is freed,
- triangulates polygons (a fan for convex ones, ear cutting otherwise),
- merges or duplicates the corners of STL triangles, so the vertex order is
  lost.

So every file is checked before and after pymeshlab reads it: OBJ and ASCII
OFF files are parsed as text first (vertex records, coordinates, face
indices; an error names the file and the line of the first problem), and
pymeshlab's result must then agree with that parse; PLY files have their
header counts compared with what pymeshlab returns; every mesh must be
finite. Problems raise :class:`~hsis_nlp.errors.MeshError`; oddities of an
animation that leave it usable emit a :class:`MeshWarning`.

The one-ring adjacency is computed with scipy.sparse from the face array
pymeshlab returned, rather than by a second pass through pymeshlab's
topology filters.
"""

import contextlib
import glob
import os
import re
import tempfile
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import scipy.sparse as sp

from .errors import MeshError

__all__ = [
    "Animation",
    "MeshWarning",
    "MESH_SUFFIXES",
    "load_mesh",
    "load_animation",
    "one_ring",
    "isolated_vertices",
    "natural_key",
]

#: file suffixes (lower case) that :func:`load_mesh` reads
MESH_SUFFIXES = (".obj", ".ply", ".off")

_STL_MESSAGE = (
    "STL is refused: an STL file stores every triangle with its own three "
    "corners and no shared vertex list, so any reader (pymeshlab included) "
    "merges or duplicates vertices and the vertex order, which must be the "
    "same in the rest pose and every deformed pose, is lost. Export the "
    "animation as OBJ or PLY from the tool that made it, keeping the vertex "
    "order"
)

_INSTALL_HINT = (
    "pymeshlab could not be imported ({err}). hsis_nlp reads meshes with "
    "pymeshlab; install it with `pip install pymeshlab`. Its wheel links the "
    "system OpenGL libraries libGL.so.1 and libOpenGL.so.0: on Debian or "
    "Ubuntu install them with `apt-get install libgl1 libopengl0` (on other "
    "systems, the packages providing those two libraries)"
)

_N_SHOWN = 5  # how many indices a warning lists


class MeshWarning(UserWarning):
    """An animation is usable but has something the user should know about.

    Emitted by :func:`load_animation` for vertices that belong to no face, for
    poses whose face list differs from the rest pose's, and for the rest file
    given again as a pose.
    """


@dataclass(eq=False)
class Animation:
    """A rest mesh and its deformed poses, all with the same vertex order.

    Iterating gives the three arrays, so ``rest, faces, poses = anim`` works.

    Parameters
    ----------
    rest : (N, 3) float array
        Rest positions ``v_i`` (float64).
    faces : (F, 3) int array
        Triangles of the rest mesh, 0-based vertex indices (int64).
    poses : (P, N, 3) float array
        Deformed positions ``v'_{i,p}`` (float64), pose-major.
    rest_path : pathlib.Path or None
        File the rest mesh was read from.
    pose_paths : list of pathlib.Path
        Files the poses were read from, in the order of ``poses``.
    """

    rest: np.ndarray
    faces: np.ndarray
    poses: np.ndarray
    rest_path: Path = None
    pose_paths: list = field(default_factory=list)

    def __iter__(self):
        yield self.rest
        yield self.faces
        yield self.poses

    @property
    def n_vertices(self):
        """int: N, the number of vertices."""
        return int(self.rest.shape[0])

    @property
    def n_faces(self):
        """int: F, the number of triangles."""
        return int(self.faces.shape[0])

    @property
    def n_poses(self):
        """int: P, the number of deformed poses."""
        return int(self.poses.shape[0])

    @property
    def paths(self):
        """tuple of pathlib.Path: the rest file, then every pose file in order."""
        return (self.rest_path, *self.pose_paths)

    def one_ring(self):
        """One-ring adjacency of the rest mesh; see :func:`one_ring`."""
        return one_ring(self.faces, self.n_vertices)

    def __repr__(self):
        return (
            f"Animation(n_vertices={self.n_vertices}, n_faces={self.n_faces}, "
            f"n_poses={self.n_poses}, rest_path={str(self.rest_path)!r})"
        )


def animation_arrays(animation, faces=None, poses=None, who="skin"):
    """The ``(rest, faces, poses)`` arrays of an animation given whole or as arrays.

    Parameters
    ----------
    animation : Animation, or (N, 3) float array
        A loaded :class:`Animation` (or anything with ``rest``, ``faces`` and
        ``poses`` attributes, such as a
        :class:`~hsis_nlp.synthetic.SyntheticAnimation`), or the rest
        positions.
    faces : (F, 3) int array, optional
        With rest positions: the triangles.
    poses : (P, N, 3) float array, optional
        With rest positions: the deformed positions.
    who : str
        The function asking (for messages and the deprecation warning).

    Returns
    -------
    rest : (N, 3) array
    faces : (F, 3) array
    poses : (P, N, 3) array
        As given (checked by the caller).

    Warns
    -----
    DeprecationWarning
        For the order ``(rest, poses, faces)`` of hsis_nlp 0.1, told apart by
        the shapes (poses have three axes, faces two); it still works.
    """
    if all(hasattr(animation, k) for k in ("rest", "faces", "poses")):
        if faces is not None or poses is not None:
            raise MeshError(
                f"{who}: an animation was given whole, and faces or poses besides; give "
                f"either {who}(animation, ...) or {who}(rest, faces, poses, ...)"
            )
        return animation.rest, animation.faces, animation.poses
    if faces is None or poses is None:
        missing = " and ".join(n for n, v in (("faces", faces), ("poses", poses)) if v is None)
        raise MeshError(
            f"{who}: {missing} missing; give the animation whole, {who}(load_animation(rest_file, "
            f"pose_files), ...), or the arrays {who}(rest (N, 3), faces (F, 3), poses (P, N, 3), ...)"
        )
    if np.ndim(faces) == 3 and np.ndim(poses) == 2:
        warnings.warn(
            f"{who}(rest, poses, faces) is the old argument order; use {who}(rest, faces, poses) "
            f"(the order of load_animation) or {who}(animation)",
            DeprecationWarning,
            stacklevel=3,
        )
        faces, poses = poses, faces
    return animation, faces, poses


# ---------------------------------------------------------------------------
# pymeshlab
# ---------------------------------------------------------------------------


def _import_pymeshlab():
    """Import pymeshlab lazily, turning a missing library into advice."""
    try:
        import pymeshlab
    except (ImportError, OSError) as err:
        raise ImportError(_INSTALL_HINT.format(err=err)) from err
    return pymeshlab


@contextlib.contextmanager
def _ascii_path(path):
    """``path``, or an ASCII-named symbolic link to it while the block runs.

    pymeshlab decodes file names with the locale's encoding: under ``LC_ALL=C``
    it cannot open a file whose name is not ASCII ("File does not exists").
    """
    text = str(path)
    if text.isascii():
        yield path
        return
    with tempfile.TemporaryDirectory(prefix="hsis-mesh-") as d:
        link = Path(d) / f"mesh{Path(path).suffix.lower()}"
        os.symlink(os.path.abspath(path), link)
        yield link


def _pymeshlab_read(path, arg):
    """Read ``path`` with pymeshlab; return its (V, F) as float64 / int64."""
    pymeshlab = _import_pymeshlab()
    ms = pymeshlab.MeshSet()
    with _ascii_path(path) as readable:
        try:
            ms.load_new_mesh(str(readable))
        except Exception as err:  # pymeshlab.PyMeshLabException and kin
            detail = " ".join(str(err).split())
            raise MeshError(
                f"{arg}: pymeshlab cannot read {path} ({detail}); check that the "
                f"file is a valid {path.suffix.lower()[1:].upper()} mesh"
            ) from None
    m = ms.current_mesh()
    V = np.array(m.vertex_matrix(), dtype=np.float64, order="C").reshape(-1, 3)
    F = np.array(m.face_matrix(), dtype=np.int64, order="C").reshape(-1, 3)
    return V, F


# ---------------------------------------------------------------------------
# paths
# ---------------------------------------------------------------------------


def natural_key(path):
    """Sort key putting ``2.obj`` before ``10.obj``.

    Parameters
    ----------
    path : str or os.PathLike
        A file name or path.

    Returns
    -------
    tuple
        Runs of digits compare as integers, the rest as text; the full string
        breaks ties (``01.obj`` and ``1.obj``).
    """
    s = os.fspath(path)
    parts = re.split(r"(\d+)", s)
    return (tuple(int(t) if i % 2 else t for i, t in enumerate(parts)), s)


def _check_file(path, arg):
    """Return ``path`` as a Path after checking it names a readable mesh file."""
    if not isinstance(path, (str, os.PathLike)):
        raise MeshError(
            f"{arg}: expected a file path (str or pathlib.Path), got "
            f"{type(path).__name__}"
        )
    p = Path(path).expanduser()
    if not p.exists():
        raise MeshError(f"{arg}: no such file {p}; check the path")
    if p.is_dir():
        raise MeshError(f"{arg}: {p} is a directory, expected one mesh file")
    suffix = p.suffix.lower()
    if suffix == ".stl":
        raise MeshError(f"{arg}: {p}: {_STL_MESSAGE}")
    if suffix not in MESH_SUFFIXES:
        raise MeshError(
            f"{arg}: {p} has an unsupported format {p.suffix!r}; expected one "
            f"of {', '.join(MESH_SUFFIXES)} (convert it, keeping the vertex order)"
        )
    if p.stat().st_size == 0:
        raise MeshError(f"{arg}: {p} is empty (0 bytes)")
    return p


def _pose_files(poses):
    """Expand a directory, glob or list of files into a list of (Path, arg)."""
    if isinstance(poses, (str, os.PathLike)):
        s = os.fspath(poses)
        p = Path(s).expanduser()
        if p.is_dir():
            return _dir_files(p)
        if p.exists():
            return [(p, "poses[0]")]
        if any(c in s for c in "*?["):
            found = sorted(glob.glob(os.path.expanduser(s)), key=natural_key)
            found = [f for f in found if not os.path.isdir(f)]
            if not found:
                raise MeshError(
                    f"poses: the glob {s!r} matches no file; expected a pattern "
                    "such as 'horse-gallop/*.obj'"
                )
            return [(Path(f), f"poses[{k}]") for k, f in enumerate(found)]
        raise MeshError(
            f"poses: {s!r} is neither a file, a directory nor a glob pattern "
            "that matches files; check the path"
        )
    try:
        items = list(poses)
    except TypeError:
        raise MeshError(
            "poses: expected a directory, a glob pattern or a list of files, "
            f"got {type(poses).__name__}"
        ) from None
    if not items:
        raise MeshError(
            "poses: the list of pose files is empty; give at least one "
            "deformed pose"
        )
    for k, item in enumerate(items):
        if not isinstance(item, (str, os.PathLike)):
            raise MeshError(
                f"poses[{k}]: expected a file path, got {type(item).__name__}"
            )
    return [(Path(item).expanduser(), f"poses[{k}]") for k, item in enumerate(items)]


def _dir_files(d):
    """Mesh files of a directory in natural order (one format only)."""
    files = [f for f in d.iterdir() if f.is_file()]
    meshes = [f for f in files if f.suffix.lower() in MESH_SUFFIXES + (".stl",)]
    if not meshes:
        others = sorted({f.suffix or f.name for f in files})
        raise MeshError(
            f"poses: the directory {d} holds no mesh file (expected files "
            f"ending in {', '.join(MESH_SUFFIXES)}; found "
            f"{len(files)} other file(s){': ' + ', '.join(others[:8]) if others else ''})"
        )
    stl = [f for f in meshes if f.suffix.lower() == ".stl"]
    if stl:
        raise MeshError(f"poses: {stl[0]}: {_STL_MESSAGE}")
    kinds = sorted({f.suffix.lower() for f in meshes})
    if len(kinds) > 1:
        raise MeshError(
            f"poses: the directory {d} mixes mesh formats ({', '.join(kinds)}), "
            "probably the same poses twice; pass a glob such as "
            f"'{d / ('*' + kinds[0])}' or a list of files"
        )
    meshes.sort(key=lambda f: natural_key(f.name))
    return [(f, f"poses[{k}]") for k, f in enumerate(meshes)]


# ---------------------------------------------------------------------------
# text scans
# ---------------------------------------------------------------------------

_SLASH_RE = re.compile(rb"/\S*")
_WS = (32, 9, 13, 10)  # bytes that may follow a record keyword


class _Scan:
    """What a text scan found: positions, faces and line numbers.

    Attributes
    ----------
    V : (N, 3) float array
        Coordinates of the vertex records, in file order.
    counts : (G,) int array
        Corners of each face record, in file order.
    corners : (C,) int array
        0-based vertex index of every corner, face after face.
    flines, vlines : (G,) and (N,) int arrays
        1-based line number of each face and vertex record.
    face_bytes : bytes or None
        The OBJ face records verbatim (lets a pose with the same faces reuse
        the rest pose's parse).
    face_need : (G,) int array or None
        How many vertex records must precede each face (OBJ, positive
        indices only).
    """

    __slots__ = ("V", "counts", "corners", "flines", "vlines", "face_bytes", "face_need")

    def __init__(self, V, counts, corners, flines, vlines, face_bytes=None, face_need=None):
        self.V, self.counts, self.corners = V, counts, corners
        self.flines, self.vlines = flines, vlines
        self.face_bytes, self.face_need = face_bytes, face_need


def _floats(tokens):
    return np.fromiter(map(float, tokens), dtype=np.float64, count=len(tokens))


#: integers beyond this are clamped to it (still out of range as an index; no OverflowError)
_INT_CLAMP = 2 ** 62


def _int(token):
    v = int(token)
    return v if -_INT_CLAMP <= v <= _INT_CLAMP else (_INT_CLAMP if v > 0 else -_INT_CLAMP)


def _ints(tokens):
    return np.fromiter(map(_int, tokens), dtype=np.int64, count=len(tokens))


def _first_bad_token(records, lines, conv, width=None):
    """(line, token) of the first token ``conv`` cannot convert."""
    for rec, line in zip(records, lines):
        for t in rec if width is None else rec[:width]:
            try:
                conv(t)
            except ValueError:
                return int(line), t.decode("utf-8", "replace")
    raise AssertionError("no bad token found")  # pragma: no cover


def _runs(idx):
    """(first, last) of each run of consecutive integers in sorted ``idx``."""
    if not idx.size:
        return []
    cut = np.flatnonzero(np.diff(idx) != 1) + 1
    first = idx[np.concatenate([[0], cut])]
    last = idx[np.concatenate([cut - 1, [idx.size - 1]])]
    return list(zip(first.tolist(), last.tolist()))


def _records(data, starts, ends, idx, key, width, strip_slash=False):
    """Value tokens of the records on lines ``idx``, fast for regular blocks.

    Returns ``(flat, counts)``: the value tokens of every record concatenated
    (only the first ``width`` of a vertex record) and the number of value
    tokens of each record. A block of consecutive records that all have
    ``width`` values is split in one go; other blocks line by line.
    """
    flat, counts = [], []
    for a, b in _runs(idx):
        block = data[starts[a]: ends[b]]
        if strip_slash:
            block = _SLASH_RE.sub(b"", block)
        tok = block.split()
        n = b - a + 1
        if len(tok) == (width + 1) * n and tok[:: width + 1].count(key) == n:
            del tok[:: width + 1]
            flat.extend(tok)
            counts.append(np.full(n, width, dtype=np.int64))
            continue
        lines = [t.split()[1:] for t in block.split(b"\n")]
        counts.append(np.fromiter(map(len, lines), dtype=np.int64, count=n))
        for t in lines:
            flat.extend(t if strip_slash else t[:width])
    counts = np.concatenate(counts) if counts else np.zeros(0, dtype=np.int64)
    return flat, counts


def _scan_obj(path, data, arg, ref=None):
    """Parse the ``v`` and ``f`` records of an OBJ file and check them.

    ``ref`` is the :class:`_Scan` of the rest pose: a pose whose face records
    are byte for byte the rest pose's reuses its face parse.
    """
    buf = np.frombuffer(data, dtype=np.uint8)
    nl = np.flatnonzero(buf == 10)
    starts = np.concatenate([[0], nl + 1])
    ends = np.append(nl, buf.size)
    keep = starts < buf.size
    starts, ends = starts[keep], ends[keep]
    c0 = buf[starts]
    nxt = np.minimum(starts + 1, buf.size - 1)
    c1 = np.where(starts + 1 < buf.size, buf[nxt], 10)
    sep = np.isin(c1, _WS)
    lead = np.flatnonzero((c0 == 32) | (c0 == 9))
    for i in lead.tolist():
        t = data[starts[i]: ends[i]].split()
        if t and t[0] in (b"v", b"f"):
            raise MeshError(
                f"{arg}: {path} line {i + 1}: white space before the "
                f"{t[0].decode()!r} keyword; pymeshlab skips such records, "
                "so remove the leading white space"
            )
    vidx = np.flatnonzero((c0 == 118) & sep)
    fidx = np.flatnonzero((c0 == 102) & sep)
    if not vidx.size:
        raise MeshError(
            f"{arg}: {path} has no vertex ('v x y z') record; expected an OBJ mesh"
        )
    vlines = vidx + 1
    n = vidx.size

    flat, ntok = _records(data, starts, ends, vidx, b"v", 3)
    short = np.flatnonzero(ntok < 3)
    if short.size:
        k = short[0]
        raise MeshError(
            f"{arg}: {path} line {vlines[k]}: vertex record has {ntok[k]} "
            "coordinate(s); expected 'v x y z' with three numbers"
        )
    try:
        V = _floats(flat).reshape(n, 3)
    except ValueError:
        rows = _split_lines(data, starts, ends, vidx)
        for t, line in zip(rows, vlines):
            if len(t) < 3:
                raise MeshError(
                    f"{arg}: {path} line {line}: vertex record has {len(t)} "
                    "coordinate(s); expected 'v x y z' with three numbers"
                ) from None
        line, tok = _first_bad_token(rows, vlines, float, width=3)
        raise MeshError(
            f"{arg}: {path} line {line}: coordinate {tok!r} is not a number; "
            "expected 'v x y z' with three numbers"
        ) from None
    finite = np.isfinite(V).all(axis=1)
    if not finite.all():
        k = int(np.flatnonzero(~finite)[0])
        raise MeshError(
            f"{arg}: {path} line {vlines[k]}: non-finite coordinate in "
            f"{data[starts[vidx[k]]: ends[vidx[k]]].decode('utf-8', 'replace').strip()!r} "
            f"({int((~finite).sum())} such vertices in the file); every vertex "
            "must have finite coordinates (pymeshlab would silently delete it "
            "and shift the indices of all later vertices)"
        )

    flines = fidx + 1
    empty = np.zeros(0, dtype=np.int64)
    if not fidx.size:
        return _Scan(V, empty, empty, flines, vlines, b"", empty)
    face_bytes = b"\n".join(data[starts[a]: ends[b]] for a, b in _runs(fidx))
    face_bytes = face_bytes.replace(b"\r", b"")
    # vertex records before each face: positive indices may refer only to
    # them, negative indices count back from the last of them
    before_face = np.searchsorted(vidx, fidx)
    if (
        ref is not None
        and ref.face_need is not None
        and ref.face_bytes == face_bytes
        and ref.V.shape[0] == n
        and (before_face >= ref.face_need).all()
    ):
        return _Scan(V, ref.counts, ref.corners, flines, vlines, face_bytes, ref.face_need)

    flat, counts = _records(data, starts, ends, fidx, b"f", 3, strip_slash=True)
    short = np.flatnonzero(counts < 3)
    if short.size:
        k = short[0]
        raise MeshError(
            f"{arg}: {path} line {flines[k]}: face has {counts[k]} corner(s); "
            "expected at least 3 ('f i j k')"
        )
    try:
        idx = _ints(flat)
    except ValueError:
        rows = _split_lines(data, starts, ends, fidx, strip_slash=True)
        for t, line in zip(rows, flines):
            if len(t) < 3:
                raise MeshError(
                    f"{arg}: {path} line {line}: face has {len(t)} corner(s); "
                    "expected at least 3 ('f i j k')"
                ) from None
        line, tok = _first_bad_token(rows, flines, int)
        raise MeshError(
            f"{arg}: {path} line {line}: face index {tok!r} is not an integer; "
            "expected 'f i j k' with 1-based vertex indices (or i/t/n)"
        ) from None
    corner_face = np.repeat(np.arange(fidx.size), counts)
    before = before_face[corner_face]
    bad = np.flatnonzero(idx == 0)
    if bad.size:
        raise MeshError(
            f"{arg}: {path} line {flines[corner_face[bad[0]]]}: face index 0; "
            "OBJ vertex indices start at 1 (is the file written 0-based? add 1 "
            "to every face index)"
        )
    bad = np.flatnonzero(idx > before)
    if bad.size:
        c = bad[0]
        if idx[c] > n:
            why = f"the file has only {n} 'v' records"
        else:
            why = (
                f"only {before[c]} 'v' records come before this line (OBJ faces "
                "may only refer to vertices defined above them)"
            )
        raise MeshError(
            f"{arg}: {path} line {flines[corner_face[c]]}: face index {idx[c]} "
            f"is out of range: {why}"
        )
    zero_based = np.where(idx > 0, idx - 1, before + idx)
    bad = np.flatnonzero(zero_based < 0)
    if bad.size:
        c = bad[0]
        raise MeshError(
            f"{arg}: {path} line {flines[corner_face[c]]}: relative face index "
            f"{idx[c]} is out of range: only {before[c]} 'v' records come "
            "before this line"
        )
    _check_repeats(path, arg, counts, zero_based, flines)
    face_need = None
    if (idx > 0).all():
        face_need = np.maximum.reduceat(idx, np.cumsum(counts) - counts)
    return _Scan(V, counts, zero_based, flines, vlines, face_bytes, face_need)


def _split_lines(data, starts, ends, idx, strip_slash=False):
    """Value tokens of each record line (slow path, for error messages)."""
    out = []
    for i in idx.tolist():
        line = data[starts[i]: ends[i]]
        if strip_slash:
            line = _SLASH_RE.sub(b"", line)
        out.append(line.split()[1:])
    return out


def _check_repeats(path, arg, counts, corners, flines):
    """Refuse faces that use one vertex twice (pymeshlab drops them)."""
    tri = counts == 3
    off = np.concatenate([[0], np.cumsum(counts)[:-1]])
    if tri.any():
        t = corners[off[tri][:, None] + np.arange(3)]
        rep = (t[:, 0] == t[:, 1]) | (t[:, 1] == t[:, 2]) | (t[:, 0] == t[:, 2])
        if rep.any():
            k = np.flatnonzero(tri)[np.flatnonzero(rep)[0]]
            raise MeshError(
                f"{arg}: {path} line {flines[k]}: degenerate face uses a vertex "
                f"twice ({int(rep.sum())} such triangles); remove degenerate "
                "faces (pymeshlab would drop them)"
            )
    for k in np.flatnonzero(~tri):
        c = corners[off[k]: off[k] + counts[k]]
        if np.unique(c).size < c.size:
            raise MeshError(
                f"{arg}: {path} line {flines[k]}: degenerate face uses a vertex "
                "twice; remove degenerate faces (pymeshlab would drop them)"
            )


def _scan_off(path, data, arg):
    """Parse an ASCII OFF file and check it; returns a :class:`_Scan`."""
    records = []  # (line number, tokens) of the non-blank lines
    for i, raw in enumerate(data.splitlines(), start=1):
        tok = raw.split(b"#", 1)[0].split()
        if tok:
            records.append((i, tok))
    if not records:
        raise MeshError(f"{arg}: {path} holds no data (only blank lines or comments)")
    line, head = records[0]
    key = head[0]
    if not key.endswith(b"OFF"):
        raise MeshError(
            f"{arg}: {path} line {line}: expected the OFF header keyword "
            f"'OFF', got {key.decode('utf-8', 'replace')!r}"
        )
    prefix = key[:-3]
    if any(t.upper() == b"BINARY" for t in head[1:]):
        raise MeshError(
            f"{arg}: {path}: binary OFF is not supported (it cannot be checked "
            "line by line); save it as ASCII OFF, OBJ or PLY"
        )
    if prefix.strip(b"STCN"):
        raise MeshError(
            f"{arg}: {path} line {line}: OFF variant {key.decode('utf-8', 'replace')!r} "
            "is not supported (only 3D [ST][C][N]OFF); save it as 3D ASCII OFF, "
            "OBJ or PLY"
        )
    rest = head[1:]
    r = 1
    if not rest:
        if len(records) < 2:
            raise MeshError(f"{arg}: {path}: the vertex and face counts are missing")
        line, rest = records[1]
        r = 2
    try:
        nv, nf = int(rest[0]), int(rest[1])
    except (ValueError, IndexError):
        raise MeshError(
            f"{arg}: {path} line {line}: expected the counts 'n_vertices "
            f"n_faces n_edges', got {b' '.join(rest).decode('utf-8', 'replace')!r}"
        ) from None
    if nv <= 0 or nf < 0:
        raise MeshError(
            f"{arg}: {path} line {line}: the header declares {nv} vertices and "
            f"{nf} faces; expected at least one vertex"
        )
    vrec = records[r: r + nv]
    frec = records[r + nv: r + nv + nf]
    if len(vrec) < nv or len(frec) < nf:
        raise MeshError(
            f"{arg}: {path}: the header (line {line}) declares {nv} vertices "
            f"and {nf} faces, {nv + nf} data lines, but only "
            f"{len(records) - r} follow it; fix the counts or the file"
        )
    if len(records) > r + nv + nf:
        raise MeshError(
            f"{arg}: {path} line {records[r + nv + nf][0]}: more data lines "
            f"than the {nv} vertices and {nf} faces the header declares; fix "
            "the counts"
        )
    vlines = np.array([ln for ln, _ in vrec], dtype=np.int64)
    vtok = [t for _, t in vrec]
    for (ln, t) in vrec:
        if len(t) < 3:
            raise MeshError(
                f"{arg}: {path} line {ln}: vertex line has {len(t)} "
                "coordinate(s); expected 'x y z'"
            )
    try:
        V = _floats([c for t in vtok for c in t[:3]]).reshape(-1, 3)
    except ValueError:
        ln, tok = _first_bad_token(vtok, vlines, float, width=3)
        raise MeshError(
            f"{arg}: {path} line {ln}: coordinate {tok!r} is not a number; "
            "expected 'x y z' with three numbers"
        ) from None
    finite = np.isfinite(V).all(axis=1)
    if not finite.all():
        k = int(np.flatnonzero(~finite)[0])
        raise MeshError(
            f"{arg}: {path} line {vlines[k]}: non-finite coordinate "
            f"({int((~finite).sum())} such vertices in the file); every vertex "
            "must have finite coordinates"
        )
    flines = np.array([ln for ln, _ in frec], dtype=np.int64)
    counts = np.zeros(nf, dtype=np.int64)
    corners = []
    for k, (ln, t) in enumerate(frec):
        try:
            c = int(t[0])
            ids = [int(x) for x in t[1: 1 + c]]
        except ValueError:
            raise MeshError(
                f"{arg}: {path} line {ln}: expected a face 'k i_1 ... i_k' of "
                f"integers, got {b' '.join(t).decode('utf-8', 'replace')!r}"
            ) from None
        if c < 3 or len(ids) < c:
            raise MeshError(
                f"{arg}: {path} line {ln}: face declares {c} corner(s) and "
                f"lists {len(ids)}; expected 'k i_1 ... i_k' with k >= 3"
            )
        bad = [x for x in ids if not 0 <= x < nv]
        if bad:
            raise MeshError(
                f"{arg}: {path} line {ln}: face index {bad[0]} is out of range; "
                f"OFF indices are 0-based and the file has {nv} vertices"
            )
        counts[k] = c
        corners.extend(ids)
    corners = np.array(corners, dtype=np.int64)
    _check_repeats(path, arg, counts, corners, flines)
    return _Scan(V, counts, corners, flines, vlines)


def _ply_header(path, data, arg):
    """(format, n_vertices, n_faces) from a PLY header."""
    end = data.find(b"end_header")
    if not data.startswith(b"ply") or end < 0:
        raise MeshError(
            f"{arg}: {path} is not a PLY file (it must start with 'ply' and "
            "have an 'end_header' line)"
        )
    fmt, nv, nf = None, None, 0
    for raw in data[:end].splitlines():
        t = raw.split()
        if len(t) >= 2 and t[0] == b"format":
            fmt = t[1].decode("ascii", "replace")
        elif len(t) >= 3 and t[0] == b"element":
            try:
                count = int(t[2])
            except ValueError:
                raise MeshError(
                    f"{arg}: {path}: bad PLY element line "
                    f"{raw.decode('utf-8', 'replace')!r}"
                ) from None
            if t[1] == b"vertex":
                nv = count
            elif t[1] == b"face":
                nf = count
    if nv is None:
        raise MeshError(f"{arg}: {path}: the PLY header declares no 'element vertex'")
    return fmt, nv, nf


# ---------------------------------------------------------------------------
# loading
# ---------------------------------------------------------------------------


def load_mesh(path):
    """Read one triangle mesh, keeping the file's vertex order exactly.

    Parameters
    ----------
    path : str or os.PathLike
        An OBJ, PLY or OFF file (STL is refused: it does not keep the vertex
        order).

    Returns
    -------
    V : (N, 3) float array
        Vertex positions (float64), in the order of the file.
    F : (F, 3) int array
        Triangles (int64), 0-based indices into ``V``, in the order of the
        file's faces. Polygons are triangulated by pymeshlab (a fan for
        convex polygons, ear cutting otherwise), each in place.

    Raises
    ------
    MeshError
        If the file is missing, empty, of an unsupported format (STL, binary
        OFF) or unreadable by pymeshlab; if a vertex coordinate is not a
        number or not finite; if a face index is 0, out of range or refers
        forward in an OBJ, or is out of range in an OFF; if a face has fewer
        than three corners or repeats a vertex; if an OBJ record starts with
        white space (pymeshlab would skip it); if pymeshlab's vertices or
        faces differ from the file's. Messages give the file and, for OBJ and
        ASCII OFF, the line.

    Notes
    -----
    The mesh is read by pymeshlab (``MeshSet.load_new_mesh``) and checked
    against the file. OBJ and ASCII OFF files are also parsed as text
    (Python's correctly rounded ``float``): pymeshlab's positions must equal
    that parse, which they do bit for bit on every file measured (the shared
    cat, lion, horse, cube and cylinder animations); should a pymeshlab build
    differ by rounding only (relative 1e-12), the text values are returned,
    and any larger difference is an error. PLY files store their own
    precision (``property float`` is float32); their header counts are
    compared with pymeshlab's (pymeshlab silently deletes non-finite
    vertices, so a NaN shows as a missing vertex). OBJ faces may be written
    ``i``, ``i/t``, ``i//n`` or ``i/t/n``; negative (relative) indices are
    resolved as the OBJ format defines them.
    """
    V, F, _ = _load_mesh(path, "path")
    return V, F


def _load_mesh(path, arg, ref=None):
    """:func:`load_mesh` with the argument name for messages.

    Returns ``(V, F, scan)``, ``scan`` being the text scan of an OBJ or OFF
    file (None for PLY); ``ref`` is the rest pose's scan, see ``_scan_obj``.
    """
    p = _check_file(path, arg)
    suffix = p.suffix.lower()
    data = p.read_bytes()
    if not data.strip():
        raise MeshError(f"{arg}: {p} is empty (only white space)")
    text = None
    ply = None
    if suffix == ".obj":
        text = _scan_obj(p, data, arg, ref)
    elif suffix == ".off":
        text = _scan_off(p, data, arg)
    else:
        ply = _ply_header(p, data, arg)
    V, F = _pymeshlab_read(p, arg)
    n = V.shape[0]
    if text is not None:
        if n != text.V.shape[0]:
            raise MeshError(
                f"{arg}: {p}: pymeshlab read {n} vertices but the file has "
                f"{text.V.shape[0]} vertex records"
            )
        V = _agree_positions(p, arg, V, text.V, text.vlines)
        _agree_faces(p, arg, F, text.counts, text.corners, text.flines)
    else:
        _, nv, nf = ply
        if n != nv:
            raise MeshError(
                f"{arg}: {p}: pymeshlab read {n} vertices but the PLY header "
                f"declares {nv}; pymeshlab silently deletes vertices with NaN or "
                "Inf coordinates (shifting the indices of later vertices): make "
                "every coordinate finite"
            )
        if F.shape[0] < nf:
            raise MeshError(
                f"{arg}: {p}: pymeshlab read {F.shape[0]} triangles but the PLY "
                f"header declares {nf} faces; some faces were dropped (degenerate "
                "or with bad indices): fix them"
            )
        if F.size and (F.min() < 0 or F.max() >= n):
            raise MeshError(f"{arg}: {p}: face indices out of range [0, {n})")
    bad = ~np.isfinite(V).all(axis=1)
    if bad.any():
        raise MeshError(
            f"{arg}: {p}: {int(bad.sum())} vertices have non-finite coordinates "
            f"(first: vertex {int(np.flatnonzero(bad)[0])}); make them finite"
        )
    return V, F, text


def _agree_positions(path, arg, V, Vt, vlines):
    """pymeshlab's positions must be the text's; return the text's."""
    if np.array_equal(V, Vt):
        return V
    close = np.isclose(V, Vt, rtol=1e-12, atol=0.0).all(axis=1)
    if close.all():
        return Vt
    k = int(np.flatnonzero(~close)[0])
    raise MeshError(
        f"{arg}: {path} line {vlines[k]}: pymeshlab read vertex {k} as "
        f"{V[k].tolist()} but the text says {Vt[k].tolist()}; rewrite the "
        "coordinates as plain decimal numbers"
    )


def _agree_faces(path, arg, F, counts, corners, flines):
    """pymeshlab's triangles must be the file's faces (triangulated)."""
    expected = int((counts - 2).sum())
    if F.shape[0] != expected:
        raise MeshError(
            f"{arg}: {path}: pymeshlab read {F.shape[0]} triangles but the "
            f"file's {counts.size} faces give {expected}; some faces were lost "
            "or added"
        )
    if not counts.size:
        return
    tri_off = np.concatenate([[0], np.cumsum(counts - 2)[:-1]])
    cor_off = np.concatenate([[0], np.cumsum(counts)[:-1]])
    tri = counts == 3
    if tri.all():
        ok = (F == corners.reshape(-1, 3)).all(axis=1)
    else:
        ok = np.ones(counts.size, dtype=bool)
        t = np.flatnonzero(tri)
        ok[t] = (F[tri_off[t]] == corners[cor_off[t][:, None] + np.arange(3)]).all(axis=1)
        for k in np.flatnonzero(~tri):
            poly = corners[cor_off[k]: cor_off[k] + counts[k]]
            got = F[tri_off[k]: tri_off[k] + counts[k] - 2]
            ok[k] = np.isin(got, poly).all()
    if not ok.all():
        k = int(np.flatnonzero(~ok)[0])
        raise MeshError(
            f"{arg}: {path} line {flines[k]}: pymeshlab's triangles differ from "
            "this face of the file; the file's faces cannot be trusted to "
            "pymeshlab"
        )


def load_animation(rest, poses):
    """Read a rest mesh and its deformed poses.

    Parameters
    ----------
    rest : str or os.PathLike
        The rest mesh (OBJ, PLY or OFF).
    poses : str, os.PathLike or list of those
        The deformed poses: a directory (every OBJ, PLY or OFF file in it, in
        natural order: ``2.obj`` before ``10.obj``; other files are ignored),
        a glob pattern (its matches in natural order) or a list of files
        (taken in the order given). A single existing file is one pose.

    Returns
    -------
    Animation
        ``rest`` (N, 3), ``faces`` (F, 3) of the rest mesh and ``poses``
        (P, N, 3); unpacks as ``rest, faces, poses = load_animation(...)``.

    Raises
    ------
    MeshError
        For every problem of :func:`load_mesh`, naming the file; if there is
        no pose (empty directory or list, glob matching nothing); if a file is
        listed twice among the poses; if a directory mixes formats or holds
        STL files; if a pose's vertex count differs from the rest pose's
        (naming the pose file and both counts).

    Warns
    -----
    MeshWarning
        If vertices of the rest mesh belong to no face (how many and the first
        few indices): they have no one-ring. If poses have a face list
        different from the rest pose's: poses contribute only positions, the
        faces are the rest mesh's; if such a pose's vertices seem to be in
        another order (the rest faces' edges are over 3x longer on it than its
        own faces' edges). If poses repeat an earlier pose exactly. If the rest
        file is also given as a pose (it then counts as an identity pose).
    """
    rest_path = _check_file(rest, "rest")
    V0, F0, scan0 = _load_mesh(rest_path, "rest")
    if len(F0) == 0:  # before the poses are read: nothing can be skinned without faces
        raise MeshError(f"rest: {rest_path} has {V0.shape[0]} vertices and no faces; hsis "
                        "needs the rest pose as a triangle mesh (its one-rings): export it "
                        "with its faces")
    n = V0.shape[0]
    files = _pose_files(poses)
    seen = {}
    for k, (p, arg) in enumerate(files):
        _check_file(p, arg)
        real = os.path.realpath(p)
        if real in seen:
            raise MeshError(
                f"{arg}: {p} is given twice as a pose (positions {seen[real]} "
                f"and {k}); list every pose once"
            )
        seen[real] = k
    if os.path.realpath(rest_path) in seen:
        warnings.warn(
            f"poses: the rest file {rest_path} is also a pose (position "
            f"{seen[os.path.realpath(rest_path)]}); it counts as an identity "
            "pose",
            MeshWarning,
            stacklevel=2,
        )
    P = np.empty((len(files), n, 3), dtype=np.float64)
    ref = scan0
    other_faces = []
    reordered, n_reordered = None, 0
    for k, (p, arg) in enumerate(files):
        Vp, Fp, scan = _load_mesh(p, arg, ref=ref)
        if scan is not None and scan.face_need is not None:
            ref = scan  # the next pose is most like this one
        if Vp.shape[0] != n:
            raise MeshError(
                f"{arg}: pose file {p} has {Vp.shape[0]} vertices but the rest "
                f"pose {rest_path} has {n}; every pose must have the rest "
                "pose's vertices in the same order"
            )
        P[k] = Vp
        if not np.array_equal(Fp, F0):
            other_faces.append(p)
            ratio = _edge_ratio(Vp, F0, Fp)
            if ratio > _REORDERED_RATIO and reordered is None:
                reordered = (p, ratio)
            n_reordered += ratio > _REORDERED_RATIO
    if reordered is not None:
        warnings.warn(
            f"poses: the vertices of {n_reordered} pose file(s) seem to be in another order "
            f"than the rest pose's (first: {reordered[0]}: the rest mesh's edges are "
            f"{reordered[1]:.1f}x longer on it than the pose's own edges); hsis matches "
            "vertices by their index, so every pose must list them in the rest pose's order",
            MeshWarning,
            stacklevel=2,
        )
    dup = _duplicate_poses(P)
    if dup:
        k, j = dup[0]
        warnings.warn(
            f"poses: {len(dup)} pose file(s) repeat an earlier pose's positions exactly "
            f"(first: {files[k][0]} = {files[j][0]}); a duplicate adds nothing but weight "
            "on that pose: check that the right pose files were given",
            MeshWarning,
            stacklevel=2,
        )
    if other_faces:
        warnings.warn(
            f"poses: {len(other_faces)} of {len(files)} pose file(s) have a "
            f"face list different from the rest pose's (first: {other_faces[0]}); "
            "poses contribute only vertex positions, the faces used are the "
            "rest mesh's",
            MeshWarning,
            stacklevel=2,
        )
    iso = isolated_vertices(one_ring(F0, n))
    if iso.size:
        shown = ", ".join(str(i) for i in iso[:_N_SHOWN])
        more = ", ..." if iso.size > _N_SHOWN else ""
        warnings.warn(
            f"rest: {iso.size} of {n} vertices of {rest_path} belong to no face "
            f"(indices {shown}{more}); they have no one-ring, so their "
            "transformations cannot be estimated from neighbours: remove them "
            "from the mesh or expect them to be flagged",
            MeshWarning,
            stacklevel=2,
        )
    return Animation(V0, F0, P, rest_path, [p for p, _ in files])


#: a pose whose own faces fit it this many times better than the rest mesh's is reordered
_REORDERED_RATIO = 3.0


def _edge_ratio(V, F_rest, F_own):
    """Mean edge length on ``V`` of the rest faces over that of the pose's own faces.

    About 1 for a pose whose face list differs but whose vertices are in the
    rest order; large when the vertices were reordered (the rest faces then
    join far-apart points).
    """
    def mean_edge(F):
        F = np.asarray(F)
        if F.size == 0:
            return np.nan
        return float(np.linalg.norm(V[F] - V[np.roll(F, 1, axis=1)], axis=-1).mean())

    own = mean_edge(F_own)
    return mean_edge(F_rest) / own if own > 0 else 1.0


def _duplicate_poses(P):
    """``[(k, j), ...]``: pose ``k`` has exactly the positions of the earlier pose ``j``."""
    if len(P) < 2:
        return []
    _, first, inverse = np.unique(P.reshape(len(P), -1), axis=0, return_index=True,
                                  return_inverse=True)
    inverse = np.asarray(inverse).ravel()
    return [(k, int(first[inverse[k]])) for k in range(len(P)) if first[inverse[k]] != k]


# ---------------------------------------------------------------------------
# adjacency
# ---------------------------------------------------------------------------


def one_ring(faces, n_vertices):
    """One-ring (edge) adjacency of a triangle mesh.

    Parameters
    ----------
    faces : (F, 3) int array
        Triangles, 0-based vertex indices.
    n_vertices : int
        N, the number of vertices (vertices in no face get an empty ring).

    Returns
    -------
    (N, N) scipy.sparse.csr_matrix of bool
        ``A[i, j]`` is True iff ``i != j`` share an edge of some triangle:
        symmetric, no diagonal, sorted indices. The ring of vertex ``i`` is
        ``A.indices[A.indptr[i]:A.indptr[i + 1]]``.

    Notes
    -----
    Computed from the face array with scipy.sparse (the faces themselves come
    from pymeshlab in :func:`load_mesh`), which gives the same edges as
    pymeshlab's vertex-face topology without a second pass through it.
    """
    try:
        n = int(n_vertices)
    except (TypeError, ValueError):
        raise MeshError(
            f"n_vertices: expected a non-negative integer, got {n_vertices!r}"
        ) from None
    if n != n_vertices or n < 0:
        raise MeshError(f"n_vertices: expected a non-negative integer, got {n_vertices!r}")
    f = np.asarray(faces)
    if f.size == 0:
        f = f.reshape(0, 3)
    if f.ndim != 2 or f.shape[1] != 3:
        raise MeshError(f"faces: expected an (F, 3) array of triangles, got shape {f.shape}")
    if f.size and not np.issubdtype(f.dtype, np.integer):
        raise MeshError(f"faces: expected integer vertex indices, got dtype {f.dtype}")
    f = f.astype(np.int64, copy=False)
    if f.size and (f.min() < 0 or f.max() >= n):
        raise MeshError(
            f"faces: vertex indices must lie in [0, {n}) for n_vertices={n}, "
            f"got the range [{f.min()}, {f.max()}]"
        )
    i = np.concatenate([f[:, 0], f[:, 1], f[:, 2], f[:, 1], f[:, 2], f[:, 0]])
    j = np.concatenate([f[:, 1], f[:, 2], f[:, 0], f[:, 0], f[:, 1], f[:, 2]])
    keep = i != j
    i, j = i[keep], j[keep]
    A = sp.csr_matrix(
        (np.ones(i.size, dtype=np.int8), (i, j)), shape=(n, n), dtype=np.int8
    )
    A.sum_duplicates()
    A.sort_indices()
    return sp.csr_matrix(
        (np.ones(A.nnz, dtype=bool), A.indices.copy(), A.indptr.copy()), shape=(n, n)
    )


def isolated_vertices(adjacency):
    """Vertices whose one-ring is empty.

    Parameters
    ----------
    adjacency : (N, N) scipy.sparse matrix
        An adjacency such as :func:`one_ring` returns.

    Returns
    -------
    (K,) int array
        Sorted indices of the vertices with no neighbour.
    """
    if not sp.issparse(adjacency):
        raise MeshError(
            "adjacency: expected a scipy.sparse (N, N) matrix such as one_ring "
            f"returns, got {type(adjacency).__name__}"
        )
    A = sp.csr_matrix(adjacency)
    if A.shape[0] != A.shape[1]:
        raise MeshError(f"adjacency: expected a square (N, N) matrix, got shape {A.shape}")
    A.eliminate_zeros()
    return np.flatnonzero(np.diff(A.indptr) == 0).astype(np.int64)
