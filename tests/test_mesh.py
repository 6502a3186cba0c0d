"""Tests of hsis_nlp.mesh: loading animations safely and one-ring adjacency."""

import re
import sys
import warnings

import numpy as np
import pytest
import scipy.sparse as sp

import hsis_nlp.mesh as mesh
from hsis_nlp.errors import MeshError
from hsis_nlp.mesh import (
    Animation,
    MeshWarning,
    isolated_vertices,
    load_animation,
    load_mesh,
    natural_key,
    one_ring,
)

# a tetrahedron: 4 vertices, 4 faces (lines 1-4 are v, 5-8 are f)
TET_V = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])
TET_F = np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]])


def obj_text(V, F=TET_F, face_fmt="{}"):
    lines = ["v {!r} {!r} {!r}".format(*map(float, v)) for v in V]
    lines += ["f " + " ".join(face_fmt.format(i + 1) for i in f) for f in F]
    return "\n".join(lines) + "\n"


def write(dirpath, name, text):
    p = dirpath / name
    p.parent.mkdir(parents=True, exist_ok=True)
    p.write_text(text)
    return p


@pytest.fixture
def tet(tmp_path):
    """A rest tetrahedron and three deformed copies in tmp_path/poses."""
    rest = write(tmp_path, "rest.obj", obj_text(TET_V))
    for k in (1, 2, 10):
        write(tmp_path / "poses", f"{k}.obj", obj_text(TET_V * (1 + k) + k))
    return rest, tmp_path / "poses"


# ---------------------------------------------------------------------------
# basic loading
# ---------------------------------------------------------------------------


def test_load_mesh_obj(tmp_path):
    V, F = load_mesh(write(tmp_path, "t.obj", obj_text(TET_V)))
    assert V.dtype == np.float64 and V.shape == (4, 3)
    assert F.dtype == np.int64 and F.shape == (4, 3)
    np.testing.assert_array_equal(V, TET_V)
    np.testing.assert_array_equal(F, TET_F)


def test_load_mesh_keeps_extra_vertex_fields(tmp_path):
    # 'v x y z w' and 'v x y z r g b' are legal: only x y z are positions
    text = "v 0 0 0 1\nv 1 0 0 0.5 0.5 0.5\nv 0 1 0\nf 1 2 3\n"
    V, F = load_mesh(write(tmp_path, "t.obj", text))
    np.testing.assert_array_equal(V, TET_V[:3])
    np.testing.assert_array_equal(F, [[0, 1, 2]])


def test_load_mesh_crlf_and_tabs(tmp_path):
    text = "v\t0 0 0\r\nv 1  0 0\r\nv 0 1 0\r\nf 1 2 3\r\n"
    V, F = load_mesh(write(tmp_path, "t.obj", text))
    np.testing.assert_array_equal(V, TET_V[:3])
    np.testing.assert_array_equal(F, [[0, 1, 2]])


def test_animation_unpacks_and_properties(tet):
    rest, poses = tet
    anim = load_animation(rest, poses)
    assert isinstance(anim, Animation)
    V, F, P = anim
    assert V.shape == (4, 3) and F.shape == (4, 3) and P.shape == (3, 4, 3)
    assert P.dtype == np.float64
    assert anim.n_vertices == 4 and anim.n_poses == 3 and anim.n_faces == 4
    assert anim.rest_path == rest
    assert [p.name for p in anim.pose_paths] == ["1.obj", "2.obj", "10.obj"]
    assert anim.paths == (rest, *anim.pose_paths)
    assert "n_poses=3" in repr(anim)
    assert anim.one_ring().shape == (4, 4)


# ---------------------------------------------------------------------------
# files that are missing, empty or unreadable
# ---------------------------------------------------------------------------


def test_missing_file(tmp_path):
    with pytest.raises(MeshError, match=r"path: no such file .*nothere\.obj"):
        load_mesh(tmp_path / "nothere.obj")


def test_missing_rest_file_names_argument(tmp_path, tet):
    with pytest.raises(MeshError, match=r"rest: no such file .*nothere\.obj"):
        load_animation(tmp_path / "nothere.obj", tet[1])


def test_a_rest_mesh_without_faces_is_refused_before_the_poses(tmp_path, tet):
    rest = write(tmp_path, "cloud.obj", obj_text(TET_V, F=[]))
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no warning first (it used to warn twice)
        with pytest.raises(MeshError, match=r"rest: .*cloud\.obj has 4 vertices and no faces"):
            load_animation(rest, tet[1])


