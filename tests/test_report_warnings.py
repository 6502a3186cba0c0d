"""Issue 10, point 6: every warning hsis prints is also in report.json["warnings"].

The loader's warnings (an isolated vertex, duplicate poses, a pose whose
vertices are in another order) are printed while the files are read, before
the pipeline runs; the pipeline records the warnings shown while it runs.
"""

import json
import re
import warnings
from pathlib import Path

import numpy as np
import pytest

from hsis_nlp.cli import main
from hsis_nlp.errors import HsisError
from hsis_nlp.mesh import MeshWarning, load_animation
from hsis_nlp.pipeline import skin
from hsis_nlp.rig import write_obj_sequence
from hsis_nlp.synthetic import make_animation


@pytest.fixture(scope="module")
def anim():
    return make_animation(n_handles=3, n_poses=4, shape="tube", resolution=8, seed=1)


def _write(folder, rest, poses, faces, pose_faces=None):
    folder.mkdir(parents=True, exist_ok=True)
    (rest_path,) = write_obj_sequence(folder, rest[None], faces, names=["rest"], precision=17)
    for k, pose in enumerate(poses):
        write_obj_sequence(folder / "poses", pose[None], faces if pose_faces is None or
                           pose_faces[k] is None else pose_faces[k], names=[f"{k + 1:04d}"],
                           precision=17)
    return rest_path, folder / "poses"


def _skin(capsys, rest_path, poses_dir, out):
    code = main(["skin", str(rest_path), str(poses_dir), "-H", "3", "-o", str(out), "-q"])
    err = capsys.readouterr().err
    assert code == 0, err
    printed = re.findall(r"^hsis: warning: (.*)$", err, flags=re.M)
    report = json.loads((Path(out) / "report.json").read_text())
    return printed, report["warnings"]


def _assert_all_recorded(printed, recorded):
    assert printed, "expected a warning"
    for msg in printed:
        assert msg in recorded


def test_isolated_vertex_warning_is_in_the_report(anim, tmp_path, capsys):
    far = anim.rest.max(axis=0) + 0.1
    rest = np.vstack([anim.rest, far])
    poses = np.concatenate([anim.poses, np.broadcast_to(far, (len(anim.poses), 1, 3))], axis=1)
    r, p = _write(tmp_path / "a", rest, poses, anim.faces)
    printed, recorded = _skin(capsys, r, p, tmp_path / "out")
    assert any("belong to no face" in m for m in printed)
    _assert_all_recorded(printed, recorded)


def test_duplicate_poses_are_warned_about_and_recorded(anim, tmp_path, capsys):
    poses = np.concatenate([anim.poses, anim.poses[1:2]])
    r, p = _write(tmp_path / "a", anim.rest, poses, anim.faces)
    printed, recorded = _skin(capsys, r, p, tmp_path / "out")
    assert any("repeat an earlier pose's positions exactly (first: " in m and "0005.obj" in m
               and "0002.obj" in m for m in printed)
    _assert_all_recorded(printed, recorded)


def test_reordered_vertices_are_named_not_only_a_face_list(anim, tmp_path, capsys):
    perm = np.random.default_rng(0).permutation(anim.rest.shape[0])
    inv = np.argsort(perm)
    shuffled = anim.poses[2][perm]  # pose 3 lists vertex perm[i] as its i-th
    poses = anim.poses.copy()
    poses[2] = shuffled
    faces = [None, None, inv[anim.faces], None]
    r, p = _write(tmp_path / "a", anim.rest, poses, anim.faces, faces)
    with pytest.warns(MeshWarning, match=r"seem to be in another order than the rest pose's "
                                         r"\(first: .*0003.obj"):
        load_animation(r, p)
    printed, recorded = _skin(capsys, r, p, tmp_path / "out")
    _assert_all_recorded(printed, recorded)


def test_a_face_list_that_differs_alone_is_not_called_reordered(anim, tmp_path):
    faces = [None, anim.faces[:, [1, 2, 0]], None, None]  # same triangles, other start
    r, p = _write(tmp_path / "a", anim.rest, anim.poses, anim.faces, faces)
    with warnings.catch_warnings(record=True) as w:
        warnings.simplefilter("always")
        load_animation(r, p)
    msgs = [str(x.message) for x in w]
    assert any("face list different" in m for m in msgs)
    assert not any("another order" in m for m in msgs)


def test_the_pipeline_records_warnings_shown_while_it_runs(anim, monkeypatch):
    import hsis_nlp.pipeline as pipeline

    real = pipeline.run_stages

    def noisy(*a, **k):
        warnings.warn("a stage said something", UserWarning)
        return real(*a, **k)

    monkeypatch.setattr(pipeline, "run_stages", noisy)
    with pytest.warns(UserWarning):
        _, report = skin(anim.rest, anim.poses, anim.faces, handles=3,
                         flat_options={"max_iter": 5}, refine_max_iter=2)
    assert "a stage said something" in report["warnings"]
