"""Saved problem files: round trip, reference check, every bad-file case, recipes."""

import json
import zipfile
from pathlib import Path

import numpy as np
import pytest

from _small_problems import synthetic
from hsis_nlp.backends import solve
from hsis_nlp.errors import ProblemError
from hsis_nlp.problem_file import (
    FORMAT_VERSION,
    array_sha256,
    check_reference,
    compile_recipe,
    load_problem,
    read_manifest,
    save_problem,
)

PROBLEMS = Path(__file__).resolve().parent.parent / "problems"


@pytest.fixture
def saved_flat(tmp_path):
    problem = synthetic("closest_flat")
    res = solve(problem, "alternating", {"tol": 1e-12, "max_iter": 5000})
    path = save_problem(tmp_path / "flat", problem, reference=res, provenance={"by": "test"})
    return path, problem, res


@pytest.mark.parametrize("stage,solver", [
    ("closest_flat", "alternating"),
    ("mves", "ipopt"),
    ("weights", "nlopt:LD_SLSQP"),
])
def test_save_load_and_solve_again_gives_the_same_objective(tmp_path, stage, solver):
    problem = synthetic(stage)
    first = solve(problem, solver)
    path = save_problem(tmp_path, problem, reference=first)
    assert path.suffix == ".json" and path.with_suffix(".npz").exists()
    loaded = load_problem(path)
    assert loaded.stage == stage and (loaded.n, loaded.m) == (problem.n, problem.m)
    assert np.array_equal(loaded.x0, problem.x0)
    assert np.array_equal(loaded.lbg, problem.lbg) and np.array_equal(loaded.ubx, problem.ubx)
    again = solve(loaded, solver)
    assert again.objective == pytest.approx(first.objective, rel=1e-12, abs=1e-15)
    assert loaded.evaluate(first.x) == problem.evaluate(first.x)
    ref = check_reference(loaded, again)
    assert ref["reached"] and abs(ref["difference"]) <= ref["tolerance"]


def test_manifest_contents(saved_flat):
    path, problem, res = saved_flat
    m = json.loads(path.read_text())
    assert m["format_version"] == FORMAT_VERSION and m["stage"] == "closest_flat"
    assert m["options"] == {"n_handles": 3, "ridge": 1e-12}
    assert set(m["arrays"]) == {"inputs.rest", "inputs.poses", "inputs.W0", "x0"}
    assert m["arrays"]["inputs.poses"]["shape"] == list(problem.inputs["poses"].shape)
    assert m["arrays"]["x0"]["sha256"] == array_sha256(problem.x0)
    ref = m["reference"]
    assert ref["objective"] == problem.evaluate(res.x) and ref["objective_tol"] > 0
    assert ref["e_rms"] == pytest.approx(problem.stage_metrics(res.x)["e_rms"])
    assert ref["solver"] == "alternating"
    assert m["provenance"]["by"] == "test" and "casadi" in m["provenance"]
    assert m["size"] == {"n": problem.n, "m": 0, "equalities": 0}


def test_reference_check_flags_a_worse_result(saved_flat):
    path, problem, res = saved_flat
    loaded = load_problem(path)
    early = solve(loaded, "alternating", {"max_iter": 2})
    ref = check_reference(loaded, early)
    assert not ref["reached"] and ref["difference"] > ref["tolerance"]
    assert ref["e_rms_difference"] > 0


def _edit_manifest(path, **changes):
    m = json.loads(path.read_text())
    m.update(changes)
    path.write_text(json.dumps(m))


def test_unknown_format_version(saved_flat):
    path = saved_flat[0]
    _edit_manifest(path, format_version=99)
    with pytest.raises(ProblemError, match=r"unknown format version 99; .* reads version 1"):
        load_problem(path)


def test_unknown_stage(saved_flat):
    path = saved_flat[0]
    _edit_manifest(path, stage="teleport")
    with pytest.raises(ProblemError, match=r"unknown stage 'teleport'; this hsis_nlp builds "
                                           r"closest_flat, mves, rigid_handles, sparse_weights, weights"):
        load_problem(path)


def test_checksum_mismatch(saved_flat):
    path = saved_flat[0]
    npz = path.with_suffix(".npz")
    with np.load(npz) as z:
        arrays = {k: z[k] for k in z.files}
    arrays["inputs.poses"] = arrays["inputs.poses"].copy()
    arrays["inputs.poses"][0, 0, 0] += 1e-9
    np.savez(npz, **arrays)
    with pytest.raises(ProblemError, match=r"checksum mismatch for array 'inputs.poses'"):
        load_problem(path)


