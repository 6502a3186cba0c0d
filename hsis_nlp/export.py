"""glTF 2.0 binary (.glb) export of an LBS rig with its rest mesh.

What the file holds
-------------------
One scene with one skinned triangle mesh (the rest mesh, ``POSITION`` and
``indices``), one skin with one joint node per handle, and one animation
``"poses"`` with a keyframe per pose (``STEP`` interpolation, pose ``p`` at
time ``p / fps``). A glTF client skins a vertex as

.. math:: v'_i = \\sum_h w_{ih} \\, G_h \\, B_h \\, [v_i; 1],

with :math:`G_h` the joint's world matrix (the product of the TRS matrices
of its ancestors and itself) and :math:`B_h` its inverse bind matrix. The
rig's own reconstruction is :math:`v'_{i,p} = \\sum_h w_{ih} T_{p,h} [v_i; 1]`
(:func:`hsis_nlp.rig.lbs`), so the writer puts joint ``h`` at rest at the
weighted centroid :math:`c_h = \\sum_i w_{ih} v_i / \\sum_i w_{ih}` of its
vertices, sets :math:`B_h = \\mathrm{Tr}(-c_h)` and animates the joint so that
in pose ``p``

.. math:: G_{p,h} = T_{p,h} \\, \\mathrm{Tr}(c_h) = [A \\;|\\; A c_h + t],
          \\qquad T_{p,h} = [A \\;|\\; t],

which makes :math:`G_{p,h} B_h = T_{p,h}` exactly (up to float32 rounding).

How each handle becomes nodes
-----------------------------
A glTF node moves by translation, unit-quaternion rotation and scale only
(a node matrix must decompose into TRS), so:

* **rigid** rigs (every :math:`A` a rotation, :math:`A^T A = I`,
  :math:`\\det A = +1`, to ``RIGID_TOL``): one node per handle, translation
  :math:`A c_h + t` and rotation :math:`A`.
* **affine** rigs whose every :math:`A` has :math:`\\det A > 0`: the SVD
  :math:`A = U \\Sigma V^T` with :math:`U, V \\in SO(3)` and
  :math:`\\Sigma` positive diagonal gives two nodes per handle, a parent
  ``handle_h_scale`` (translation :math:`A c_h + t`, rotation :math:`U`,
  scale :math:`\\Sigma`) and its child, the joint ``handle_h`` (rotation
  :math:`V^T`). The joint's world matrix is
  :math:`\\mathrm{Tr}(A c_h + t) \\, U \\Sigma V^T`, an exact encoding of any
  positive-determinant affine map, shear included, although no single node
  has shear.
* A rig glTF cannot hold raises :class:`~hsis_nlp.errors.ExportError` naming
  what is wrong and the ``hsis skin`` options that give a rig it can hold:
  a handle with a reflection or a singular linear part (:math:`\\det A \\le 0`;
  ``--rigid``), a vertex with more than :data:`MAX_INFLUENCES` non-zero
  weights (``--max-influences 4``), negative weights, or weights that do not
  sum to one.

Weights: per vertex the non-zero weights (those above :data:`WEIGHT_EPS`),
largest first, in ``JOINTS_0``/``WEIGHTS_0`` (4 slots) and, for 5 to 8
influences, ``JOINTS_1``/``WEIGHTS_1``; unused slots have joint 0 and weight
0. They are normalised in float32 as the specification requires (the largest
weight takes up the rounding so that the float sum is 1 to within an ulp).

Axes: glTF is Y up (+Y up, +Z forward, right-handed, metres). With
``up="y"`` (the default) the input's coordinates are written as they are:
the rest mesh and the rig are taken to be Y up already, as OBJ files
usually are. With ``up="z"`` the input is taken to be Z up and is turned
into glTF's axes by the rotation :math:`Q: (x, y, z) \\mapsto (x, z, -y)`;
the transformations are conjugated, :math:`T' = Q T Q^{-1}`, which keeps
them rigid when they are. Units are written as they are.

A float ``_HSIS_VERTEX`` vertex attribute (an application-specific
attribute, as the specification allows) holds each vertex's index in the
rig, so a program that reorders or splits vertices on import can map them
back.

Files are written to a temporary file beside the destination and moved into
place with :func:`os.replace` (:func:`hsis_nlp.output.atomic_open`): a reader
never sees a half-written file.
"""

