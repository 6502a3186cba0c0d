"""Rig, lbs and the rig / OBJ-sequence file formats."""

import json
import os
import zipfile

import numpy as np
import pytest

from hsis_nlp import rig as rig_mod
from hsis_nlp.errors import HsisError, RigError
from hsis_nlp.rig import (
    Rig,
    lbs,
    load_rig,
    read_skin_text,
    save_rig,
    write_obj_sequence,
    write_skin_text,
)

REFERENCE_RIGS = {
    "cat-poses-10-ssdr.txt": (7207, 10, 9),
    "cat-poses-10-ssd-affine.txt": (7207, 10, 9),
    "horse-gallop-10-ssd-affine.txt": (8431, 10, 48),
    "lion-poses-10-ssd-affine.txt": (5000, 10, 9),
}


def read_obj(path):
    """Tiny OBJ reader for the tests: (vertices (N, 3), 0-based faces (F, 3))."""
    verts, faces = [], []
    with open(path) as f:
        for line in f:
            tok = line.split()
            if tok and tok[0] == "v":
                verts.append([float(t) for t in tok[1:4]])
            elif tok and tok[0] == "f":
                faces.append([int(t.split("/")[0]) - 1 for t in tok[1:]])
    return np.array(verts), np.array(faces, dtype=int)


def random_rig(n_vertices=7, n_handles=3, n_poses=4, k=None, seed=0):
    rng = np.random.default_rng(seed)
    w = rng.random((n_vertices, n_handles))
    if k is not None:  # keep the k largest weights of each vertex
        drop = np.argsort(w, axis=1)[:, : n_handles - k]
        np.put_along_axis(w, drop, 0.0, axis=1)
    w /= w.sum(axis=1, keepdims=True)
    t = rng.normal(size=(n_poses, n_handles, 3, 4))
    return Rig(w, t, {"method": "random", "seed": seed})


def no_temp_files(folder):
    return [p.name for p in folder.iterdir() if p.name.endswith(".tmp")] == []


# ---------------------------------------------------------------------------
# Rig and lbs


def test_lbs_identity_transforms_give_rest():
    rest = np.random.default_rng(1).normal(size=(5, 3))
    eye = np.tile(np.eye(3, 4), (2, 3, 1, 1))  # P=2, H=3
    w = np.full((5, 3), 1 / 3)
    np.testing.assert_allclose(lbs(rest, w, eye), np.stack([rest, rest]))


def test_lbs_matches_per_vertex_loop():
    r = random_rig()
    rest = np.random.default_rng(2).normal(size=(r.n_vertices, 3))
    out = r.reconstruct(rest)
    p, i = 2, 4
    blended = sum(r.weights[i, h] * r.transforms[p, h] for h in range(r.n_handles))
    np.testing.assert_allclose(out[p, i], blended @ np.append(rest[i], 1.0))


def test_rig_rejects_bad_shapes_and_nan():
    with pytest.raises(RigError, match=r"\(P, H, 3, 4\)"):
        Rig(np.ones((3, 2)), np.ones((1, 2, 4, 4)))
    with pytest.raises(RigError, match="same H"):
        Rig(np.ones((3, 2)), np.ones((1, 3, 3, 4)))
    with pytest.raises(RigError, match="NaN"):
        Rig(np.full((3, 2), np.nan), np.ones((1, 2, 3, 4)))


# ---------------------------------------------------------------------------
# .npz


def test_npz_round_trip(tmp_path):
    r = random_rig(k=2)
    path = r.save(tmp_path / "rig.npz")
    assert path == tmp_path / "rig.npz"
    back = load_rig(path)
    np.testing.assert_array_equal(back.weights, r.weights)
    np.testing.assert_array_equal(back.transforms, r.transforms)
    assert back.metadata == r.metadata
    assert no_temp_files(tmp_path)


def test_npz_array_names_and_no_pickle(tmp_path):
    r = random_rig()
    r.metadata["array_like"] = np.arange(3)  # numpy values become JSON lists
    save_rig(tmp_path / "rig.npz", r)
    with np.load(tmp_path / "rig.npz", allow_pickle=False) as z:
        assert sorted(z.files) == ["metadata_json", "transforms", "weights"]
        assert z["metadata_json"].shape == () and z["metadata_json"].dtype.kind == "U"
        assert json.loads(str(z["metadata_json"]))["array_like"] == [0, 1, 2]


def test_npz_without_metadata_is_fine(tmp_path):
    r = random_rig()
    np.savez(tmp_path / "plain.npz", weights=r.weights, transforms=r.transforms)
    assert load_rig(tmp_path / "plain.npz").metadata == {}