def test_truncated_npz(saved_flat):
    path = saved_flat[0]
    npz = path.with_suffix(".npz")
    data = npz.read_bytes()
    npz.write_bytes(data[: len(data) // 2])
    with pytest.raises(ProblemError, match=r"is truncated or not an NPZ archive"):
        load_problem(path)


def test_missing_npz(saved_flat):
    path = saved_flat[0]
    path.with_suffix(".npz").unlink()
    with pytest.raises(ProblemError, match=r"the NPZ .*flat.npz named by the manifest is missing"):
        load_problem(path)


def test_npz_with_object_arrays(saved_flat):
    path = saved_flat[0]
    npz = path.with_suffix(".npz")
    with np.load(npz) as z:
        arrays = {k: z[k] for k in z.files}
    arrays["inputs.W0"] = np.array([{"evil": 1}, None], dtype=object)
    np.savez(npz, **arrays)  # numpy pickles object arrays here; hsis must never unpickle
    with pytest.raises(ProblemError, match=r"holds object arrays, which are never loaded"):
        load_problem(path)


def test_npz_with_other_arrays(saved_flat):
    path = saved_flat[0]
    npz = path.with_suffix(".npz")
    with np.load(npz) as z:
        arrays = {k: z[k] for k in z.files}
    del arrays["inputs.W0"]
    arrays["surprise"] = np.zeros(3)
    np.savez(npz, **arrays)
    with pytest.raises(ProblemError, match=r"missing inputs.W0; unexpected surprise"):
        load_problem(path)


def test_not_a_manifest(tmp_path):
    p = tmp_path / "x.json"
    p.write_text("{not json")
    with pytest.raises(ProblemError, match="is not a JSON manifest"):
        load_problem(p)
    p.write_text(json.dumps({"format": "something-else"}))
    with pytest.raises(ProblemError, match="has format 'something-else'"):
        load_problem(p)
    with pytest.raises(ProblemError, match="does not exist"):
        load_problem(tmp_path / "nothing.json")


def test_save_refuses_non_numeric_inputs(tmp_path):
    problem = synthetic("mves")
    bad = type(problem)(**{f: getattr(problem, f) for f in (
        "stage", "x", "f", "g", "lbx", "ubx", "lbg", "ubg", "x0")},
        inputs={"z": np.array(["a", "b"])})
    with pytest.raises(ProblemError, match="input 'z' has dtype <U1"):
        save_problem(tmp_path / "bad", bad)


def test_shipped_suite_files_are_small_and_load():
    manifests = sorted(PROBLEMS.glob("*.json"))
    problems = [m for m in manifests if read_manifest(m).get("format") == "hsis_nlp.problem"]
    stages = {read_manifest(m)["stage"] for m in problems}
    assert {"closest_flat", "mves", "weights"} <= stages
    for m in problems:
        assert m.with_suffix(".npz").stat().st_size < 1_000_000
        man = read_manifest(m)
        assert man["reference"]["objective_tol"] > 0
    p = load_problem(problems[0])
    assert p.reference is not None and p.source == str(problems[0])


def test_recipes_name_shared_datasets():
    recipes = [read_manifest(m) for m in sorted(PROBLEMS.glob("recipe-*.json"))]
    got = {(r["dataset"], r["n_handles"]) for r in recipes}
    assert {("cat-poses", 10), ("cat-poses", 20), ("lion-poses", 10),
            ("horse-gallop", 10)} <= got
    from hsis_nlp.data import DATASETS

    assert all(r["dataset"] in DATASETS and r["stage"] == "closest_flat" for r in recipes)


@pytest.mark.shared_data
def test_recipe_compiles_into_the_cache_once(shared_data, tmp_path, monkeypatch):
    recipe = tmp_path / "recipe-cylinder-4.json"
    recipe.write_text(json.dumps({"format": "hsis_nlp.recipe", "format_version": 1,
                                  "stage": "closest_flat", "dataset": "cylinder",
                                  "n_handles": 4}))
    monkeypatch.setenv("HSIS_CACHE", str(tmp_path / "cache"))
    path = compile_recipe(recipe)
    assert path.parent == tmp_path / "cache" / "problems"
    stamp = path.stat().st_mtime_ns
    assert compile_recipe(recipe) == path and path.stat().st_mtime_ns == stamp
    problem = load_problem(recipe)  # a recipe loads like a problem file
    assert problem.stage == "closest_flat" and problem.options["n_handles"] == 4
    assert problem.manifest["provenance"]["dataset"] == "cylinder"
    from hsis_nlp.compare import problem_label

    assert problem_label(problem) == "recipe-cylinder-4"
    # normalised coordinates: rest centroid 0, half the bbox diagonal 1
    rest = problem.inputs["rest"]
    assert np.allclose(rest.mean(axis=0), 0, atol=1e-12)
    assert np.linalg.norm(rest.max(axis=0) - rest.min(axis=0)) / 2 == pytest.approx(1.0)
    r = solve(problem, "alternating", {"max_iter": 20})
    assert r.objective < problem.evaluate(problem.x0)


def test_recipe_bad_dataset(tmp_path):
    recipe = tmp_path / "recipe-x.json"
    recipe.write_text(json.dumps({"format": "hsis_nlp.recipe", "format_version": 1,
                                  "dataset": "unicorn", "n_handles": 4}))
    with pytest.raises(Exception, match="unknown name 'unicorn'"):
        compile_recipe(recipe, cache=tmp_path)


def test_npz_is_a_zip_of_npy_only(saved_flat):
    # the archive is plain .npy members: readable by any numpy, no pickle inside
    with zipfile.ZipFile(saved_flat[0].with_suffix(".npz")) as z:
        assert all(n.endswith(".npy") for n in z.namelist())


def test_save_problem_refuses_before_writing_anything(tmp_path, monkeypatch):
    problem = synthetic("closest_flat")
    monkeypatch.chdir(tmp_path)
    for args, words in [(("", problem), "empty path"), (("p", "flat"), "expected a Problem"),
                        (("p", problem, None, [1]), "provenance must be a dict")]:
        with pytest.raises(ProblemError, match=words):
            save_problem(*args)
    # a reference JSON cannot hold: refused before the NPZ is written (it was left alone)
    with pytest.raises(ProblemError, match="cannot be written as JSON"):
        save_problem(tmp_path / "e", problem, reference={"objective": float("nan"),
                                                         "objective_tol": 1.0})
    assert list(tmp_path.iterdir()) == []
