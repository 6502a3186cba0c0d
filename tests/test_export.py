"""glTF 2.0 export (hsis_nlp.export, `hsis export`), checked three ways: a numpy
evaluation of the file by the specification, the Khronos glTF-Validator, and
Blender playing the file back (the last two are outside programs; see
tests/_gltf_tools.py for how they are found and installed)."""

import json

import numpy as np
import pytest

from _gltf_tools import (animation, blender_playback, blender_to_gltf, gltf_skinned_positions,
                         half_diagonal, rig_with, spread_weights, validate, wild_affine)
from hsis_nlp.cli import main
from hsis_nlp.errors import ExportError, HsisError
from hsis_nlp.export import (FIX_OPTIONS, accessor_array, check_exportable, export_problems,
                             glb_bytes, read_glb, write_glb)
from hsis_nlp.rig import Rig, write_obj_sequence


@pytest.fixture(scope="module")
def rigid_anim():
    return animation(affine=False)


@pytest.fixture(scope="module")
def affine_anim():
    return animation(affine=True)


@pytest.fixture(scope="module")
def six_anim():
    return animation(affine=True, n_handles=6, seed=5)


@pytest.fixture(scope="module")
def cases(rigid_anim, affine_anim, six_anim):
    """name -> (rest, faces, rig): the rigs every check runs on."""
    return {
        "rigid_k4": (rigid_anim.rest, rigid_anim.faces, rig_with(rigid_anim, 4)),
        "rigid_k8": (rigid_anim.rest, rigid_anim.faces, rig_with(rigid_anim, 8)),
        "affine_k4": (affine_anim.rest, affine_anim.faces, rig_with(affine_anim, 4)),
        "wild_affine_k8": (affine_anim.rest, affine_anim.faces,
                           rig_with(affine_anim, 8, wild_affine(affine_anim))),
        # fewer handles than the 8 slots of two sets
        "affine_h6_k6": (six_anim.rest, six_anim.faces, rig_with(six_anim, 6)),
        # rounded to 6 decimals, as rigs read from text files are
        "rounded_rigid_k4": (rigid_anim.rest, rigid_anim.faces, Rig(
            np.round(spread_weights(rigid_anim, 4), 6), np.round(rigid_anim.rig.transforms, 6))),
    }


@pytest.fixture(scope="module")
def written(cases, tmp_path_factory):
    """name -> path of the .glb written for each case."""
    d = tmp_path_factory.mktemp("glb")
    return {name: write_glb(d / f"{name}.glb", *case) for name, case in cases.items()}


# ---------------------------------------------------------------------------
# what can be encoded


def test_encodings(cases):
    enc = {name: check_exportable(rig) for name, (_, _, rig) in cases.items()}
    assert enc["rigid_k4"] == ("rigid", 4, 1)
    assert enc["rigid_k8"] == ("rigid", 8, 2)
    assert enc["affine_k4"] == ("affine", 4, 1)
    assert enc["wild_affine_k8"] == ("affine", 8, 2)
    assert enc["affine_h6_k6"] == ("affine", 6, 2)
    assert enc["rounded_rigid_k4"] == ("rigid", 4, 1)
    assert all(export_problems(rig) == [] for _, _, rig in cases.values())


def test_dense_rig_is_refused_with_the_option_that_fixes_it(rigid_anim):
    rig = rig_with(rigid_anim, 9)  # every vertex has all 9 handles
    with pytest.raises(ExportError) as err:
        check_exportable(rig)
    msg = str(err.value)
    assert "more than 8 non-zero weights" in msg and "--max-influences 4" in msg
    assert FIX_OPTIONS in msg
    (problem,) = export_problems(rig)
    assert "424 of 424 vertices" in problem


def test_reflection_is_refused_with_the_option_that_fixes_it(affine_anim):
    T = affine_anim.rig.transforms.copy()
    T[2, 5, :, :3] = T[2, 5, :, :3] @ np.diag([1.0, 1.0, -1.0])  # one reflected handle
    with pytest.raises(ExportError) as err:
        check_exportable(rig_with(affine_anim, 4, T))
    msg = str(err.value)
    assert "1 reflections (det < 0)" in msg and "pose 2, handle 5" in msg
    assert "--rigid" in msg and FIX_OPTIONS in msg


