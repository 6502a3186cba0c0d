"""Reconstructed poses as files: the user's names, the rest OBJ's texture and normals."""

import json

import numpy as np
import pytest

from hsis_nlp import HsisError, Rig, load_mesh
from hsis_nlp.cli import main
from hsis_nlp.pose_files import pose_file_names, write_pose_files
from hsis_nlp.synthetic import make_animation, write_animation


def test_pose_file_names():
    assert pose_file_names(["a/1.obj", "a/10.obj", "b/walk.ply"], 3) == ["1.obj", "10.obj",
                                                                       "walk.obj"]
    assert pose_file_names(["a/x.obj", "b/x.obj"], 2) == ["0001-x.obj", "0002-x.obj"]
    assert pose_file_names(None, 2) == ["0001.obj", "0002.obj"]


def _textured_cube(path):
    """A unit cube OBJ: 8 v, 4 vt, 6 flat vn (one per side), quads as v/vt/vn, a material."""
    v = np.array([[x, y, z] for x in (0, 1) for y in (0, 1) for z in (0, 1)], dtype=float)
    quads = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)]
    lines = ["# a textured cube", "mtllib cube.mtl", "o cube"]
    lines += [f"v {a:g} {b:g} {c:g}" for a, b, c in v]
    lines += ["vt 0 0", "vt 1 0", "vt 1 1", "vt 0 1"]
    normals = []
    for q in quads:
        n = np.cross(v[q[1]] - v[q[0]], v[q[2]] - v[q[0]])
        normals.append(n / np.linalg.norm(n))
    lines += [f"vn {a:g} {b:g} {c:g}" for a, b, c in normals]
    lines += ["usemtl skin", "s off"]
    for k, q in enumerate(quads):
        lines.append("f " + " ".join(f"{i + 1}/{t + 1}/{k + 1}" for t, i in enumerate(q)))
    path.write_text("\n".join(lines) + "\n")
    return v, quads


def _records(path, key):
    return [ln for ln in path.read_text().splitlines() if ln.split()[:1] == [key]]


def test_posed_obj_keeps_texture_and_skins_normals(tmp_path):
    rest_file = tmp_path / "cube.obj"
    v, quads = _textured_cube(rest_file)
    rest, faces = load_mesh(rest_file)
    # one handle: pose 0 a shear and scale, pose 1 a rotation with a translation
    A0 = np.array([[1.2, 0.3, 0.0], [0.0, 0.9, 0.2], [0.1, 0.0, 1.1]])
    c, s = np.cos(0.7), np.sin(0.7)
    A1 = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])
    T = np.zeros((2, 1, 3, 4))
    T[0, 0, :, :3], T[1, 0, :, :3] = A0, A1
    T[1, 0, :, 3] = [0.5, -1.0, 2.0]
    rig = Rig(np.ones((8, 1)), T)
    files, kept = write_pose_files(tmp_path / "poses", rig, rest, faces, rest_path=rest_file,
                                   names=["first.obj", "second.obj"])
    assert [f.name for f in files] == ["first.obj", "second.obj"]
    assert kept == ["texture coordinates", "normals (skinned)", "materials"]
    src = rest_file.read_text().splitlines()
    recon = rig.reconstruct(rest)
    for p, f in enumerate(files):
        out = f.read_text().splitlines()
        # everything but the v and vn lines (and one header comment) is the rest file's
        assert [ln for ln in out[1:] if ln.split()[0] not in ("v", "vn")] == \
            [ln for ln in src if ln.split()[0] not in ("v", "vn")]
        pos = np.array([ln.split()[1:] for ln in _records(f, "v")], dtype=float)
        np.testing.assert_allclose(pos, recon[p], atol=1e-9)
        # each side's normal is the normal of that side of the posed cube
        vn = np.array([ln.split()[1:] for ln in _records(f, "vn")], dtype=float)
        for k, q in enumerate(quads):
            n = np.cross(pos[q[1]] - pos[q[0]], pos[q[2]] - pos[q[0]])
            np.testing.assert_allclose(vn[k], n / np.linalg.norm(n), atol=1e-6)
        # and the file reads back as the same mesh
        V, F = load_mesh(f)
        np.testing.assert_array_equal(F, faces)


