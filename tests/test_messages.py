"""Issue 10, point 5: messages that said the wrong thing now say the right one."""

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from hsis_nlp.cli import main
from hsis_nlp.errors import HsisError, ProblemError
from hsis_nlp.pipeline import skin, skin_options
from hsis_nlp.problem_file import load_problem
from hsis_nlp.rig import write_obj_sequence
from hsis_nlp.synthetic import make_animation, write_animation

ROOT = Path(__file__).resolve().parents[1]
PROBLEMS = ROOT / "problems"


@pytest.fixture(scope="module")
def small():
    return make_animation(n_handles=3, n_poses=4, shape="tube", resolution=8, seed=1)


@pytest.fixture
def no_work(monkeypatch):
    import hsis_nlp.pipeline as pipeline

    def boom(*a, **k):
        raise AssertionError("the stages started")

    monkeypatch.setattr(pipeline, "run_stages", boom)


def test_huge_coordinates_are_an_overflow_not_a_static_animation(small):
    with pytest.raises(HsisError) as exc:
        skin(small.rest * 1e200, small.poses * 1e200, small.faces, handles=3)
    msg = str(exc.value)
    assert "coordinates as large as" in msg and "rescale" in msg and "static" not in msg


def test_huge_coordinates_from_files(small, tmp_path, capsys, no_work):
    (rest,) = write_obj_sequence(tmp_path, small.rest[None] * 1e200, small.faces,
                                 names=["rest"], precision=17)
    write_obj_sequence(tmp_path / "poses", small.poses * 1e200, small.faces, precision=17)
    assert main(["skin", str(rest), str(tmp_path / "poses"), "-H", "3",
                 "-o", str(tmp_path / "out"), "-q"]) == 2
    err = capsys.readouterr().err
    assert "rest: coordinates as large as 4.32e+200" in err and "static" not in err


def test_one_bound_for_h(small):
    N, P = small.rest.shape[0], small.poses.shape[0]
    assert N > 3 * P
    msgs = []
    for H in (N + 1, N, 3 * P + 1):
        with pytest.raises(HsisError) as exc:
            skin_inputs_check(small, H)
        msgs.append(str(exc.value))
    for m in msgs:
        assert f"H can be at most {3 * P} here" in m and f"use H <= {3 * P}" in m
    skin_inputs_check(small, 3 * P)  # the bound itself passes


def skin_inputs_check(anim, H):
    from hsis_nlp.pipeline import check_inputs

    return check_inputs(anim.rest, anim.poses, anim.faces, H)


@pytest.mark.parametrize("value", ["1.5", "-0.5", "1", "nan"])
def test_outlier_fraction_out_of_range(small, tmp_path, capsys, no_work, value):
    paths = write_animation(tmp_path / "a", small)
    code = main(["skin", str(paths.rest), str(tmp_path / "a" / "poses"), "-H", "3",
                 "-o", str(tmp_path / "out"), "-q", "--outlier-fraction", value])
    assert code == 2
    assert "outlier_fraction (--outlier-fraction): expected a fraction" in capsys.readouterr().err
    with pytest.raises(HsisError, match=r"in \[0, 1\)"):
        skin_options(outlier_fraction=float(value))


@pytest.mark.parametrize("flag, value, words", [
    ("--seed", "-1", "seed (--seed): expected an integer >= 0, got -1"),
    ("--refine-tol", "-1", "refine_tol (--refine-tol): expected a fraction >= 0"),
    ("--refine-tol", "nan", "refine_tol (--refine-tol): expected a fraction >= 0"),
    ("--mves-time-limit", "-1", "mves_time_limit (--mves-time-limit): expected seconds >= 0"),
    ("--mves-time-limit", "nan", "mves_time_limit (--mves-time-limit): expected seconds >= 0"),
])
def test_meaningless_numbers_are_refused_before_the_stages(small, tmp_path, capsys, no_work,
                                                           flag, value, words):
    paths = write_animation(tmp_path / "a", small)
    code = main(["skin", str(paths.rest), str(tmp_path / "a" / "poses"), "-H", "3",
                 "-o", str(tmp_path / "out"), "-q", flag, value])
    assert code == 2
    assert words in capsys.readouterr().err
    assert not (tmp_path / "out").exists()


def test_skin_options_take_what_the_api_documents():
    opts = skin_options(mves_time_limit=None, refine_tol=0, seed=np.int64(3))
    assert opts.mves_time_limit is None and opts.seed == 3
    assert skin_options(mves_time_limit=float("inf")).mves_time_limit == float("inf")