def test_singular_and_dense_problems_are_all_listed(affine_anim):
    T = affine_anim.rig.transforms.copy()
    T[0, 1, :, :3] = 0.0  # flattened to a point
    problems = export_problems(rig_with(affine_anim, 9, T))
    assert len(problems) == 2
    assert "singular" in problems[1] and "--rigid" in problems[1]
    assert "--max-influences 4" in problems[0]


@pytest.mark.shared_data
def test_the_ssdr_reference_rig_is_refused_for_its_one_reflection(shared_data):
    from hsis_nlp.rig import load_rig

    rig = load_rig(shared_data / "reference" / "cat-poses-10-ssdr.txt")
    (problem,) = export_problems(rig)  # its weights' 7-digit rounding is accepted
    assert "1 reflections (det < 0)" in problem and "pose 8, handle 5" in problem
    assert "--rigid" in problem


def test_bad_weights_are_refused(rigid_anim):
    w = spread_weights(rigid_anim, 4)
    neg = w.copy()
    neg[0, np.argmax(neg[0])] += 0.5
    neg[0, np.argsort(neg[0])[-2]] -= 0.5  # sums to 1, one weight negative
    with pytest.raises(ExportError, match="negative weights"):
        check_exportable(Rig(neg, rigid_anim.rig.transforms))
    with pytest.raises(ExportError, match="do not sum to 1"):
        check_exportable(Rig(w * 1.01, rigid_anim.rig.transforms))
    with pytest.raises(ExportError, match="expected a hsis_nlp.Rig"):
        check_exportable(w)


def test_bad_mesh_and_options_are_refused(cases, tmp_path):
    rest, faces, rig = cases["rigid_k4"]
    with pytest.raises(ExportError, match="mesh has 423 vertices but the rig has 424"):
        glb_bytes(rest[:-1], faces, rig)
    with pytest.raises(ExportError, match="outside 0 .. 423"):
        glb_bytes(rest, faces + 1, rig)
    with pytest.raises(ExportError, match=r"\(F, 3\) integer"):
        glb_bytes(rest, faces.astype(float), rig)
    with pytest.raises(ExportError, match="fps: expected a positive number"):
        glb_bytes(rest, faces, rig, fps=0)
    with pytest.raises(ExportError, match="up: expected 'y' or 'z'"):
        glb_bytes(rest, faces, rig, up="x")
    with pytest.raises(ExportError, match="must end in .glb"):
        write_glb(tmp_path / "rig.gltf", rest, faces, rig)
    with pytest.raises(ExportError, match="does not exist"):
        write_glb(tmp_path / "missing" / "rig.glb", rest, faces, rig)
    assert isinstance(ExportError("x"), HsisError)


# ---------------------------------------------------------------------------
# the file itself, read back


@pytest.mark.parametrize("name", ["rigid_k4", "rigid_k8", "affine_k4", "wild_affine_k8",
                                  "affine_h6_k6", "rounded_rigid_k4"])
def test_file_reproduces_every_pose_by_the_specification(cases, written, name):
    rest, _, rig = cases[name]
    doc, binary = read_glb(written[name])
    times, got = gltf_skinned_positions(doc, binary)
    np.testing.assert_allclose(times, np.arange(rig.n_poses) / 24.0, rtol=1e-6)
    want = rig.reconstruct(rest)
    err = np.abs(got - want).max() / half_diagonal(rest)
    assert err < 1e-5, f"{name}: max error {err:.2e} of the half diagonal"
    # and the check can fail: the poses differ from each other by far more
    assert np.abs(got[1:] - want[:-1]).max() / half_diagonal(rest) > 1e-2