def test_directory_as_mesh(tmp_path):
    with pytest.raises(MeshError, match="is a directory, expected one mesh file"):
        load_mesh(tmp_path)


@pytest.mark.parametrize("name", ["e.obj", "e.ply", "e.off"])
def test_empty_file(tmp_path, name):
    with pytest.raises(MeshError, match=rf"{re.escape(name)} is empty \(0 bytes\)"):
        load_mesh(write(tmp_path, name, ""))


def test_whitespace_only_file(tmp_path):
    with pytest.raises(MeshError, match=r"w\.obj is empty \(only white space\)"):
        load_mesh(write(tmp_path, "w.obj", "\n  \n\t\n"))


@pytest.mark.parametrize(
    "name, message",
    [
        ("g.obj", r"g\.obj has no vertex \('v x y z'\) record"),
        ("g.ply", r"g\.ply is not a PLY file"),
        ("g.off", r"g\.off line 1: expected the OFF header keyword 'OFF', got 'hello'"),
    ],
)
def test_garbage_file(tmp_path, name, message):
    with pytest.raises(MeshError, match=message):
        load_mesh(write(tmp_path, name, "hello world\n"))


def test_file_pymeshlab_cannot_read(tmp_path):
    # a PLY header promising more vertices than the file holds
    text = (
        "ply\nformat ascii 1.0\nelement vertex 4\nproperty float x\n"
        "property float y\nproperty float z\nelement face 1\n"
        "property list uchar int vertex_indices\nend_header\n"
        "0 0 0\n1 0 0\n0 1 0\n3 0 1 2\n"
    )
    with pytest.raises(MeshError, match=r"pymeshlab cannot read .*trunc\.ply"):
        load_mesh(write(tmp_path, "trunc.ply", text))


def test_unsupported_suffix(tmp_path):
    with pytest.raises(MeshError, match=r"m\.xyz has an unsupported format '\.xyz'"):
        load_mesh(write(tmp_path, "m.xyz", "1 2 3\n"))


STL = (
    "solid a\nfacet normal 0 0 1\nouter loop\nvertex 0 0 0\nvertex 1 0 0\n"
    "vertex 0 1 0\nendloop\nendfacet\nendsolid a\n"
)


def test_stl_refused(tmp_path):
    with pytest.raises(MeshError, match=r"a\.stl: STL is refused.*vertex order.*OBJ or PLY"):
        load_mesh(write(tmp_path, "a.stl", STL))


def test_stl_refused_as_pose(tmp_path, tet):
    stl = write(tmp_path, "p.STL", STL)
    with pytest.raises(MeshError, match=r"poses\[0\]: .*p\.STL: STL is refused"):
        load_animation(tet[0], [stl])
    write(tmp_path / "stl", "1.stl", STL)
    with pytest.raises(MeshError, match=r"1\.stl: STL is refused"):
        load_animation(tet[0], tmp_path / "stl")


def test_pymeshlab_import_error_says_what_to_install(tmp_path, monkeypatch):
    path = write(tmp_path, "t.obj", obj_text(TET_V))
    monkeypatch.setitem(sys.modules, "pymeshlab", None)  # import now fails
    with pytest.raises(ImportError, match=r"apt-get install libgl1 libopengl0"):
        load_mesh(path)


# ---------------------------------------------------------------------------
# OBJ vertex records
# ---------------------------------------------------------------------------


@pytest.mark.parametrize("bad", ["nan", "inf", "-inf", "NaN"])
def test_non_finite_coordinate(tmp_path, bad):
    text = f"v 0 0 0\nv {bad} 0 0\nv 0 1 0\nv 0 0 1\nf 1 3 4\n"
    with pytest.raises(MeshError, match=r"nf\.obj line 2: non-finite coordinate"):
        load_mesh(write(tmp_path, "nf.obj", text))


def test_malformed_coordinate(tmp_path):
    text = "v 0 0 0\nv 1 abc 0\nv 0 1 0\nf 1 2 3\n"
    with pytest.raises(MeshError, match=r"bad\.obj line 2: coordinate 'abc' is not a number"):
        load_mesh(write(tmp_path, "bad.obj", text))


