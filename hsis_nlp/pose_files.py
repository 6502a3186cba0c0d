"""Reconstructed poses as mesh files that keep the rest mesh's texture and normals.

When the rest mesh is an OBJ file, every written pose is a copy of it in
which only the vertex positions (``v`` lines) and normals (``vn`` lines)
change: texture coordinates (``vt``), faces with their ``v/vt/vn`` corners,
groups, smoothing groups, materials (``mtllib``, ``usemtl``) and comments
stay as they are, so a textured model comes back textured.

Normals are the rest file's own, carried along by the skinning: a normal
``n`` used at vertex ``i`` becomes

.. math:: n' \\propto \\operatorname{sign}(\\det A_i) \\operatorname{cof}(A_i) \\, n,
          \\qquad A_i = \\sum_h w_{ih} A_{p,h},

the inverse transpose of the vertex's blended linear part (the cofactor
matrix is :math:`\\det A \\, A^{-T}`), averaged over the vertices that share
``n`` and normalised. This keeps the rest mesh's hard edges and smoothing
where recomputing normals from the posed triangles would not.

Other rest files (PLY, OFF) give plain OBJ files with ``v`` and ``f`` lines
(:func:`hsis_nlp.rig.write_obj_sequence`).
"""

import io
import re
from pathlib import Path

import numpy as np

from .errors import MeshError, RigError
from .output import atomic_open
from .rig import write_obj_sequence

_V = re.compile(rb"^[ \t]*v[ \t]")
_VN = re.compile(rb"^[ \t]*vn[ \t]")
_F = re.compile(rb"^[ \t]*f[ \t]")


def pose_file_names(pose_paths, n_poses):
    """Output names of the written poses: the user's names, as ``.obj``.

    Parameters
    ----------
    pose_paths : sequence of str or os.PathLike, or None
        The files the poses were read from.
    n_poses : int
        P.

    Returns
    -------
    list of P str
        ``walk/12.ply`` -> ``12.obj``; without paths (or if they are not P)
        ``0001.obj ...``; where two poses would get the same name, each
        name is prefixed by its 1-based pose number (``0003-pose.obj``).
    """
    if pose_paths is None or len(pose_paths) != n_poses:
        width = max(4, len(str(n_poses)))
        return [f"{p + 1:0{width}d}.obj" for p in range(n_poses)]
    names = [Path(p).stem + ".obj" for p in pose_paths]
    if len(set(n.lower() for n in names)) != len(names):
        width = max(4, len(str(n_poses)))
        names = [f"{p + 1:0{width}d}-{n}" for p, n in enumerate(names)]
    return names


class _Template:
    """An OBJ file cut into verbatim text and runs of ``v`` / ``vn`` lines.

    Attributes
    ----------
    parts : list
        ``("text", bytes)``, ``("v", first, count, tails)`` or
        ``("vn", first, count)``; ``tails`` is None or a list of the bytes
        after the three coordinates of each ``v`` line (vertex colours).
    n_v, n_vn : int
        Numbers of ``v`` and ``vn`` lines.
    vn_vertex : list of (K,) int arrays
        For each normal, the (0-based) vertices of the face corners that use it.
    """

    def __init__(self, path):
        data = Path(path).read_bytes()
        lines = data.splitlines(keepends=True)
        self.parts = []
        text = []
        n_v = n_vn = 0
        pairs_v, pairs_n = [], []

        def flush():
            if text:
                self.parts.append(("text", b"".join(text)))
                text.clear()

        for line in lines:
            if _V.match(line):
                tok = line.split()
                tail = b" ".join(tok[4:]) if len(tok) > 4 else None
                last = self.parts[-1] if self.parts and not text else None
                if last is not None and last[0] == "v":
                    self.parts[-1] = ("v", last[1], last[2] + 1, last[3])
                    last[3].append(tail)
                else:
                    flush()
                    self.parts.append(("v", n_v, 1, [tail]))
                n_v += 1
            elif _VN.match(line):
                last = self.parts[-1] if self.parts and not text else None
                if last is not None and last[0] == "vn":
                    self.parts[-1] = ("vn", last[1], last[2] + 1)
                else:
                    flush()
                    self.parts.append(("vn", n_vn, 1))
                n_vn += 1
            else:
                if _F.match(line) and n_vn:
                    for corner in line.split()[1:]:
                        f = corner.split(b"/")
                        if len(f) == 3 and f[2]:
                            vi, ni = int(f[0]), int(f[2])
                            pairs_v.append(vi - 1 if vi > 0 else n_v + vi)
                            pairs_n.append(ni - 1 if ni > 0 else n_vn + ni)
                text.append(line)
        flush()
        # runs of plain "v x y z" lines need no per-line tails
        self.parts = [("v", q[1], q[2], None if all(t is None for t in q[3]) else q[3])
                      if q[0] == "v" else q for q in self.parts]
        self.n_v, self.n_vn = n_v, n_vn
        self.corner_v = np.asarray(pairs_v, dtype=np.int64)
        self.corner_n = np.asarray(pairs_n, dtype=np.int64)
        self.rest_normals = np.zeros((n_vn, 3))
        if n_vn:
            vn = [line.split()[1:4] for line in lines if _VN.match(line)]
            self.rest_normals = np.asarray(vn, dtype=float)

    def posed_normals(self, blended):
        """(n_vn, 3) unit normals of one pose.

        Parameters
        ----------
        blended : (N, 3, 3) float array
            Blended linear part :math:`A_i` of every vertex in this pose.
        """
        out = self.rest_normals.copy()
        if not self.corner_v.size:
            return out
        A = blended[self.corner_v]  # (K, 3, 3)
        # cofactor matrix of each A: det(A) A^{-T}, rows from cross products of columns
        c0, c1, c2 = A[:, :, 0], A[:, :, 1], A[:, :, 2]
        cof = np.stack([np.cross(c1, c2), np.cross(c2, c0), np.cross(c0, c1)], axis=2)
        det = np.einsum("kr,kr->k", c0, cof[:, :, 0])
        n = np.einsum("krc,kc->kr", cof, self.rest_normals[self.corner_n])
        n *= np.where(det < 0, -1.0, 1.0)[:, None]
        n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-300)
        acc = np.zeros_like(out)
        np.add.at(acc, self.corner_n, n)
        length = np.linalg.norm(acc, axis=1)
        used = length > 0
        out[used] = acc[used] / length[used, None]
        return out

    def write(self, fh, positions, normals, header, precision):
        fmt = f"%.{precision}g"
        fh.write(header)
        for part in self.parts:
            kind = part[0]
            if kind == "text":
                fh.write(part[1])
            elif kind == "v":
                _, first, count, tails = part
                block = positions[first:first + count]
                if tails is None:
                    buf = io.BytesIO()
                    np.savetxt(buf, block, fmt="v " + " ".join([fmt] * 3))
                    fh.write(buf.getvalue())
                else:
                    for xyz, tail in zip(block, tails):
                        s = "v " + " ".join(fmt % c for c in xyz)
                        fh.write(s.encode() + (b" " + tail if tail else b"") + b"\n")
            else:
                _, first, count = part
                buf = io.BytesIO()
                np.savetxt(buf, normals[first:first + count], fmt="vn " + " ".join(["%.6f"] * 3))
                fh.write(buf.getvalue())