def test_posed_files_without_obj_template(tmp_path):
    anim = make_animation(n_handles=3, n_poses=2, shape="tube", resolution=8)
    ply = tmp_path / "rest.ply"
    n, f = anim.rest.shape[0], anim.faces.shape[0]
    ply.write_text("ply\nformat ascii 1.0\n"
                   f"element vertex {n}\nproperty double x\nproperty double y\n"
                   f"property double z\nelement face {f}\nproperty list uchar int vertex_indices\n"
                   "end_header\n"
                   + "".join(f"{a!r} {b!r} {c!r}\n" for a, b, c in anim.rest)
                   + "".join(f"3 {a} {b} {c}\n" for a, b, c in anim.faces))
    files, kept = write_pose_files(tmp_path / "out", anim.rig, anim.rest, anim.faces,
                                   rest_path=ply, names=["a", "b"])
    assert [p.name for p in files] == ["a.obj", "b.obj"] and kept == []
    V, F = load_mesh(files[1])
    np.testing.assert_allclose(V, anim.rig.reconstruct(anim.rest)[1], atol=1e-8)


def test_pose_file_errors(tmp_path):
    anim = make_animation(n_handles=3, n_poses=2, shape="tube", resolution=8)
    rest_file = tmp_path / "cube.obj"
    _textured_cube(rest_file)
    with pytest.raises(HsisError, match="'v' lines"):
        write_pose_files(tmp_path / "o", anim.rig, anim.rest, anim.faces, rest_path=rest_file)
    with pytest.raises(HsisError, match="distinct"):
        write_pose_files(tmp_path / "o", anim.rig, anim.rest, anim.faces, names=["a", "a"])


def test_cli_write_poses_keeps_names_and_says_what_it_wrote(tmp_path, capsys):
    anim = make_animation(n_handles=3, n_poses=3, shape="tube", resolution=8, seed=2)
    paths = write_animation(tmp_path / "anim", anim)
    names = ["1.obj", "2.obj", "10.obj"]
    for p, name in zip(paths.poses, names):
        p.rename(p.parent / name)
    out = tmp_path / "out"
    code = main(["skin", str(paths.rest), str(paths.poses[0].parent), "-H", "3", "-o", str(out),
                 "--write-poses", "-q"])
    assert code == 0
    assert sorted(p.name for p in (out / "poses").iterdir()) == sorted(names)
    written = sorted(p.name for p in out.iterdir() if p.name != ".hsis-written.json")
    assert written == ["error.png", "per_pose.png", "poses", "regions.png", "report.json",
                       "rig.glb", "rig.npz"]
    said = capsys.readouterr().out
    assert "rig.npz, report.json, regions.png, error.png, per_pose.png" in said
    assert "poses/: 3 OBJ files, 1.obj ... 10.obj" in said
    rep = json.loads((out / "report.json").read_text())
    assert rep["written_poses"]["files"] == names
    # --no-pictures: no PNG
    code = main(["skin", str(paths.rest), str(paths.poses[0].parent), "-H", "3",
                 "-o", str(tmp_path / "np"), "-q", "--no-pictures"])
    assert code == 0 and not list((tmp_path / "np").glob("*.png"))
    # a rerun into OUT without the pictures and the poses: the earlier run's, which would
    # not belong to the new rig, go (hsis wrote them, unchanged); a file of the user's stays
    (out / "poses" / "NOTES.txt").write_text("mine")
    code = main(["skin", str(paths.rest), str(paths.poses[0].parent), "-H", "2", "-o", str(out),
                 "-q", "--no-pictures"])
    assert code == 0
    assert sorted(p.name for p in out.iterdir() if p.name != ".hsis-written.json") == [
        "poses", "report.json", "rig.glb", "rig.npz"]
    assert [p.name for p in (out / "poses").iterdir()] == ["NOTES.txt"]