def test_malformed_coordinate_in_irregular_block(tmp_path):
    # a block mixing 3 and 4 values per record takes the line-by-line path
    text = "v 0 0 0 1\nv 1 0 0\nv 0 1 0x1\nf 1 2 3\n"
    with pytest.raises(MeshError, match=r"line 3: coordinate '0x1' is not a number"):
        load_mesh(write(tmp_path, "bad.obj", text))


def test_too_few_coordinates(tmp_path):
    text = "v 0 0 0\nv 1 0\nv 0 1 0\nf 1 2 3\n"
    with pytest.raises(MeshError, match=r"line 2: vertex record has 2 coordinate\(s\)"):
        load_mesh(write(tmp_path, "short.obj", text))


def test_leading_white_space_before_v(tmp_path):
    # pymeshlab skips such a record: the vertex count would no longer match
    text = "v 0 0 0\n  v 1 0 0\nv 0 1 0\nf 1 2 3\n"
    with pytest.raises(MeshError, match=r"lead\.obj line 2: white space before the 'v'"):
        load_mesh(write(tmp_path, "lead.obj", text))


def test_vertex_count_differs_from_pymeshlab(tmp_path, monkeypatch):
    # simulate pymeshlab dropping a vertex the text scan did not flag
    path = write(tmp_path, "t.obj", obj_text(TET_V))
    real = mesh._pymeshlab_read

    def dropping(p, arg):
        V, F = real(p, arg)
        return V[:3], F[:1]

    monkeypatch.setattr(mesh, "_pymeshlab_read", dropping)
    with pytest.raises(
        MeshError, match=r"t\.obj: pymeshlab read 3 vertices but the file has 4 vertex records"
    ):
        load_mesh(path)


def test_positions_differ_from_pymeshlab(tmp_path, monkeypatch):
    path = write(tmp_path, "t.obj", obj_text(TET_V))
    real = mesh._pymeshlab_read

    def shifted(p, arg):
        V, F = real(p, arg)
        V[2, 1] += 0.5
        return V, F

    monkeypatch.setattr(mesh, "_pymeshlab_read", shifted)
    with pytest.raises(MeshError, match=r"t\.obj line 3: pymeshlab read vertex 2 as"):
        load_mesh(path)


def test_faces_differ_from_pymeshlab(tmp_path, monkeypatch):
    path = write(tmp_path, "t.obj", obj_text(TET_V))
    real = mesh._pymeshlab_read

    def lossy(p, arg):
        V, F = real(p, arg)
        return V, F[:3]

    monkeypatch.setattr(mesh, "_pymeshlab_read", lossy)
    msg = r"pymeshlab read 3 triangles but the file's 4 faces give 4"
    with pytest.raises(MeshError, match=msg):
        load_mesh(path)

    def swapped(p, arg):
        V, F = real(p, arg)
        return V, F[[0, 2, 1, 3]]

    monkeypatch.setattr(mesh, "_pymeshlab_read", swapped)
    with pytest.raises(MeshError, match=r"t\.obj line 6: pymeshlab's triangles differ"):
        load_mesh(path)


# ---------------------------------------------------------------------------
# OBJ face records
# ---------------------------------------------------------------------------


def test_zero_based_faces(tmp_path):
    with pytest.raises(
        MeshError, match=r"z\.obj line 5: face index 0; OBJ vertex indices start at 1"
    ):
        load_mesh(write(tmp_path, "z.obj", obj_text(TET_V, TET_F - 1)))


def test_face_index_out_of_range(tmp_path):
    F = TET_F.copy()
    F[2, 1] = 8  # 1-based 9
    with pytest.raises(
        MeshError, match=r"o\.obj line 7: face index 9 is out of range: the file has only 4 'v'"
    ):
        load_mesh(write(tmp_path, "o.obj", obj_text(TET_V, F)))


def test_face_forward_reference(tmp_path):
    text = "v 0 0 0\nf 1 2 3\nv 1 0 0\nv 0 1 0\n"
    with pytest.raises(
        MeshError, match=r"line 2: face index 2 is out of range: only 1 'v' records come before"
    ):
        load_mesh(write(tmp_path, "fw.obj", text))


def test_negative_relative_indices(tmp_path):
    text = "v 0 0 0\nv 1 0 0\nv 0 1 0\nf -3 -1 -2\nv 0 0 1\nf -4 -3 -1\nf 2/1 -2/1 4/1\n"
    V, F = load_mesh(write(tmp_path, "neg.obj", text))
    np.testing.assert_array_equal(F, [[0, 2, 1], [0, 1, 3], [1, 2, 3]])