import json
import struct
from pathlib import Path
from typing import NamedTuple

import numpy as np
from scipy.spatial.transform import Rotation

from .errors import ExportError
from .output import atomic_open
from .rig import Rig

#: most influences (non-zero weights) per vertex a file holds: two sets of 4
MAX_INFLUENCES = 8

#: a linear part with ``max |A^T A - I| <= RIGID_TOL`` and ``det A > 0`` is a rotation
#: (written as its nearest rotation; loose enough for rigs read from text files,
#: whose 6-7 digits leave ``A^T A - I`` near 1e-6)
RIGID_TOL = 1e-5

#: weights with ``|w| <= WEIGHT_EPS`` are left out (they move a vertex by less
#: than float32 positions resolve); a weight below ``-WEIGHT_EPS`` is refused
WEIGHT_EPS = 1e-8

#: a row of weights may sum to ``1 +- SUM_TOL`` (text files' rounding); it is
#: renormalised on writing
SUM_TOL = 1e-5

#: the hsis skin options that make a rig every glTF client can play exactly
FIX_OPTIONS = "hsis skin --max-influences 4 --rigid"

_GENERATOR = "hsis_nlp (hsis export)"
_GLB_MAGIC = 0x46546C67  # b"glTF"
_CHUNK_JSON = 0x4E4F534A
_CHUNK_BIN = 0x004E4942
_ARRAY_BUFFER = 34962
_ELEMENT_ARRAY_BUFFER = 34963
_FLOAT, _UBYTE, _USHORT, _UINT = 5126, 5121, 5123, 5125
_DTYPES = {_FLOAT: np.float32, _UBYTE: np.uint8, _USHORT: np.uint16, _UINT: np.uint32}
_WIDTH = {"SCALAR": 1, "VEC3": 3, "VEC4": 4, "MAT4": 16}

#: Z up -> glTF's Y up: (x, y, z) -> (x, z, -y)
_Z_UP = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])


class Encoding(NamedTuple):
    """How :func:`glb_bytes` encodes a rig (see :func:`check_exportable`).

    Attributes
    ----------
    kind : {"rigid", "affine"}
        One node per handle, or a scale node above each joint node.
    influences : int
        Most non-zero weights of any vertex (1 .. 8).
    weight_sets : int
        1 (``JOINTS_0``/``WEIGHTS_0``) or 2 (also ``_1``).
    """

    kind: str
    influences: int
    weight_sets: int