def test_save_is_atomic_on_failure(tmp_path, monkeypatch):
    path = tmp_path / "rig.npz"
    random_rig(seed=1).save(path)
    before = path.read_bytes()

    def boom(*args, **kwargs):
        raise OSError("disk full")

    monkeypatch.setattr(rig_mod.np, "savez_compressed", boom)
    with pytest.raises(OSError, match="disk full"):
        random_rig(seed=2).save(path)
    assert path.read_bytes() == before
    assert no_temp_files(tmp_path)


def test_save_rejects_unknown_extension_and_bad_metadata(tmp_path):
    with pytest.raises(RigError, match=r"\.npz .*\.txt"):
        save_rig(tmp_path / "rig.pkl", random_rig())
    r = random_rig()
    r.metadata["f"] = object()
    with pytest.raises(RigError, match="JSON"):
        save_rig(tmp_path / "rig.npz", r)
    with pytest.raises(RigError, match="does not exist"):
        save_rig(tmp_path / "nowhere" / "rig.npz", random_rig())
    assert no_temp_files(tmp_path)


def test_load_missing_file(tmp_path):
    with pytest.raises(RigError, match=r"nothere\.npz not found"):
        load_rig(tmp_path / "nothere.npz")


def test_load_not_a_zip(tmp_path):
    p = tmp_path / "bad.npz"
    p.write_text("hello")
    with pytest.raises(RigError, match=r"bad\.npz: not a readable \.npz rig"):
        load_rig(p)


def test_load_missing_arrays(tmp_path):
    p = tmp_path / "half.npz"
    np.savez(p, weights=np.ones((3, 2)))
    with pytest.raises(RigError, match=r"half\.npz: missing array\(s\) \['transforms'\]"):
        load_rig(p)


def test_load_wrong_shapes(tmp_path):
    p = tmp_path / "shape.npz"
    np.savez(p, weights=np.ones((3, 2)), transforms=np.ones((4, 2, 4, 4)))
    with pytest.raises(RigError, match=r"shape\.npz: .*\(P, H, 3, 4\)"):
        load_rig(p)
    np.savez(p, weights=np.ones((3, 2)), transforms=np.ones((4, 5, 3, 4)))
    with pytest.raises(RigError, match=r"shape\.npz: .*same H"):
        load_rig(p)


def test_load_nan(tmp_path):
    p = tmp_path / "nan.npz"
    t = np.ones((4, 2, 3, 4))
    t[1, 1, 2, 3] = np.nan
    np.savez(p, weights=np.ones((3, 2)), transforms=t)
    with pytest.raises(RigError, match=r"nan\.npz: .*NaN"):
        load_rig(p)


def test_load_object_arrays_refused(tmp_path):
    p = tmp_path / "obj.npz"
    np.savez(p, weights=np.array([None, 1], dtype=object), transforms=np.ones((1, 2, 3, 4)))
    with pytest.raises(RigError, match=r"obj\.npz"):
        load_rig(p)


def test_load_bad_metadata(tmp_path):
    p = tmp_path / "meta.npz"
    r = random_rig()
    np.savez(p, weights=r.weights, transforms=r.transforms, metadata_json=np.array("{not json"))
    with pytest.raises(RigError, match="not valid JSON"):
        load_rig(p)


def test_zip_with_other_extension(tmp_path):
    p = tmp_path / "rig.dat"
    save_rig(tmp_path / "rig.npz", random_rig())
    os.replace(tmp_path / "rig.npz", p)
    assert zipfile.is_zipfile(p)
    with pytest.raises(RigError, match="rename it to end in .npz"):
        load_rig(p)


def test_binary_garbage_is_not_skin_text(tmp_path):
    p = tmp_path / "rig.txt"
    p.write_bytes(bytes(range(256)))
    with pytest.raises(RigError, match="not a text file"):
        load_rig(p)


def test_rig_error_is_hsis_error():
    assert issubclass(RigError, HsisError) and issubclass(RigError, ValueError)


# ---------------------------------------------------------------------------
# SSD skin text

SMALL_SKIN = (
    "#####\r\n"
    "# (c) somebody\r\n"
    "# Running time: 1.5 (s)\r\n"
    "#####\r\n"
    "*OBJFILENAME\r\n"
    "..\\Data\\tiny.obj\r\n"
    "#####\r\n"
    "*BONEANIMATION, BONEINDEX=1, NFRAMES=2\r\n"
    "0 1 0 0 1  0 1 0 2  0 0 1 3  0 0 0 1\r\n"
    "1 2 0 0 0  0 2 0 0  0 0 2 0  0 0 0 1\r\n"
    "*BONEANIMATION, BONEINDEX=0, NFRAMES=2\r\n"
    "0 1 0 0 0  0 1 0 0  0 0 1 0  0 0 0 1\r\n"
    "\r\n"
    "1 0 -1 0 0  1 0 0 0  0 0 1 0.5  0 0 0 1\r\n"
    "*VERTEXWEIGHTS, NVERTICES=3  #(vtx0Based bone0 w0 bone1 w1 ... )\r\n"
    "0  0 1\r\n"
    "2  1 0.25 0 0.75\r\n"
    "1  1 1\r\n"
    "#####\r\n"
)