def test_negative_index_out_of_range(tmp_path):
    text = "v 0 0 0\nv 1 0 0\nv 0 1 0\nf -5 -2 -1\n"
    with pytest.raises(
        MeshError, match=r"line 4: relative face index -5 is out of range: only 3 'v'"
    ):
        load_mesh(write(tmp_path, "neg.obj", text))


@pytest.mark.parametrize("fmt", ["{0}/{0}/{0}", "{0}//{0}", "{0}/{0}"])
def test_faces_with_texture_and_normal_indices(tmp_path, fmt):
    head = "vt 0 0\nvt 1 0\nvt 0 1\nvt 1 1\nvn 0 0 1\nvn 0 1 0\nvn 1 0 0\nvn 1 1 1\n"
    path = write(tmp_path, "s.obj", head + obj_text(TET_V, face_fmt=fmt))
    V, F = load_mesh(path)
    np.testing.assert_array_equal(V, TET_V)
    np.testing.assert_array_equal(F, TET_F)


def test_face_with_two_corners(tmp_path):
    text = "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2\nf 1 2 3\n"
    with pytest.raises(MeshError, match=r"line 4: face has 2 corner\(s\)"):
        load_mesh(write(tmp_path, "two.obj", text))


def test_face_index_not_an_integer(tmp_path):
    text = obj_text(TET_V).replace("f 1 2 4", "f 1 x 4")
    with pytest.raises(MeshError, match=r"line 6: face index 'x' is not an integer"):
        load_mesh(write(tmp_path, "x.obj", text))


@pytest.mark.parametrize("face", ["f 1 1 2", "f 1 2 2 3"])
def test_degenerate_face(tmp_path, face):
    text = f"v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n{face}\n"
    with pytest.raises(MeshError, match=r"line 5: degenerate face uses a vertex twice"):
        load_mesh(write(tmp_path, "deg.obj", text))


def test_polygons_are_triangulated_in_place(tmp_path):
    # triangle, quad, triangle: the quad's two triangles sit between them
    text = (
        "v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nv 0 0 1\n"
        "f 1 2 5\nf 1 2 3 4\nf 2 3 5\n"
    )
    V, F = load_mesh(write(tmp_path, "q.obj", text))
    np.testing.assert_array_equal(F, [[0, 1, 4], [0, 1, 2], [0, 2, 3], [1, 2, 4]])


def test_non_convex_polygon(tmp_path):
    # pymeshlab ear-cuts non-convex polygons: triangles differ from a fan,
    # but each lies in the polygon and there are k - 2 of them
    text = "v 0 0 0\nv 2 0 0\nv 2 2 0\nv 1 0.5 0\nv 0 2 0\nf 1 2 3 4 5\n"
    V, F = load_mesh(write(tmp_path, "nc.obj", text))
    assert F.shape == (3, 3)
    assert set(F.ravel()) == {0, 1, 2, 3, 4}
    assert all(len(set(t)) == 3 for t in F.tolist())


def test_mesh_without_faces(tmp_path):
    V, F = load_mesh(write(tmp_path, "pts.obj", "v 0 0 0\nv 1 0 0\n"))
    assert V.shape == (2, 3) and F.shape == (0, 3)


# ---------------------------------------------------------------------------
# PLY and OFF
# ---------------------------------------------------------------------------


def _pymeshlab_save(path, V, F):
    import pymeshlab

    ms = pymeshlab.MeshSet()
    ms.add_mesh(pymeshlab.Mesh(vertex_matrix=V, face_matrix=F.astype(np.int32)))
    ms.save_current_mesh(str(path))


@pytest.mark.parametrize("suffix", [".ply", ".off", ".obj"])
def test_round_trip_written_by_pymeshlab(tmp_path, suffix):
    rng = np.random.default_rng(0)
    V = rng.normal(size=(4, 3))
    path = tmp_path / f"m{suffix}"
    _pymeshlab_save(path, V, TET_F)
    V2, F2 = load_mesh(path)
    # pymeshlab writes PLY as float32 and text with limited digits
    np.testing.assert_allclose(V2, V, rtol=1e-6, atol=1e-6)
    np.testing.assert_array_equal(F2, TET_F)