def test_file_layout(cases, written):
    rest, faces, rig = cases["rigid_k8"]
    doc, binary = read_glb(written["rigid_k8"])
    prim = doc["meshes"][0]["primitives"][0]
    attrs = prim["attributes"]
    assert set(attrs) == {"POSITION", "_HSIS_VERTEX", "JOINTS_0", "WEIGHTS_0",
                          "JOINTS_1", "WEIGHTS_1"}
    pos = accessor_array(doc, binary, attrs["POSITION"])
    acc = doc["accessors"][attrs["POSITION"]]
    assert acc["min"] == pos.min(axis=0).tolist() and acc["max"] == pos.max(axis=0).tolist()
    np.testing.assert_array_equal(accessor_array(doc, binary, attrs["_HSIS_VERTEX"]),
                                  np.arange(rig.n_vertices))
    np.testing.assert_array_equal(accessor_array(doc, binary, prim["indices"]).reshape(-1, 3),
                                  faces)
    J = np.hstack([accessor_array(doc, binary, attrs[f"JOINTS_{s}"]) for s in (0, 1)])
    W = np.hstack([accessor_array(doc, binary, attrs[f"WEIGHTS_{s}"]) for s in (0, 1)])
    assert W.dtype == np.float32 and (W >= 0).all()
    # normalised in float32: the float32 sum is 1 to within one ulp of 1
    assert np.abs(W.sum(axis=1, dtype=np.float32) - np.float32(1)).max() <= 2 ** -23
    assert (J[W == 0] == 0).all()  # unused slots: joint 0, weight 0
    for j, w in zip(J, W):
        assert len(set(j[w > 0])) == (w > 0).sum()  # no joint twice
    dense = np.zeros_like(rig.weights)
    np.put_along_axis(dense, J, W.astype(float), axis=1)
    np.testing.assert_allclose(dense, rig.weights, atol=1e-7)
    skin = doc["skins"][0]
    assert len(skin["joints"]) == rig.n_handles
    assert len(doc["animations"]) == 1
    keys = {doc["accessors"][s["input"]]["count"] for s in doc["animations"][0]["samplers"]}
    assert keys == {rig.n_poses}
    assert doc["extras"]["hsis"]["encoding"] == "rigid"


def test_affine_file_has_no_shear_in_any_node(cases, written):
    _, _, rig = cases["wild_affine_k8"]
    doc, binary = read_glb(written["wild_affine_k8"])
    assert len(doc["nodes"]) == 2 * rig.n_handles + 2  # root, H scale nodes, H joints, mesh
    assert all("matrix" not in n for n in doc["nodes"])
    for smp, ch in zip(doc["animations"][0]["samplers"], doc["animations"][0]["channels"]):
        v = accessor_array(doc, binary, smp["output"])
        if ch["target"]["path"] == "rotation":
            np.testing.assert_allclose(np.linalg.norm(v, axis=1), 1.0, atol=1e-6)
        if ch["target"]["path"] == "scale":
            assert (v > 0).all()


def test_z_up_input_is_turned_to_y_up(cases):
    rest, faces, rig = cases["affine_k4"]
    doc, binary = read_glb(glb_bytes(rest, faces, rig, up="z"))
    _, got = gltf_skinned_positions(doc, binary)
    want = rig.reconstruct(rest)
    want_y_up = np.stack([want[..., 0], want[..., 2], -want[..., 1]], axis=-1)
    assert np.abs(got - want_y_up).max() / half_diagonal(rest) < 1e-5


def test_fps_sets_the_key_times(cases):
    rest, faces, rig = cases["rigid_k4"]
    doc, binary = read_glb(glb_bytes(rest, faces, rig, fps=30))
    times, _ = gltf_skinned_positions(doc, binary)
    np.testing.assert_allclose(times, np.arange(rig.n_poses) / 30.0, rtol=1e-6)


@pytest.mark.parametrize("fps", [1e-300, 1e300])
def test_fps_whose_key_times_float32_cannot_hold_is_refused(cases, fps):
    # 1e-300: the times overflow float32 (the accessor's max was Infinity, not JSON);
    # 1e300: they all round to 0, not strictly increasing as glTF requires
    rest, faces, rig = cases["rigid_k4"]
    with pytest.raises(ExportError, match="glTF's 32-bit floats cannot hold apart"):
        glb_bytes(rest, faces, rig, fps=fps)


@pytest.mark.parametrize("where", ["mesh", "rig"])
def test_values_beyond_float32_are_refused_not_written_as_infinity(cases, where):
    rest, faces, rig = cases["rigid_k4"]
    if where == "mesh":
        rest = rest * 1e300
    else:
        T = rig.transforms.copy()
        T[..., 3] = 1e39
        rig = Rig(rig.weights, T)
    with pytest.raises(ExportError, match="beyond 32-bit floats"):
        glb_bytes(rest, faces, rig)