def _problems(rig):
    """(problems, encoding or None): what keeps ``rig`` out of a glTF file."""
    problems = []
    w = rig.weights
    neg = w < -WEIGHT_EPS
    if neg.any():
        i, h = np.argwhere(neg)[0]
        problems.append(
            f"{int(neg.any(axis=1).sum())} vertices have negative weights (first: vertex "
            f"{i}, handle {h}, weight {w[i, h]:.3g}); glTF weights must be >= 0"
        )
    kept = np.where(np.abs(w) > WEIGHT_EPS, w, 0.0)
    sums = kept.sum(axis=1)
    off = np.abs(sums - 1.0) > SUM_TOL
    if off.any():
        i = int(np.flatnonzero(off)[0])
        problems.append(
            f"{int(off.sum())} vertices have weights that do not sum to 1 (first: vertex "
            f"{i}, sum {sums[i]:.9g}); glTF needs every vertex's weights to sum to 1"
        )
    counts = (kept != 0).sum(axis=1)
    k = int(counts.max()) if counts.size else 0
    if k > MAX_INFLUENCES:
        over = int((counts > MAX_INFLUENCES).sum())
        i = int(np.argmax(counts))
        problems.append(
            f"{over} of {rig.n_vertices} vertices have more than {MAX_INFLUENCES} non-zero "
            f"weights (vertex {i} has {k}); glTF holds at most {MAX_INFLUENCES} (two sets of "
            "4), and many programs read only 4: make the rig with "
            "`hsis skin --max-influences 4`"
        )
    A = rig.transforms[..., :3]
    det = np.linalg.det(A)
    gram = np.einsum("phki,phkj->phij", A, A) - np.eye(3)
    rigid = bool(np.all(np.abs(gram) <= RIGID_TOL) and np.all(det > 0))
    bad = ~(det > 0)
    if not rigid:
        # the SVD chain needs positive singular values that survive float32
        s_min = np.linalg.svd(A, compute_uv=False)[..., -1]
        bad |= ~(s_min.astype(np.float32) > 0)
    if bad.any():
        p, h = np.argwhere(bad)[0]
        kinds = []
        if (det < 0).any():
            kinds.append(f"{int((det < 0).sum())} reflections (det < 0)")
        if (bad & ~(det < 0)).any():
            kinds.append(f"{int((bad & ~(det < 0)).sum())} singular linear parts (det ~ 0)")
        problems.append(
            f"of the {det.size} handle transformations (poses x handles) "
            f"{' and '.join(kinds)} are not rotation, translation and positive scale "
            f"(first: pose {p}, handle {h}, det {det[p, h]:.3g}); glTF joints cannot "
            "reflect or flatten: make the rig with `hsis skin --rigid`"
        )
    if problems:
        return problems, None
    kind = "rigid" if rigid else "affine"
    k = max(k, 1)
    return problems, Encoding(kind, k, 1 if k <= 4 else 2)


def export_problems(rig):
    """Why a rig cannot be written as glTF, if it cannot.

    Parameters
    ----------
    rig : Rig
        ``weights`` (N, H), ``transforms`` (P, H, 3, 4).

    Returns
    -------
    list of str
        One sentence per problem (empty when :func:`glb_bytes` can write the
        rig exactly); each says which ``hsis skin`` option avoids it.
    """
    if not isinstance(rig, Rig):
        raise ExportError(f"rig: expected a hsis_nlp.Rig, got {type(rig).__name__}")
    return _problems(rig)[0]


def check_exportable(rig):
    """How a rig is encoded in glTF; raises if it cannot be.

    Parameters
    ----------
    rig : Rig
        ``weights`` (N, H), ``transforms`` (P, H, 3, 4).

    Returns
    -------
    Encoding

    Raises
    ------
    ExportError
        The rig has a vertex with more than 8 influences, negative weights,
        weights not summing to one, or a handle transformation with
        ``det <= 0`` (a reflection or a flattening); the message lists every
        problem and the ``hsis skin`` options that avoid them.
    """
    if not isinstance(rig, Rig):
        raise ExportError(f"rig: expected a hsis_nlp.Rig, got {type(rig).__name__}")
    problems, enc = _problems(rig)
    if problems:
        raise ExportError(
            "this rig cannot be written as glTF 2.0: " + "; ".join(problems)
            + f". `{FIX_OPTIONS}` makes a rig that glTF holds exactly"
        )
    return enc


