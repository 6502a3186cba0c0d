"""The ``hsis`` command line, and the reference E_RMS of the SSD rig files."""

import json

import numpy as np
import pytest

from hsis_nlp import cli
from hsis_nlp.cli import COMMANDS, main
from hsis_nlp.rig import Rig, write_obj_sequence

#: rig file -> (dataset, E_RMS listed under "rig_files" in references.json)
REFERENCE_E_RMS = {
    "cat-poses-10-ssdr.txt": ("cat-poses", 10.9109),
    "cat-poses-10-ssd-affine.txt": ("cat-poses", 7.0239),
    "horse-gallop-10-ssd-affine.txt": ("horse-gallop", 5.6518),
    "lion-poses-10-ssd-affine.txt": ("lion-poses", 6.3459),
}


@pytest.fixture
def small_case(tmp_path):
    """A tiny animation written as OBJ files and a rig saved as .npz.

    The ground truth is the rig's reconstruction plus a little noise, so the
    E_RMS is small but not zero.
    """
    rng = np.random.default_rng(0)
    n, h, p = 12, 2, 3
    rest = rng.normal(size=(n, 3))
    faces = np.array([[i, i + 1, i + 2] for i in range(n - 2)])
    w = rng.random((n, h))
    w /= w.sum(axis=1, keepdims=True)
    t = np.tile(np.eye(3, 4), (p, h, 1, 1)) + rng.normal(scale=0.1, size=(p, h, 3, 4))
    rig = Rig(w, t, {"method": "test"})
    gt = rig.reconstruct(rest) + rng.normal(scale=1e-3, size=(p, n, 3))
    (rest_path,) = write_obj_sequence(tmp_path, rest[None], faces, names=["rest"])
    pose_paths = write_obj_sequence(tmp_path / "poses", gt, faces)
    rig_path = rig.save(tmp_path / "rig.npz")
    return {
        "rest": rest_path,
        "poses_dir": tmp_path / "poses",
        "pose_paths": pose_paths,
        "rig": rig_path,
        "arrays": (rest, gt, rig),
    }


def run_json(capsys, argv):
    assert main(argv + ["--json"]) == 0
    out = capsys.readouterr().out
    return json.loads(out)


@pytest.mark.shared_data
@pytest.mark.parametrize(
    "rig_file",
    [
        pytest.param(f, marks=pytest.mark.slow) if f.startswith("horse") else f
        for f in sorted(REFERENCE_E_RMS)
    ],
)
def test_reference_rig_files_reproduce_e_rms(shared_data, rig_file, capsys):
    dataset, expected = REFERENCE_E_RMS[rig_file]
    listed = json.loads((shared_data / "reference" / "references.json").read_text())
    assert listed["rig_files"][rig_file]["E_RMS"] == expected
    res = run_json(
        capsys,
        [
            "evaluate",
            str(shared_data / f"{dataset}.obj"),
            str(shared_data / dataset),
            str(shared_data / "reference" / rig_file),
        ],
    )
    assert res["e_rms"] == pytest.approx(expected, abs=1e-3)
    assert res["n_handles"] == 10 and res["weights_per_vertex"] == 4
    assert res["n_poses"] == len(res["per_pose"])


def test_evaluate_json(small_case, capsys):
    from hsis_nlp.metrics import evaluate

    rest, gt, rig = small_case["arrays"]
    res = run_json(
        capsys,
        ["evaluate", str(small_case["rest"]), str(small_case["poses_dir"]), str(small_case["rig"])],
    )
    direct = evaluate(rest, gt, rig)
    assert res["e_rms"] == pytest.approx(direct["e_rms"], rel=1e-6)
    assert 0 < res["e_rms"] < 5
    assert res["per_pose"] == pytest.approx(direct["per_pose"], rel=1e-6)
    assert res["inputs"]["rig"] == str(small_case["rig"])
    assert [p.rsplit("/", 1)[-1] for p in res["inputs"]["poses"]] == [
        "0001.obj",
        "0002.obj",
        "0003.obj",
    ]


def test_evaluate_table(small_case, capsys):
    argv = ["evaluate", str(small_case["rest"]), str(small_case["poses_dir"]), str(small_case["rig"])]
    assert main(argv) == 0
    out = capsys.readouterr().out
    assert "E_RMS" in out and "KG distortion" in out and "compression ratio" in out
    assert "0003.obj" in out
    assert "(3 poses)" in out


def test_poses_as_glob_or_files(small_case, capsys):
    head = ["evaluate", str(small_case["rest"])]
    tail = [str(small_case["rig"])]
    by_dir = run_json(capsys, head + [str(small_case["poses_dir"])] + tail)
    by_glob = run_json(capsys, head + [str(small_case["poses_dir"] / "*.obj")] + tail)
    by_files = run_json(capsys, head + [str(p) for p in small_case["pose_paths"]] + tail)
    assert by_dir["e_rms"] == by_glob["e_rms"] == by_files["e_rms"]
    # files given one by one are taken in the order given
    shuffled = [str(p) for p in reversed(small_case["pose_paths"])]
    with_order = run_json(capsys, head + shuffled + tail)
    assert with_order["n_poses"] == 3
    assert with_order["e_rms"] > 10 * by_dir["e_rms"]


def test_errors_exit_2_without_traceback(small_case, tmp_path, capsys):
    argv = ["evaluate", str(small_case["rest"]), str(small_case["poses_dir"]), str(tmp_path / "no.npz")]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.startswith("hsis: error: rig file") and "no.npz not found" in err
    assert "Traceback" not in err
    # a rig for another number of poses
    rest, gt, rig = small_case["arrays"]
    Rig(rig.weights, rig.transforms[:2]).save(tmp_path / "short.npz")
    argv[-1] = str(tmp_path / "short.npz")
    assert main(argv) == 2
    assert "the rig has 2 poses but the animation has 3" in capsys.readouterr().err
    # a missing mesh is a MeshError, reported the same way
    argv = ["evaluate", str(tmp_path / "none.obj"), str(small_case["poses_dir"]), str(small_case["rig"])]
    assert main(argv) == 2
    assert capsys.readouterr().err.startswith("hsis: error: rest:")


def test_usage_errors_and_version(capsys):
    with pytest.raises(SystemExit) as info:
        main([])
    assert info.value.code == 2
    with pytest.raises(SystemExit) as info:
        main(["evaluate", "only-one"])
    assert info.value.code == 2
    with pytest.raises(SystemExit) as info:
        main(["--version"])
    assert info.value.code == 0
    assert "hsis_nlp" in capsys.readouterr().out


def test_subcommand_registry():
    assert "evaluate" in COMMANDS
    parser = cli.build_parser()
    args = parser.parse_args(["evaluate", "r.obj", "a.obj", "b.obj", "rig.npz", "--json"])
    assert args.poses == ["a.obj", "b.obj"] and args.rig == "rig.npz" and args.json
    with pytest.raises(RuntimeError, match="twice"):
        cli.register("evaluate", "again", lambda p: None)(lambda a: 0)