PLY_HEAD = (
    "ply\nformat ascii 1.0\nelement vertex {nv}\nproperty double x\n"
    "property double y\nproperty double z\nelement face {nf}\n"
    "property list uchar int vertex_indices\nend_header\n"
)


def ply_text(V, F):
    body = "".join("{!r} {!r} {!r}\n".format(*map(float, v)) for v in V)
    body += "".join("3 {} {} {}\n".format(*f) for f in F)
    return PLY_HEAD.format(nv=len(V), nf=len(F)) + body


def off_text(V, F):
    body = "".join("{!r} {!r} {!r}\n".format(*map(float, v)) for v in V)
    body += "".join("3 {} {} {}\n".format(*f) for f in F)
    return f"OFF\n# a comment\n{len(V)} {len(F)} 0\n" + body


def test_ply_by_hand_is_exact(tmp_path):
    V = TET_V + np.array([0.1, 1 / 3, 0.123456789012345678])
    V2, F2 = load_mesh(write(tmp_path, "m.ply", ply_text(V, TET_F)))
    np.testing.assert_array_equal(V2, V)
    np.testing.assert_array_equal(F2, TET_F)


def test_off_by_hand_is_exact(tmp_path):
    V = TET_V + np.array([0.1, 1 / 3, 0.123456789012345678])
    V2, F2 = load_mesh(write(tmp_path, "m.off", off_text(V, TET_F)))
    np.testing.assert_array_equal(V2, V)
    np.testing.assert_array_equal(F2, TET_F)


def test_ply_non_finite_vertex(tmp_path):
    # pymeshlab deletes the NaN vertex; the header count reveals it
    text = ply_text(TET_V, TET_F).replace("0.0 1.0 0.0", "0.0 nan 0.0")
    with pytest.raises(
        MeshError, match=r"nan\.ply: pymeshlab read 3 vertices but the PLY header declares 4"
    ):
        load_mesh(write(tmp_path, "nan.ply", text))


def test_ply_face_out_of_range(tmp_path):
    F = TET_F.copy()
    F[1, 2] = 7
    with pytest.raises(MeshError, match=r"pymeshlab cannot read .*oor\.ply .*Bad vertex index"):
        load_mesh(write(tmp_path, "oor.ply", ply_text(TET_V, F)))


def test_off_non_finite_vertex(tmp_path):
    text = off_text(TET_V, TET_F).replace("0.0 1.0 0.0", "0.0 inf 0.0")
    with pytest.raises(MeshError, match=r"inf\.off line 6: non-finite coordinate"):
        load_mesh(write(tmp_path, "inf.off", text))


def test_off_malformed_coordinate(tmp_path):
    text = off_text(TET_V, TET_F).replace("0.0 1.0 0.0", "0.0 abc 0.0")
    with pytest.raises(MeshError, match=r"abc\.off line 6: coordinate 'abc' is not a number"):
        load_mesh(write(tmp_path, "abc.off", text))


def test_off_face_out_of_range(tmp_path):
    F = TET_F.copy()
    F[3, 0] = 4
    with pytest.raises(
        MeshError, match=r"oor\.off line 11: face index 4 is out of range; OFF indices are 0-based"
    ):
        load_mesh(write(tmp_path, "oor.off", off_text(TET_V, F)))


def test_off_counts_disagree_with_file(tmp_path):
    text = off_text(TET_V, TET_F).replace("4 4 0", "5 4 0")
    msg = r"declares 5 vertices and 4 faces, 9 data lines, but only 8"
    with pytest.raises(MeshError, match=msg):
        load_mesh(write(tmp_path, "c.off", text))
    text = off_text(TET_V, TET_F).replace("4 4 0", "4 3 0")
    msg = r"line 11: more data lines than the 4 vertices and 3 faces"
    with pytest.raises(MeshError, match=msg):
        load_mesh(write(tmp_path, "c.off", text))


def test_binary_off_refused(tmp_path):
    with pytest.raises(MeshError, match="binary OFF is not supported"):
        load_mesh(write(tmp_path, "b.off", "OFF BINARY\n\x00\x00"))


# ---------------------------------------------------------------------------
# animations: pose lists, order, consistency
# ---------------------------------------------------------------------------