def _check_mesh(rest, faces, rig):
    rest = np.asarray(rest, dtype=float)
    if rest.ndim != 2 or rest.shape[1] != 3:
        raise ExportError(f"rest: expected an (N, 3) array of positions, got shape {rest.shape}")
    if not np.isfinite(rest).all():
        raise ExportError("rest: positions contain NaN or Inf")
    if rest.shape[0] != rig.n_vertices:
        raise ExportError(
            f"rest: the mesh has {rest.shape[0]} vertices but the rig has {rig.n_vertices}; "
            "give the rest mesh the rig was made for"
        )
    faces = np.asarray(faces)
    if faces.ndim != 2 or faces.shape[1] != 3 or faces.shape[0] == 0 or (
        faces.dtype.kind not in "iu"
    ):
        raise ExportError(
            f"faces: expected an (F, 3) integer array of triangles with F >= 1, got shape "
            f"{faces.shape} and dtype {faces.dtype}"
        )
    if faces.min() < 0 or faces.max() >= rest.shape[0]:
        raise ExportError(
            f"faces: vertex indices {faces.min()} .. {faces.max()} are outside 0 .. "
            f"{rest.shape[0] - 1} (faces are 0-based)"
        )
    return rest, faces.astype(np.int64)


def _polar_rotation(A):
    """(..., 3, 3) nearest rotations U V^T of (..., 3, 3) matrices with det > 0."""
    U, _, Vt = np.linalg.svd(A)
    return U @ Vt


def _svd_rotations(A):
    """A = U diag(s) V^T with U, V rotations and s > 0, for det A > 0.

    Parameters
    ----------
    A : (..., 3, 3) float array
        Every matrix with a positive determinant.

    Returns
    -------
    U : (..., 3, 3) float array
    s : (..., 3) float array
    Vt : (..., 3, 3) float array
    """
    U, s, Vt = np.linalg.svd(A)
    # det U det Vt = sign det A = +1: both are rotations or both reflections;
    # flipping the last singular pair's signs makes both rotations
    flip = np.linalg.det(U) < 0
    U[flip, :, 2] *= -1.0
    Vt[flip, 2, :] *= -1.0
    return U, s, Vt


def _quaternions(R):
    """(P, 4) glTF quaternions (x, y, z, w) of (P, 3, 3) rotations, sign-continuous."""
    q = Rotation.from_matrix(R).as_quat()  # scalar last, as glTF
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    for p in range(1, len(q)):  # shortest path between consecutive keys
        if np.dot(q[p], q[p - 1]) < 0:
            q[p] = -q[p]
    return q


class _Builder:
    """Accumulates buffer views and accessors of one binary buffer."""

    def __init__(self):
        self.chunks = []
        self.offset = 0
        self.views = []
        self.accessors = []

    def add(self, array, kind, component, target=None, bounds=False):
        with np.errstate(over="ignore", invalid="ignore"):
            array = np.ascontiguousarray(array, dtype=_DTYPES[component])
        if component == _FLOAT and not np.isfinite(array).all():
            # JSON has no Infinity, and a client cannot skin with it
            raise ExportError(f"glTF: a {kind} accessor (of {array.shape[0]} entries) would "
                              "hold values beyond 32-bit floats (|x| > 3.4e38) or NaN: the mesh "
                              "or the rig's transformations are too large; rescale the "
                              "animation (every pose by the same factor)")
        data = array.tobytes()
        view = {"buffer": 0, "byteOffset": self.offset, "byteLength": len(data)}
        if target is not None:
            view["target"] = target
        self.views.append(view)
        pad = (-len(data)) % 4
        self.chunks.append(data + b"\0" * pad)
        self.offset += len(data) + pad
        acc = {
            "bufferView": len(self.views) - 1,
            "componentType": component,
            "count": int(array.shape[0]),
            "type": kind,
        }
        if bounds:
            flat = array.reshape(array.shape[0], -1)
            acc["min"] = [_number(v) for v in flat.min(axis=0)]
            acc["max"] = [_number(v) for v in flat.max(axis=0)]
        self.accessors.append(acc)
        return len(self.accessors) - 1

    def binary(self):
        return b"".join(self.chunks)


def _number(v):
    """A JSON number that reads back as exactly the float32 / integer value."""
    v = v.item()
    return int(v) if isinstance(v, int) else float(v)