@pytest.mark.parametrize("name", [5, None])
def test_a_name_that_is_not_a_string_is_refused(cases, name):
    rest, faces, rig = cases["rigid_k4"]
    with pytest.raises(ExportError, match="name: expected a string"):
        glb_bytes(rest, faces, rig, name=name)


def test_write_is_atomic_and_refusal_writes_nothing(cases, tmp_path):
    rest, faces, rig = cases["rigid_k4"]
    path = write_glb(tmp_path / "a.glb", rest, faces, rig)
    assert path.read_bytes() == glb_bytes(rest, faces, rig)
    dense = rig_with(animation(affine=False), 9)
    with pytest.raises(ExportError):
        write_glb(tmp_path / "b.glb", rest, faces, dense)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.glb"]  # no b.glb, no temp file


# ---------------------------------------------------------------------------
# hsis export


@pytest.fixture
def export_files(tmp_path, rigid_anim):
    rig = rig_with(rigid_anim, 4)
    (rest,) = write_obj_sequence(tmp_path, rigid_anim.rest[None], rigid_anim.faces,
                                 names=["rest"], precision=17)
    return {"rest": rest, "rig": rig.save(tmp_path / "rig.npz"), "arrays": rig,
            "dense": rig_with(rigid_anim, 9).save(tmp_path / "dense.npz")}


def test_cli_export_writes_the_file(export_files, tmp_path, capsys, rigid_anim):
    out = tmp_path / "out.glb"
    code = main(["export", str(export_files["rest"]), str(export_files["rig"]), "-o", str(out)])
    assert code == 0
    assert "4 keyframes at 24 fps" in capsys.readouterr().out
    doc, binary = read_glb(out)
    _, got = gltf_skinned_positions(doc, binary)
    want = export_files["arrays"].reconstruct(rigid_anim.rest)
    assert np.abs(got - want).max() / half_diagonal(rigid_anim.rest) < 1e-5
    # again onto its own file: allowed
    assert main(["export", str(export_files["rest"]), str(export_files["rig"]),
                 "-o", str(out), "--fps", "12"]) == 0


def test_cli_export_refusals(export_files, tmp_path, capsys):
    out = tmp_path / "dense.glb"
    code = main(["export", str(export_files["rest"]), str(export_files["dense"]), "-o", str(out)])
    err = capsys.readouterr().err
    assert code == 2 and "hsis: error:" in err and FIX_OPTIONS in err
    assert not out.exists()
    mine = tmp_path / "mine.glb"
    mine.write_bytes(b"precious")
    code = main(["export", str(export_files["rest"]), str(export_files["rig"]), "-o", str(mine)])
    assert code == 2 and "was not written by hsis" in capsys.readouterr().err
    assert mine.read_bytes() == b"precious"
    code = main(["export", str(export_files["rest"]), str(export_files["rig"]),
                 "-o", str(tmp_path / "rig.gltf")])
    assert code == 2 and "must end in .glb" in capsys.readouterr().err
    code = main(["export", str(export_files["rest"]), str(export_files["rig"]),
                 "-o", str(export_files["rig"].with_suffix(".glb").parent)])
    assert code == 2


@pytest.fixture
def skin_case(tmp_path):
    anim = animation(affine=False, n_handles=3, n_poses=3)
    (rest,) = write_obj_sequence(tmp_path / "in", anim.rest[None], anim.faces, names=["rest"],
                                 precision=17)
    write_obj_sequence(tmp_path / "in" / "poses", anim.poses, anim.faces, precision=17)
    return anim, rest, tmp_path / "in" / "poses", tmp_path / "out"