def test_natural_key():
    names = ["10.obj", "2.obj", "1.obj", "pose-11.obj", "pose-9.obj"]
    assert sorted(names, key=natural_key) == [
        "1.obj", "2.obj", "10.obj", "pose-9.obj", "pose-11.obj"
    ]


def test_directory_in_natural_order(tet):
    rest, poses = tet
    write(poses, "notes.txt", "not a mesh\n")  # ignored
    anim = load_animation(rest, poses)
    assert [p.name for p in anim.pose_paths] == ["1.obj", "2.obj", "10.obj"]
    for k, P in zip((1, 2, 10), anim.poses):
        np.testing.assert_array_equal(P, TET_V * (1 + k) + k)


def test_glob_and_list_give_the_same_poses(tet):
    rest, poses = tet
    by_dir = load_animation(rest, poses)
    by_glob = load_animation(rest, str(poses / "*.obj"))
    files = [poses / "1.obj", poses / "2.obj", str(poses / "10.obj")]
    by_list = load_animation(rest, files)
    expected = [poses / n for n in ("1.obj", "2.obj", "10.obj")]
    assert by_glob.pose_paths == by_dir.pose_paths == expected
    np.testing.assert_array_equal(by_glob.poses, by_dir.poses)
    np.testing.assert_array_equal(by_list.poses, by_dir.poses)


def test_list_keeps_the_given_order(tet):
    rest, poses = tet
    anim = load_animation(rest, [poses / "10.obj", poses / "1.obj"])
    assert [p.name for p in anim.pose_paths] == ["10.obj", "1.obj"]
    np.testing.assert_array_equal(anim.poses[0], TET_V * 11 + 10)


def test_single_pose_file(tet):
    rest, poses = tet
    anim = load_animation(rest, str(poses / "2.obj"))
    assert anim.n_poses == 1


def test_no_poses_empty_directory(tmp_path, tet):
    (tmp_path / "empty").mkdir()
    with pytest.raises(MeshError, match=r"poses: the directory .*empty holds no mesh file"):
        load_animation(tet[0], tmp_path / "empty")


def test_no_poses_glob_without_match(tet):
    pattern = str(tet[1] / "*.ply")
    with pytest.raises(MeshError, match=r"poses: the glob .*\*\.ply' matches no file"):
        load_animation(tet[0], pattern)


def test_no_poses_empty_list(tet):
    with pytest.raises(MeshError, match="poses: the list of pose files is empty"):
        load_animation(tet[0], [])


def test_poses_path_that_does_not_exist(tmp_path, tet):
    msg = r"poses: .*nowhere' is neither a file, a directory nor a glob"
    with pytest.raises(MeshError, match=msg):
        load_animation(tet[0], str(tmp_path / "nowhere"))


def test_poses_of_wrong_type(tet):
    with pytest.raises(MeshError, match=r"poses: expected a directory, a glob pattern or a list"):
        load_animation(tet[0], 3)
    with pytest.raises(MeshError, match=r"poses\[1\]: expected a file path, got int"):
        load_animation(tet[0], [tet[1] / "1.obj", 3])


def test_directory_mixing_formats(tmp_path, tet):
    d = tmp_path / "mixed"
    write(d, "1.obj", obj_text(TET_V))
    write(d, "1.ply", ply_text(TET_V, TET_F))
    with pytest.raises(MeshError, match=r"mixes mesh formats \(\.obj, \.ply\)"):
        load_animation(tet[0], d)


def test_duplicate_pose_file(tet):
    rest, poses = tet
    one = poses / "1.obj"
    msg = r"poses\[2\]: .*1\.obj is given twice as a pose \(positions 0 and 2\)"
    with pytest.raises(MeshError, match=msg):
        load_animation(rest, [one, poses / "2.obj", one])
    # another spelling of the same file is the same file
    other = poses / ".." / "poses" / "1.obj"
    with pytest.raises(MeshError, match=r"given twice as a pose \(positions 0 and 1\)"):
        load_animation(rest, [one, other])


def test_rest_file_given_as_a_pose_warns(tet):
    rest, poses = tet
    msg = r"the rest file .*rest\.obj is also a pose \(position 1\)"
    with pytest.warns(MeshWarning, match=msg):
        anim = load_animation(rest, [poses / "1.obj", rest])
    np.testing.assert_array_equal(anim.poses[1], anim.rest)