def test_read_small_skin_text(tmp_path):
    p = tmp_path / "tiny.txt"
    p.write_bytes(SMALL_SKIN.encode())
    r = read_skin_text(p)
    assert (r.n_vertices, r.n_handles, r.n_poses) == (3, 2, 2)
    np.testing.assert_array_equal(r.weights, [[1, 0], [0, 1], [0.75, 0.25]])
    # bone 1, frame 0: identity rotation, translation (1, 2, 3); row-major
    np.testing.assert_array_equal(r.transforms[0, 1], [[1, 0, 0, 1], [0, 1, 0, 2], [0, 0, 1, 3]])
    np.testing.assert_array_equal(r.transforms[1, 0, 0], [0, -1, 0, 0])
    assert r.metadata["obj_filename"] == "..\\Data\\tiny.obj"
    assert r.metadata["running_time_s"] == 1.5
    assert r.metadata["first_frame"] == 0
    # the matrix maps rest positions to the frame
    rest = np.array([[1.0, 0, 0], [0, 1, 0], [0, 0, 1]])
    np.testing.assert_allclose(r.reconstruct(rest)[0, 1], [1, 3, 3])


def test_skin_text_round_trip(tmp_path):
    r = random_rig(n_vertices=20, n_handles=5, n_poses=3, k=4, seed=3)
    r.metadata["obj_filename"] = "thing.obj"
    path = write_skin_text(tmp_path / "rig.txt", r)
    back = load_rig(path)  # dispatch by extension
    np.testing.assert_array_equal(back.weights, r.weights)
    np.testing.assert_array_equal(back.transforms, r.transforms)
    assert back.metadata["obj_filename"] == "thing.obj"
    # any other extension is read as skin text too, and save_rig writes .txt
    save_rig(tmp_path / "rig2.txt", r)
    os.replace(tmp_path / "rig2.txt", tmp_path / "rig2.skin")
    np.testing.assert_array_equal(load_rig(tmp_path / "rig2.skin").weights, r.weights)
    assert no_temp_files(tmp_path)


def test_skin_text_lists_only_nonzero_weights(tmp_path):
    r = random_rig(n_vertices=6, n_handles=5, k=2)
    write_skin_text(tmp_path / "rig.txt", r)
    lines = (tmp_path / "rig.txt").read_text().splitlines()
    start = next(i for i, l in enumerate(lines) if l.startswith("*VERTEXWEIGHTS"))
    assert "NVERTICES=6" in lines[start]
    for line in lines[start + 1 :]:
        assert len(line.split()) == 1 + 2 * 2


def _skin_with(tmp_path, old, new):
    assert old in SMALL_SKIN
    p = tmp_path / "broken.txt"
    p.write_text(SMALL_SKIN.replace(old, new, 1))
    return p


@pytest.mark.parametrize(
    "old, new, message",
    [
        ("1  1 1\r\n", "", r"announces 3 lines but only 2 follow"),
        ("2  1 0.25 0 0.75", "2  7 0.25 0 0.75", r"bone index 7 out of range"),
        ("2  1 0.25 0 0.75", "3  1 0.25 0 0.75", r"vertex index 3 out of range .*0-based"),
        ("2  1 0.25 0 0.75", "1  1 0.25 0 0.75", r"vertex 1 is listed twice"),
        ("2  1 0.25 0 0.75", "2  1 0.25 0", r"odd number"),
        ("0 0 0 1\r\n*VERTEX", "0 0 0.5 1\r\n*VERTEX", r"last row is not 0 0 0 1"),
        ("1 2 0 0 0  0 2 0 0", "1 2 0 0 0  0 2 0", r"17 numbers"),
        ("1 2 0 0 0  0 2 0 0", "1 2 0 x 0  0 2 0 0", r"expected numbers"),
        ("1 2 0 0 0  0 2 0 0", "1 2 0 nan 0  0 2 0 0", r"non-finite"),
        ("BONEINDEX=1, NFRAMES=2\r\n0 1", "BONEINDEX=1, NFRAMES=2\r\n2 1", r"consecutive"),
        ("BONEINDEX=1", "BONEINDEX=3", r"bone indices must be 0 \.\. 1"),
        ("BONEINDEX=1", "BONEINDEX=0", r"bone 0 appears twice"),
        ("NVERTICES=3", "NVERTICE=3", r"lacks NVERTICES"),
        ("*OBJFILENAME", "*SKELETON", r"unknown section \*SKELETON"),
        ("*VERTEXWEIGHTS, NVERTICES=3", "*VERTEXWEIGHTS, NVERTICES=4", r"announces 4 lines"),
    ],
)
def test_skin_text_errors_name_file_and_line(tmp_path, old, new, message):
    p = _skin_with(tmp_path, old, new)
    with pytest.raises(RigError, match=message) as info:
        read_skin_text(p)
    assert "broken.txt" in str(info.value)