def test_skin_writes_rig_glb_when_gltf_can_hold_the_rig(skin_case, capsys, monkeypatch):
    import hsis_nlp.pipeline as pipeline
    from hsis_nlp.rig import load_rig

    anim, rest, poses, out = skin_case
    argv = ["skin", str(rest), str(poses), "-H", "3", "-o", str(out), "-q", "--no-refine"]
    assert main(argv) == 0
    assert f"wrote {out / 'rig.glb'} (glTF 2.0)" in capsys.readouterr().out
    rig = load_rig(out / "rig.npz")
    doc, binary = read_glb(out / "rig.glb")
    _, got = gltf_skinned_positions(doc, binary)
    assert np.abs(got - rig.reconstruct(anim.rest)).max() / half_diagonal(anim.rest) < 1e-5
    report = json.loads((out / "report.json").read_text())
    assert report["gltf"] == {"file": "rig.glb", "problems": []}

    # a rig glTF cannot hold: no error, a note, and the earlier rig.glb (hsis's) is gone
    real_skin = pipeline.skin

    def reflected_skin(*args, **kwargs):
        rig, rep = real_skin(*args, **kwargs)
        rig.transforms[0, 0, :, :3] = -rig.transforms[0, 0, :, :3]
        return rig, rep

    monkeypatch.setattr(pipeline, "skin", reflected_skin)
    assert main(argv) == 0
    text = capsys.readouterr().out
    assert "no rig.glb: glTF cannot hold this rig" in text and "--rigid" in text
    assert not (out / "rig.glb").exists() and (out / "rig.npz").exists()
    report = json.loads((out / "report.json").read_text())
    assert report["gltf"]["file"] is None and "reflections" in report["gltf"]["problems"][0]


def test_skin_never_overwrites_a_users_rig_glb(skin_case, capsys):
    anim, rest, poses, out = skin_case
    out.mkdir()
    (out / "rig.glb").write_bytes(b"mine")
    argv = ["skin", str(rest), str(poses), "-H", "3", "-o", str(out), "-q", "--no-refine"]
    assert main(argv) == 2
    assert "was not written by hsis" in capsys.readouterr().err
    assert (out / "rig.glb").read_bytes() == b"mine" and not (out / "rig.npz").exists()


# ---------------------------------------------------------------------------
# outside programs


def test_khronos_validator_reports_no_errors(written, tmp_path):
    reports = validate(list(written.values()))
    for name, rep in zip(written, reports):
        assert rep["numErrors"] == 0, (name, rep["messages"])
        assert rep["numWarnings"] == 0, (name, rep["messages"])
    # the validator does check: weights that do not sum to 1 are an error
    data = bytearray(written["rigid_k4"].read_bytes())
    doc, binary = read_glb(bytes(data))
    view = doc["bufferViews"][doc["accessors"][
        doc["meshes"][0]["primitives"][0]["attributes"]["WEIGHTS_0"]]["bufferView"]]
    # header (12) + JSON chunk (8 + its length) + BIN chunk header (8) + the view's offset
    start = 12 + 8 + int.from_bytes(data[12:16], "little") + 8 + view["byteOffset"]
    w = np.frombuffer(bytes(data[start:start + 16]), dtype=np.float32).copy()
    w[0] *= 0.5
    data[start:start + 16] = w.tobytes()
    bad = tmp_path / "bad.glb"
    bad.write_bytes(bytes(data))
    (rep,) = validate([bad])
    assert rep["numErrors"] >= 1
    assert any(m["code"] == "ACCESSOR_WEIGHTS_NON_NORMALIZED" for m in rep["messages"])


@pytest.mark.slow
def test_blender_plays_every_pose_back(cases, written, tmp_path):
    names = list(written)
    results = blender_playback([(written[n], tmp_path / f"{n}.npz") for n in names])
    for name, res in zip(names, results):
        rest, _, rig = cases[name]
        # one key per pose, at frame p (file and Blender both at 24 fps)
        np.testing.assert_allclose(res["frames"], np.arange(rig.n_poses), atol=1e-4)
        # verify the vertex mapping: every rig vertex exactly once
        vid = res["vertex"]
        assert np.array_equal(np.sort(vid), np.arange(rig.n_vertices)), name
        vid = vid.astype(int)
        got = blender_to_gltf(res["positions"])
        want = rig.reconstruct(rest)[:, vid]
        err = np.linalg.norm(got - want, axis=-1).max(axis=1) / half_diagonal(rest)
        assert (err <= 1e-4).all(), f"{name}: per-pose max error {err} of the half diagonal"
        # the comparison can fail: against the next pose it does
        wrong = np.linalg.norm(got[1:] - want[:-1], axis=-1).max() / half_diagonal(rest)
        assert wrong > 1e-2, name