def test_pose_with_other_vertex_count(tmp_path, tet):
    rest, _ = tet
    small = write(tmp_path, "small.obj", "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n")
    with pytest.raises(
        MeshError,
        match=r"poses\[0\]: pose file .*small\.obj has 3 vertices "
        r"but the rest pose .*rest\.obj has 4",
    ):
        load_animation(rest, [small])


def test_pose_with_other_faces_warns(tmp_path, tet):
    rest, poses = tet
    other = write(tmp_path, "other.obj", obj_text(TET_V + 1, TET_F[::-1]))
    with pytest.warns(
        MeshWarning, match=r"1 of 2 pose file\(s\) have a face list different .*other\.obj"
    ):
        anim = load_animation(rest, [poses / "1.obj", other])
    np.testing.assert_array_equal(anim.faces, TET_F)  # the rest mesh's faces
    np.testing.assert_array_equal(anim.poses[1], TET_V + 1)


def test_pose_without_faces_warns(tmp_path, tet):
    rest, _ = tet
    pts = write(tmp_path, "pts.obj", obj_text(TET_V + 1, F=np.zeros((0, 3), int)))
    with pytest.warns(MeshWarning, match="face list different"):
        anim = load_animation(rest, [pts])
    np.testing.assert_array_equal(anim.poses[0], TET_V + 1)


def test_bad_pose_file_is_named(tet):
    rest, poses = tet
    write(poses, "2.obj", obj_text(TET_V).replace("v 1.0 0.0 0.0", "v 1.0 nan 0.0"))
    with pytest.raises(MeshError, match=r"poses\[1\]: .*2\.obj line 2: non-finite coordinate"):
        load_animation(rest, poses)


def test_pose_reusing_rest_faces_still_checked(tmp_path, tet):
    # a pose with the rest pose's face text but fewer vertices must not slip
    # through the shortcut that reuses the rest pose's face parse
    rest, _ = tet
    text = "\n".join(obj_text(TET_V).splitlines()[1:]) + "\n"  # drop one 'v'
    with pytest.raises(MeshError, match=r"face index 4 is out of range: the file has only 3"):
        load_animation(rest, [write(tmp_path, "p.obj", text)])


def test_isolated_vertex_warns(tmp_path):
    V = np.vstack([TET_V, [[5.0, 5.0, 5.0]]])
    text = obj_text(V)
    rest = write(tmp_path, "iso.obj", text)
    pose = write(tmp_path, "p.obj", text)
    msg = r"1 of 5 vertices .*iso\.obj belong to no face \(indices 4\)"
    with pytest.warns(MeshWarning, match=msg):
        anim = load_animation(rest, [pose])
    assert anim.n_vertices == 5


def test_many_isolated_vertices_listed_briefly(tmp_path):
    V = np.vstack([TET_V, np.arange(24.0).reshape(8, 3)])
    text = obj_text(V)
    rest = write(tmp_path, "iso.obj", text)
    with pytest.warns(MeshWarning, match=r"8 of 12 vertices .* \(indices 4, 5, 6, 7, 8, \.\.\.\)"):
        load_animation(rest, [write(tmp_path, "p.obj", text)])


def test_clean_animation_emits_no_warning(tet):
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        load_animation(*tet)


# ---------------------------------------------------------------------------
# one-ring
# ---------------------------------------------------------------------------


def test_one_ring_tetrahedron():
    A = one_ring(TET_F, 4)
    assert sp.issparse(A) and A.format == "csr" and A.dtype == bool
    assert A.shape == (4, 4)
    assert (A != A.T).nnz == 0  # symmetric
    assert not A.diagonal().any()  # no diagonal
    np.testing.assert_array_equal(np.diff(A.indptr), [3, 3, 3, 3])
    np.testing.assert_array_equal(A.indices[A.indptr[0]: A.indptr[1]], [1, 2, 3])


def test_one_ring_square_and_isolated():
    # two triangles of a square (0-1-2-3) and an unused vertex 4
    F = np.array([[0, 1, 2], [0, 2, 3]])
    A = one_ring(F, 5)
    np.testing.assert_array_equal(np.diff(A.indptr), [3, 2, 3, 2, 0])
    assert A[1, 3] == 0 and A[0, 2] and A[2, 0]
    np.testing.assert_array_equal(isolated_vertices(A), [4])
    assert isolated_vertices(A).dtype == np.int64