def _slots(weights, n_slots):
    """(N, n_slots) joint indices and float32 weights, largest first, summing to 1."""
    w = np.where(np.abs(weights) > WEIGHT_EPS, weights, 0.0)
    w = np.clip(w, 0.0, None)
    w = w / w.sum(axis=1, keepdims=True)
    if w.shape[1] < n_slots:  # fewer handles than slots: zero columns fill the set
        w = np.hstack([w, np.zeros((w.shape[0], n_slots - w.shape[1]))])
    order = np.argsort(-w, axis=1, kind="stable")[:, :n_slots]
    vals = np.take_along_axis(w, order, axis=1)
    joints = np.where(vals > 0, order, 0)
    vals32 = vals.astype(np.float32)
    # the largest weight takes the float32 rounding of the others
    rest_sum = vals32[:, 1:].astype(np.float64).sum(axis=1)
    vals32[:, 0] = (1.0 - rest_sum).astype(np.float32)
    return joints, vals32


def glb_bytes(rest, faces, rig, fps=24.0, up="y", name="hsis"):
    """The rig and its rest mesh as a glTF 2.0 binary (.glb) file.

    Parameters
    ----------
    rest : (N, 3) float array
        Rest positions :math:`v_i` (the rig's vertex order).
    faces : (F, 3) int array
        0-based triangles of the rest mesh.
    rig : Rig
        ``weights`` (N, H) and ``transforms`` (P, H, 3, 4) taking rest
        positions to each pose; see the module docstring for what can be
        encoded.
    fps : float
        Poses per second: pose ``p`` is the keyframe at time ``p / fps``.
    up : {"y", "z"}
        The input's up axis; see the module docstring.
    name : str
        Name of the mesh, skin and root node.

    Returns
    -------
    bytes
        The .glb file.

    Raises
    ------
    ExportError
        The rig cannot be encoded (:func:`check_exportable`), or the mesh,
        ``fps`` or ``up`` is malformed.
    """
    enc = check_exportable(rig)
    rest, faces = _check_mesh(rest, faces, rig)
    try:
        fps = float(fps)
    except (TypeError, ValueError):
        raise ExportError(f"fps: expected a positive number, got {fps!r}") from None
    if not (np.isfinite(fps) and fps > 0):
        raise ExportError(f"fps: expected a positive number, got {fps!r}")
    with np.errstate(over="ignore", under="ignore"):
        key_times = (np.arange(rig.n_poses, dtype=np.float64) / fps).astype(np.float32)
    if not (np.isfinite(key_times).all() and (np.diff(key_times) > 0).all()):
        # glTF keeps keyframe times as float32, finite and strictly increasing
        raise ExportError(f"fps: {fps:g} poses per second puts the {rig.n_poses} keyframes at "
                          "times that glTF's 32-bit floats cannot hold apart (they overflow "
                          "or coincide); use a usual rate such as 24 or 30")
    if up not in ("y", "z"):
        raise ExportError(f"up: expected 'y' or 'z' (the input's up axis), got {up!r}")
    if not isinstance(name, str):
        raise ExportError(f"name: expected a string (glTF's names are), got {name!r}")

    T = rig.transforms
    if up == "z":
        rest = rest @ _Z_UP.T
        A = _Z_UP @ T[..., :3] @ _Z_UP.T
        t = T[..., 3] @ _Z_UP.T
    else:
        A, t = T[..., :3], T[..., 3]
    W = rig.weights
    P, H = rig.n_poses, rig.n_handles
    N = rest.shape[0]

    # joint rest positions: weighted centroids (the mesh centroid for an unused handle)
    mass = np.clip(W, 0.0, None).sum(axis=0)
    centre = np.where(
        mass[:, None] > 0,
        (np.clip(W, 0.0, None).T @ rest) / np.where(mass > 0, mass, 1.0)[:, None],
        rest.mean(axis=0),
    )
    # G_{p,h} = [A | A c_h + t]
    trans = np.einsum("phij,hj->phi", A, centre) + t  # (P, H, 3)

    b = _Builder()
    attributes = {"POSITION": b.add(rest, "VEC3", _FLOAT, _ARRAY_BUFFER, bounds=True)}
    if N < 2**24:  # float32 holds every index exactly
        attributes["_HSIS_VERTEX"] = b.add(
            np.arange(N, dtype=np.float32), "SCALAR", _FLOAT, _ARRAY_BUFFER
        )
    joints, wts = _slots(W, 4 * enc.weight_sets)
    jtype = _UBYTE if H <= 256 else _USHORT
    for s in range(enc.weight_sets):
        attributes[f"JOINTS_{s}"] = b.add(joints[:, 4 * s:4 * s + 4], "VEC4", jtype,
                                          _ARRAY_BUFFER)
        attributes[f"WEIGHTS_{s}"] = b.add(wts[:, 4 * s:4 * s + 4], "VEC4", _FLOAT,
                                           _ARRAY_BUFFER)
    itype = _USHORT if N <= 65535 else _UINT
    indices = b.add(faces.reshape(-1), "SCALAR", itype, _ELEMENT_ARRAY_BUFFER)

    # inverse bind matrices Tr(-c_h), column-major
    ibm = np.tile(np.eye(4), (H, 1, 1))
    ibm[:, :3, 3] = -centre
    ibm_acc = b.add(ibm.transpose(0, 2, 1).reshape(H, 16), "MAT4", _FLOAT)

    times = b.add(key_times, "SCALAR", _FLOAT, bounds=True)
    samplers, channels = [], []

    def animate(node, path, values):
        kind = {"translation": "VEC3", "rotation": "VEC4", "scale": "VEC3"}[path]
        samplers.append({"input": times, "output": b.add(values, kind, _FLOAT),
                         "interpolation": "STEP"})
        channels.append({"sampler": len(samplers) - 1, "target": {"node": node, "path": path}})

    nodes = [{"name": f"{name}_root", "children": list(range(1, H + 1))}]
    if enc.kind == "rigid":
        joint_nodes = list(range(1, H + 1))
        R = _polar_rotation(A)
        for h in range(H):
            nodes.append({"name": f"handle_{h}", "translation": centre[h].tolist()})
            animate(1 + h, "translation", trans[:, h])
            animate(1 + h, "rotation", _quaternions(R[:, h]))
    else:
        joint_nodes = list(range(H + 1, 2 * H + 1))
        U, s, Vt = _svd_rotations(A)
        for h in range(H):
            nodes.append({"name": f"handle_{h}_scale", "translation": centre[h].tolist(),
                          "children": [H + 1 + h]})
            animate(1 + h, "translation", trans[:, h])
            animate(1 + h, "rotation", _quaternions(U[:, h]))
            animate(1 + h, "scale", s[:, h])
        for h in range(H):
            nodes.append({"name": f"handle_{h}"})
            animate(H + 1 + h, "rotation", _quaternions(Vt[:, h]))
    mesh_node = len(nodes)
    nodes.append({"name": f"{name}_mesh", "mesh": 0, "skin": 0})

    binary = b.binary()
    doc = {
        "asset": {"version": "2.0", "generator": _GENERATOR},
        "scene": 0,
        "scenes": [{"name": name, "nodes": [0, mesh_node]}],
        "nodes": nodes,
        "meshes": [{"name": name, "primitives": [
            {"attributes": attributes, "indices": indices, "mode": 4}]}],
        "skins": [{"name": name, "inverseBindMatrices": ibm_acc, "joints": joint_nodes,
                   "skeleton": 0}],
        "animations": [{"name": "poses", "samplers": samplers, "channels": channels}],
        "accessors": b.accessors,
        "bufferViews": b.views,
        "buffers": [{"byteLength": len(binary)}],
        "extras": {"hsis": {"encoding": enc.kind, "influences": enc.influences,
                            "poses": P, "handles": H, "fps": fps, "up": up}},
    }
    text = json.dumps(doc, separators=(",", ":")).encode("utf-8")
    text += b" " * ((-len(text)) % 4)
    total = 12 + 8 + len(text) + 8 + len(binary)
    return b"".join([
        struct.pack("<III", _GLB_MAGIC, 2, total),
        struct.pack("<II", len(text), _CHUNK_JSON), text,
        struct.pack("<II", len(binary), _CHUNK_BIN), binary,
    ])