@pytest.mark.parametrize("options", [{"seed": 1.5}, {"seed": True}, {"refine_max_iter": -1},
                                     {"shippable_tol": float("inf")},
                                     {"shippable_max_iter": -3}, {"shippable_warmup_iter": 2.5}])
def test_skin_options_refuse_meaningless_numbers(options):
    (name, value), = options.items()
    with pytest.raises(HsisError, match=rf"^{name}.*: expected .*, got {value!r}$"):
        skin_options(**options)


@pytest.mark.parametrize("extra", [["-H", "1"], ["-H", "50"], ["--seed", "-1"],
                                   ["--flat-option", "nosuch=1"]])
def test_demo_writes_nothing_before_a_refusal(tmp_path, capsys, no_work, extra):
    assert main(["demo", "-o", str(tmp_path / "dm"), "-q", *extra]) == 2
    assert "hsis: error:" in capsys.readouterr().err
    assert not (tmp_path / "dm").exists()


@pytest.mark.parametrize("change, words", [
    ({"rest": "text"}, "rest: expected an (N, 3) array of real numbers"),
    ({"rest": "complex"}, "rest: expected an (N, 3) array of real numbers"),
    ({"faces": "bool"}, "faces: expected whole-number vertex indices (an integer array), got "
                        "dtype bool"),
    ({"faces": "fraction"}, "got dtype float64 with fractions or NaN"),
    ({"handles": 3.7}, "handles: expected a whole number of handles (>= 2) or 'auto', got 3.7"),
    ({"handles": None}, "handles: expected a whole number of handles"),
    ({"handles": float("inf")}, "handles: expected a whole number of handles"),
    ({"flat_solver": 123}, "flat_solver: expected a back-end name or None, got 123"),
    ({"flat_options": [1, 2]}, "flat_options: expected a dict or None"),
    ({"refine": "no"}, "refine: expected True or False, got 'no'"),
    ({"progress": 5}, "progress: expected a function progress(stage, message), or None"),
    ({"problems_out": {}}, "problems_out: expected a list"),
    ({"blas_threads": "x"}, "blas_threads: expected a thread count >= 1 or None"),
])
def test_skin_refuses_arguments_of_the_wrong_kind_by_name(small, change, words, no_work):
    rest, faces, poses = small.rest, small.faces, small.poses
    kw = dict(change)
    if kw.pop("rest", None) == "text":
        rest = [["x", 0, 0]] + rest.tolist()[1:]
    elif "rest" in change:
        rest = rest + 1j
    how = kw.pop("faces", None)
    if how:
        faces = faces.astype(bool) if how == "bool" else faces + 0.5
    kw.setdefault("handles", 3)
    with pytest.raises(HsisError) as exc:
        skin(rest, faces, poses, **kw)
    assert words in str(exc.value)


def test_an_outlier_fraction_that_leaves_too_few_points_is_refused_first(small, no_work):
    N = small.rest.shape[0]
    f = 1 - 1.5 / N  # keeps 2 points; H=3 needs 3
    with pytest.raises(HsisError, match=r"discards all but 2 of the .* needs at least 3"):
        skin(small.rest, small.faces, small.poses, handles=3, outlier_fraction=f)


@pytest.mark.parametrize("tol", ["x", float("nan"), -1.0, True])
def test_evaluate_refuses_a_weight_tolerance_that_means_nothing(small, tol):
    from hsis_nlp import evaluate

    with pytest.raises(HsisError, match="weight_tol must be a finite number >= 0"):
        evaluate(small.rest, small.poses, small.rig, weight_tol=tol)


def test_target_erms_inf_is_refused_by_its_flag(small, tmp_path, capsys, no_work):
    paths = write_animation(tmp_path / "a", small)
    assert main(["skin", str(paths.rest), str(tmp_path / "a" / "poses"), "-H", "auto",
                 "--target-erms", "inf", "-o", str(tmp_path / "out"), "-q"]) == 2
    assert "--target-erms: expected a finite E_RMS > 0, got inf" in capsys.readouterr().err


@pytest.mark.parametrize("kw, words", [
    ({"progress": 5}, "progress: expected a function"),
    ({"problems_out": ()}, "problems_out: expected a list"),
    ({"blas_threads": "2"}, "blas_threads: expected a thread count"),
    ({"outlier_fraction": 0.9999}, "discards all but"),
])
def test_handles_auto_checks_its_arguments_before_the_search(small, kw, words, monkeypatch):
    import hsis_nlp.pipeline as pipeline

    monkeypatch.setattr(pipeline, "choose_handles", lambda *a, **k: pytest.fail("searched"))
    with pytest.raises(HsisError, match=words):
        skin(small.rest, small.faces, small.poses, handles="auto", target_e_rms=1.0, **kw)


