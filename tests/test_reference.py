"""References of saved problems from a long run (hsis_nlp.reference, skin --reference-time)."""

import json
from pathlib import Path

import numpy as np
import pytest

from hsis_nlp.backends import solve
from hsis_nlp.cli import main
from hsis_nlp.errors import HsisError
from hsis_nlp.problem_file import check_reference, load_problem, save_problem
from hsis_nlp.reference import OBJECTIVE_RTOL, long_run_reference
from hsis_nlp.synthetic import make_animation, write_animation

PROBLEMS = Path(__file__).resolve().parent.parent / "problems"


@pytest.fixture(scope="module")
def flat():
    return load_problem(PROBLEMS / "tube-h3-flat.json")


def test_long_run_reference_is_low_and_says_how_it_was_made(flat, tmp_path):
    ref, how = long_run_reference(flat, max_time=2.0)
    f0 = flat.evaluate(flat.x0)
    short = solve(flat, "alternating", {"max_iter": 3, "warmup_iter": 0})
    assert ref["objective"] < short.objective < f0
    assert ref["objective_tol"] == pytest.approx(OBJECTIVE_RTOL * ref["objective"])
    assert ref["solver"] == "varpro" and how["solver"] == "varpro"
    assert how["options"]["tol"] == 0.0 and how["options"]["max_time"] == 2.0
    assert "varpro" in how["how"] and "tol=0.0" in how["how"]
    # saved with it, the problem file's reference says who reaches it
    m = save_problem(tmp_path / "flat", flat, reference=ref, provenance={"reference": how})
    back = load_problem(m)
    assert back.reference["objective"] == ref["objective"]
    assert back.manifest["provenance"]["reference"]["solver"] == "varpro"
    assert check_reference(back, short)["reached"] is False
    best = solve(back, "varpro", {"tol": 0.0, "max_time": 2.0, "max_iter": 10 ** 9})
    assert check_reference(back, best)["reached"] is True


def test_long_run_reference_refuses_what_it_cannot_do(flat):
    with pytest.raises(HsisError, match="time must be > 0"):
        long_run_reference(flat, max_time=0)
    weights = load_problem(PROBLEMS / "tube-h3-weights.json")
    with pytest.raises(HsisError, match="no long-run solver for a weights problem"):
        long_run_reference(weights, max_time=1)


@pytest.fixture
def anim_files(tmp_path):
    anim = make_animation(n_handles=3, n_poses=3, shape="tube", resolution=6, noise=2e-3, seed=1)
    return write_animation(tmp_path / "anim", anim)


def _skin(paths, out, *extra):
    return main(["skin", str(paths.rest), str(Path(paths.rest).parent / "poses"), "-H", "3",
                 "-o", str(out), "-q", "--no-pictures", "--mves-time-limit", "20", *extra])


def test_skin_save_problems_with_a_reference_time(anim_files, tmp_path):
    pdir = tmp_path / "problems"
    assert _skin(anim_files, tmp_path / "out", "--save-problems", str(pdir),
                 "--reference-time", "1") == 0
    manifests = {p.name: json.loads(p.read_text()) for p in pdir.glob("*.json")
                 if not p.name.startswith(".")}
    flat = [m for m in manifests.values() if m["stage"] == "closest_flat"]
    assert len(flat) == 1
    ref = flat[0]["reference"]
    assert ref["solver"] == "varpro" and ref["objective"] > 0
    assert flat[0]["provenance"]["reference"]["options"]["max_time"] == 1.0
    # only the flat gets a long run; its reference is below the problem's start
    assert all(m["reference"] is None for m in manifests.values() if m["stage"] != "closest_flat")
    prob = load_problem(pdir / next(n for n, m in manifests.items() if m is flat[0]))
    assert ref["objective"] < prob.evaluate(prob.x0)
    assert check_reference(prob, solve(prob, "varpro", {"tol": 0.0, "max_time": 1.0,
                                                        "max_iter": 10 ** 9}))["reached"]


def test_skin_save_problems_without_the_option_runs_no_long_solve(anim_files, tmp_path):
    pdir = tmp_path / "problems"
    assert _skin(anim_files, tmp_path / "out", "--save-problems", str(pdir)) == 0
    saved = [p for p in pdir.glob("*.json") if not p.name.startswith(".")]
    assert len(saved) >= 3
    assert all(json.loads(p.read_text())["reference"] is None for p in saved)


def test_reference_time_is_checked_before_any_work(anim_files, tmp_path, capsys):
    assert _skin(anim_files, tmp_path / "out", "--reference-time", "5") == 2
    assert "--reference-time: only with --save-problems" in capsys.readouterr().err
    assert _skin(anim_files, tmp_path / "out", "--save-problems", str(tmp_path / "p"),
                 "--reference-time", "0") == 2
    assert "expected seconds > 0" in capsys.readouterr().err
    assert not (tmp_path / "out").exists()


def test_recipes_carry_a_reference_with_how_it_was_obtained():
    for path in sorted(PROBLEMS.glob("recipe-*.json")):
        ref = json.loads(path.read_text()).get("reference")
        if ref is None:
            continue
        assert ref["objective_tol"] > 0 and np.isfinite(ref["objective"])
        assert ref.get("obtained") or ref.get("note"), path.name