def check_glb_name(path, arg="path"):
    """``path`` as a Path; raises :class:`ExportError` unless it ends in ``.glb``."""
    if not str(path).strip():
        raise ExportError(f"{arg}: got an empty name; give a file name, e.g. rig.glb")
    path = Path(path)
    if path.suffix.lower() != ".glb":
        raise ExportError(
            f"{arg} {path}: a glTF binary file must end in .glb, got "
            f"{path.suffix or 'no suffix'!r}"
        )
    return path


def write_glb(path, rest, faces, rig, fps=24.0, up="y", name="hsis"):
    """Write the rig and its rest mesh as a glTF 2.0 binary file.

    Parameters
    ----------
    path : str or os.PathLike
        Destination, normally ``*.glb``; written atomically.
    rest : (N, 3) float array
        Rest positions.
    faces : (F, 3) int array
        0-based triangles.
    rig : Rig
        ``weights`` (N, H), ``transforms`` (P, H, 3, 4).
    fps, up, name
        See :func:`glb_bytes`.

    Returns
    -------
    pathlib.Path
        The file written.

    Raises
    ------
    ExportError
        See :func:`glb_bytes` and :func:`check_glb_name`; nothing is written then.
    """
    path = check_glb_name(path)
    data = glb_bytes(rest, faces, rig, fps=fps, up=up, name=name)
    with atomic_open(path, "wb", error=ExportError) as f:
        f.write(data)
    return path