def test_skin_text_missing_sections(tmp_path):
    p = tmp_path / "missing.txt"
    p.write_text("# nothing here\n")
    with pytest.raises(RigError, match=r"missing\.txt: no \*BONEANIMATION section"):
        load_rig(p)
    p.write_text(SMALL_SKIN.split("*VERTEXWEIGHTS")[0])
    with pytest.raises(RigError, match=r"missing\.txt: no \*VERTEXWEIGHTS section"):
        load_rig(p)
    p.write_text(SMALL_SKIN.replace("2  1 0.25", "1.5  1 0.25"))
    with pytest.raises(RigError, match="vertex index '1.5' is not an integer"):
        load_rig(p)
    with pytest.raises(RigError, match="not found"):
        read_skin_text(tmp_path / "absent.txt")
    p.write_text("Some notes\nabout a rig\n")
    with pytest.raises(RigError, match=r"missing\.txt: not a rig file: line 1"):
        load_rig(p)
    p.write_text(SMALL_SKIN.replace("*VERTEXWEIGHTS", "stray\r\n*VERTEXWEIGHTS"))
    with pytest.raises(RigError, match="outside any section"):
        load_rig(p)


@pytest.mark.shared_data
@pytest.mark.parametrize("name", sorted(REFERENCE_RIGS))
def test_read_reference_rig_files(shared_data, name, tmp_path):
    n, h, p = REFERENCE_RIGS[name]
    r = load_rig(shared_data / "reference" / name)
    assert (r.n_vertices, r.n_handles, r.n_poses) == (n, h, p)
    assert r.nonzeros_per_vertex() == 4
    np.testing.assert_allclose(r.weights.sum(axis=1), 1.0, atol=5e-6)
    assert r.metadata["first_frame"] == 0
    assert r.metadata["obj_filename"].endswith(name.split("-10-")[0] + ".obj")
    # writing and reading again reproduces the rig exactly
    back = load_rig(write_skin_text(tmp_path / name, r))
    np.testing.assert_array_equal(back.weights, r.weights)
    np.testing.assert_array_equal(back.transforms, r.transforms)


# ---------------------------------------------------------------------------
# OBJ sequences


def test_write_obj_sequence(tmp_path):
    rng = np.random.default_rng(4)
    poses = rng.normal(size=(3, 5, 3))
    faces = np.array([[0, 1, 2], [2, 3, 4]])
    paths = write_obj_sequence(tmp_path / "out", poses, faces)
    assert [p.name for p in paths] == ["0001.obj", "0002.obj", "0003.obj"]
    for p, path in enumerate(paths):
        v, f = read_obj(path)
        np.testing.assert_allclose(v, poses[p], rtol=1e-9, atol=1e-12)
        np.testing.assert_array_equal(f, faces)
    text = paths[0].read_text()
    assert "f 1 2 3\n" in text and "f 3 4 5\n" in text
    assert no_temp_files(tmp_path / "out")


def test_write_obj_sequence_names_and_errors(tmp_path):
    poses = np.zeros((2, 3, 3))
    faces = np.array([[0, 1, 2]])
    paths = write_obj_sequence(tmp_path, poses, faces, names=["a", "b.obj"])
    assert [p.name for p in paths] == ["a.obj", "b.obj"]
    with pytest.raises(RigError, match="1 names given for 2 poses"):
        write_obj_sequence(tmp_path, poses, faces, names=["a"])
    with pytest.raises(RigError, match="0-based"):
        write_obj_sequence(tmp_path, poses, np.array([[1, 2, 3]]))
    with pytest.raises(RigError, match=r"\(P, N, 3\)"):
        write_obj_sequence(tmp_path, np.zeros((2, 3, 2)), faces)
    with pytest.raises(RigError, match="plain file names"):
        write_obj_sequence(tmp_path, poses, faces, names=["x/a", "b"])


@pytest.mark.parametrize("N, H, P", [(0, 2, 3), (5, 0, 3), (5, 2, 0)])
def test_an_empty_rig_is_refused_by_name(N, H, P):
    with pytest.raises(RigError, match=rf"Rig: empty \({N} vertices, {H} handles, {P} poses\)"):
        Rig(np.full((N, H), 1.0 / max(H, 1)), np.zeros((P, H, 3, 4)))