def test_one_ring_ignores_repeated_corners():
    A = one_ring(np.array([[0, 0, 1]]), 3)
    assert not A.diagonal().any()
    np.testing.assert_array_equal(A.toarray(), [[0, 1, 0], [1, 0, 0], [0, 0, 0]])
    np.testing.assert_array_equal(isolated_vertices(A), [2])


def test_one_ring_empty_faces():
    A = one_ring(np.zeros((0, 3), dtype=int), 3)
    assert A.shape == (3, 3) and A.nnz == 0
    np.testing.assert_array_equal(isolated_vertices(A), [0, 1, 2])


@pytest.mark.parametrize(
    "faces, n, message",
    [
        (TET_F, 3, r"faces: vertex indices must lie in \[0, 3\)"),
        (TET_F[:, :2], 4, r"faces: expected an \(F, 3\) array"),
        (TET_F.astype(float), 4, "faces: expected integer vertex indices"),
        (TET_F, -1, "n_vertices: expected a non-negative integer"),
        (TET_F, 4.5, "n_vertices: expected a non-negative integer"),
    ],
)
def test_one_ring_bad_input(faces, n, message):
    with pytest.raises(MeshError, match=message):
        one_ring(faces, n)


def test_isolated_vertices_bad_input():
    with pytest.raises(MeshError, match="adjacency: expected a scipy.sparse"):
        isolated_vertices(np.eye(3))


# ---------------------------------------------------------------------------
# the shared animations
# ---------------------------------------------------------------------------


def _plain_parse(path):
    """Vertices and faces of an OBJ by the simplest possible text parse."""
    lines = path.read_text().splitlines()
    V = np.loadtxt([ln for ln in lines if ln.startswith("v ")], usecols=(1, 2, 3))
    F = np.array(
        [[int(t.split("/")[0]) - 1 for t in ln.split()[1:]] for ln in lines if ln.startswith("f ")]
    )
    return V, F


@pytest.mark.parametrize(
    "name", ["cat-poses.obj", "cube.obj", "cat-poses/0003.obj", "horse-gallop.obj"]
)
def test_vertex_order_matches_the_file(shared_data, name):
    path = shared_data / name
    V, F = load_mesh(path)
    Vt, Ft = _plain_parse(path)
    # exact equality: pymeshlab's doubles are the correctly rounded values
    np.testing.assert_array_equal(V, Vt)
    np.testing.assert_array_equal(F, Ft)


def test_shared_cube_animation(shared_data):
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        anim = load_animation(shared_data / "cube.obj", shared_data / "cube")
    assert (anim.n_vertices, anim.n_faces, anim.n_poses) == (1538, 3072, 4)
    assert [p.name for p in anim.pose_paths] == [f"cube-{k}.obj" for k in (1, 2, 3, 4)]
    np.testing.assert_array_equal(anim.poses[2], _plain_parse(shared_data / "cube/cube-3.obj")[0])


def test_shared_horse_gallop_loads_every_pose_in_file_order(shared_data):
    # (its loading time is the benchmark's to measure, not a unit test's)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        anim = load_animation(
            shared_data / "horse-gallop.obj", str(shared_data / "horse-gallop" / "*.obj")
        )
    # the one warning is about the animation's five repeated poses (0028.obj = 0004.obj ...)
    assert [str(w.message).split(" (")[0] for w in caught] == [
        "poses: 5 pose file(s) repeat an earlier pose's positions exactly"]
    assert anim.poses.shape == (48, 8431, 3) and anim.faces.shape == (16843, 3)
    assert anim.pose_paths[0].name == "0001.obj" and anim.pose_paths[-1].name == "0048.obj"
    for k in (0, 47):  # each pose is its own file's positions, in the file order
        np.testing.assert_array_equal(anim.poses[k], _plain_parse(anim.pose_paths[k])[0])
    assert not np.array_equal(anim.poses[0], anim.poses[47])


def test_one_ring_matches_edges_of_shared_mesh(shared_data):
    V, F = load_mesh(shared_data / "cylinder.obj")
    A = one_ring(F, len(V))
    edges = {(int(a), int(b)) for f in F for a, b in ((f[0], f[1]), (f[1], f[2]), (f[2], f[0]))}
    edges |= {(b, a) for a, b in edges}
    coo = A.tocoo()
    assert set(zip(coo.row.tolist(), coo.col.tolist())) == edges
    assert isolated_vertices(A).size == 0