def read_glb(data):
    """Split a .glb file into its JSON document and binary chunk.

    Parameters
    ----------
    data : bytes or str or os.PathLike
        The file's bytes, or its path.

    Returns
    -------
    doc : dict
        The glTF JSON.
    binary : bytes
        The BIN chunk (empty if there is none).
    """
    if not isinstance(data, (bytes, bytearray)):
        data = Path(data).read_bytes()
    if len(data) < 20:
        raise ExportError(f"not a .glb file: {len(data)} bytes is shorter than a GLB header")
    magic, version, total = struct.unpack_from("<III", data, 0)
    if magic != _GLB_MAGIC or version != 2 or total != len(data):
        raise ExportError(
            f"not a glTF 2.0 binary: magic {magic:#x}, version {version}, length {total} "
            f"of {len(data)} bytes"
        )
    length, kind = struct.unpack_from("<II", data, 12)
    if kind != _CHUNK_JSON:
        raise ExportError("not a glTF 2.0 binary: the first chunk is not JSON")
    doc = json.loads(data[20:20 + length])
    binary = b""
    at = 20 + length
    if at + 8 <= len(data):
        blen, kind = struct.unpack_from("<II", data, at)
        if kind == _CHUNK_BIN:
            binary = bytes(data[at + 8:at + 8 + blen])
    return doc, binary


def accessor_array(doc, binary, index):
    """The values of one accessor of a .glb read by :func:`read_glb`.

    Parameters
    ----------
    doc : dict
    binary : bytes
    index : int
        Accessor index (tightly packed buffer views only, as this module writes).

    Returns
    -------
    (count,) or (count, k) array
        ``k`` components per element (16 for MAT4, column-major).
    """
    acc = doc["accessors"][index]
    view = doc["bufferViews"][acc["bufferView"]]
    dtype = _DTYPES[acc["componentType"]]
    width = _WIDTH[acc["type"]]
    start = view.get("byteOffset", 0) + acc.get("byteOffset", 0)
    out = np.frombuffer(binary, dtype=dtype, count=acc["count"] * width, offset=start)
    return out.reshape(acc["count"], width) if width > 1 else out