def test_demo_checks_the_outlier_fraction_before_writing(tmp_path, capsys, no_work):
    assert main(["demo", "-o", str(tmp_path / "dm"), "-q", "--outlier-fraction", "0.9999"]) == 2
    assert "discards all but" in capsys.readouterr().err
    assert not (tmp_path / "dm").exists()


def test_skin_takes_whole_floats_for_handles_and_faces(small):
    rig, _ = skin(small.rest, small.faces.astype(float), small.poses, handles=3.0, refine=False)
    assert rig.n_handles == 3


@pytest.mark.parametrize("K", [3, 5])
def test_as_many_influences_as_handles_or_more_warns(small, K):
    rig, report = skin(small.rest, small.faces, small.poses, handles=3, max_influences=K)
    assert rig.weights.shape[1] == 3
    assert any(f"max_influences {K} is not fewer than the 3 handles" in w
               for w in report["warnings"])


def _copy_problem(tmp_path, stem="tube-h3-weights"):
    import shutil

    for ext in (".json", ".npz"):
        shutil.copy(PROBLEMS / f"{stem}{ext}", tmp_path)
    return tmp_path / f"{stem}.json"


def _edit(path, **changes):
    m = json.loads(path.read_text())
    m.update(changes)
    path.write_text(json.dumps(m))
    return m


@pytest.mark.parametrize("npz", ["../../../etc/passwd", "/etc/passwd", "sub/p.npz", "..", ""])
def test_manifest_npz_outside_its_folder(tmp_path, npz):
    p = _copy_problem(tmp_path)
    _edit(p, npz=npz)
    with pytest.raises(ProblemError, match="a path outside the manifest's folder is never read"):
        load_problem(p)


def test_manifest_npz_that_is_a_json_file(tmp_path):
    p = _copy_problem(tmp_path)
    (tmp_path / "other.json").write_text('{"a": 1}\n')
    _edit(p, npz="other.json")
    with pytest.raises(ProblemError, match=r"other.json is not an NPZ archive \(it starts with "
                                           r"b'\{\"a\"'") as exc:
        load_problem(p)
    assert "object arrays" not in str(exc.value)


def test_manifest_shape_that_disagrees_with_the_npz(tmp_path):
    p = _copy_problem(tmp_path)
    m = json.loads(p.read_text())
    key = next(iter(m["arrays"]))
    m["arrays"][key]["shape"] = [7, 7]
    p.write_text(json.dumps(m))
    with pytest.raises(ProblemError, match=rf"array '{key}' .* the manifest says shape \[7, 7\]"):
        load_problem(p)


@pytest.mark.parametrize("ridge", ["abc", -1, float("inf")])
def test_a_hand_edited_ridge_is_refused_by_the_builder(tmp_path, ridge):
    # before: a TypeError from inside CasADi ("abc"), or NaN objectives (-1)
    p = _copy_problem(tmp_path, "tube-h3-flat")
    m = json.loads(p.read_text())
    m["options"]["ridge"] = ridge
    p.write_text(json.dumps(m))
    with pytest.raises(ProblemError, match=r"the builder refused it: closest flat: ridge must "
                                           r"be a finite number >= 0"):
        load_problem(p)


def test_a_folder_given_as_a_problem_file_is_named_as_a_folder(tmp_path):
    _copy_problem(tmp_path)
    with pytest.raises(ProblemError, match=r"is a folder; give one of its problem manifests "
                                           r"\(\.json\), e.g. .*tube-h3-weights\.json"):
        load_problem(tmp_path)


def test_a_stem_that_is_also_a_folder_loads_its_manifest(tmp_path):
    p = _copy_problem(tmp_path)
    (tmp_path / "tube-h3-weights").mkdir()  # the stem names a folder too
    assert load_problem(tmp_path / "tube-h3-weights").stage == "weights"
    assert load_problem(p).stage == "weights"


def test_non_ascii_file_name_under_the_c_locale(small, tmp_path):
    (path,) = write_obj_sequence(tmp_path, small.rest[None], small.faces, names=["résumé"])
    code = ("import sys; from hsis_nlp.mesh import load_mesh; "
            "print(load_mesh(sys.argv[1])[0].shape[0])")
    env = dict(os.environ, LC_ALL="C", LANG="C", PYTHONPATH=str(ROOT))
    r = subprocess.run([sys.executable, "-c", code, str(path)], capture_output=True, text=True,
                       env=env, timeout=120)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == str(small.rest.shape[0])