def write_pose_files(out, rig, rest, faces, rest_path=None, names=None, precision=10):
    """Write the rig's reconstruction of every pose as an OBJ file.

    Parameters
    ----------
    out : str, os.PathLike or callable
        Destination folder, created if missing, or ``out(name) -> path``
        giving the file to write for each name (e.g. the ``path`` of an
        :meth:`hsis_nlp.output.OutputDir.batch`).
    rig : Rig
        ``weights`` (N, H) and ``transforms`` (P, H, 3, 4).
    rest : (N, 3) float array
        Rest positions.
    faces : (F, 3) int array
        Triangles of the rest mesh (used when there is no OBJ template).
    rest_path : str or os.PathLike, optional
        The rest mesh file. An ``.obj`` is the template of every pose file
        (see the module docstring); otherwise plain ``v`` / ``f`` files.
    names : sequence of P str, optional
        File names (see :func:`pose_file_names`); default ``0001.obj ...``.
    precision : int
        Significant digits of each coordinate.

    Returns
    -------
    files : list of pathlib.Path
        The files written, in pose order; each written atomically.
    kept : list of str
        What of the rest file each pose file keeps: ``"texture coordinates"``,
        ``"normals (skinned)"``, ``"materials"``; empty for plain files.
    """
    rest = np.asarray(rest, dtype=float)
    P, N = rig.n_poses, rig.n_vertices
    if rest.shape != (N, 3):
        raise RigError(f"rest: expected a ({N}, 3) array (the rig's vertices), "
                       f"got shape {rest.shape}")
    if names is None:
        names = pose_file_names(None, P)
    names = [str(n) if str(n).lower().endswith(".obj") else f"{n}.obj" for n in names]
    if len(names) != P or len(set(names)) != P:
        raise RigError(f"names: expected {P} distinct file names, got {len(names)} "
                       f"({len(set(names))} distinct)")
    recon = rig.reconstruct(rest)
    if callable(out):
        target = out
    else:
        Path(out).mkdir(parents=True, exist_ok=True)
        target = Path(out).joinpath
    if rest_path is None or Path(rest_path).suffix.lower() != ".obj":
        files = []
        for name, pose in zip(names, recon):
            path = Path(target(name))
            files += write_obj_sequence(path.parent, pose[None], faces, names=[path.name],
                                        precision=precision)
        return files, []
    tpl = _Template(rest_path)
    if tpl.n_v != N:
        raise MeshError(f"rest: {rest_path} has {tpl.n_v} 'v' lines but the rig has {N} "
                        "vertices; give the rest mesh the rig was made from")
    raw = Path(rest_path).read_bytes()
    kept = []
    if re.search(rb"(?m)^[ \t]*vt[ \t]", raw):
        kept.append("texture coordinates")
    if tpl.n_vn:
        kept.append("normals (skinned)")
    if re.search(rb"(?m)^[ \t]*(mtllib|usemtl)[ \t]", raw):
        kept.append("materials")
    written = []
    A = rig.transforms[..., :3]  # (P, H, 3, 3)
    for p, name in enumerate(names):
        normals = None
        if tpl.n_vn:
            blended = np.einsum("nh,hrc->nrc", rig.weights, A[p], optimize=True)
            normals = tpl.posed_normals(blended)
        header = (f"# pose {p + 1} of {P} reconstructed by hsis_nlp from the rig; "
                  f"everything but v and vn lines is {Path(rest_path).name}'s\n").encode()
        path = Path(target(name))
        with atomic_open(path, "wb", error=RigError) as fh:
            tpl.write(fh, recon[p], normals, header, int(precision))
        written.append(path)
    return written, kept
