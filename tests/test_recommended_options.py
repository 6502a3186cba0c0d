"""Options a problem recommends to a back-end, applied by ``hsis solve``, ``hsis compare``
and ``backends.solve`` unless the user sets them: a closest flat whose exact Hessian is
slow to build recommends IPOPT's limited-memory Hessian. Old problem files without the
declaration; the warning before a slow exact-Hessian build."""

import json
import warnings
from pathlib import Path

import pytest

from _small_problems import HAND_MADE, synthetic
from hsis_nlp.backends import recommended_options, solve
from hsis_nlp.cli import main
from hsis_nlp.compare import compare, markdown_table
from hsis_nlp.errors import ProblemError
from hsis_nlp.problem_file import (
    OBJECTIVE_RTOL,
    flat_problem_from_animation,
    load_problem,
    read_manifest,
    save_problem,
)
from hsis_nlp.stages import closest_flat
from hsis_nlp.synthetic import make_animation

PROBLEMS = Path(__file__).resolve().parent.parent / "problems"
LBFGS = {"hessian_approximation": "limited-memory"}


@pytest.fixture(scope="module")
def large_flat(tmp_path_factory):
    """A saved flat above the slow-exact-Hessian threshold (N=154, P=5, H=4: n=228)."""
    anim = make_animation(n_handles=4, n_poses=5, shape="tube", resolution=8, noise=0.001,
                          seed=3)
    problem = flat_problem_from_animation(anim.rest, anim.faces, anim.poses, 4)
    return save_problem(tmp_path_factory.mktemp("large") / "large", problem)


@pytest.fixture
def no_cc(monkeypatch):
    # the large flat's objective through CasADi (no compile of a new term in a unit test)
    monkeypatch.setenv("HSIS_CC", "none")
    warnings.filterwarnings("ignore", message="closest flat: the CasADi objective is not")


@pytest.fixture
def small_flat(tmp_path):
    """The small synthetic flat (N=92, P=2, H=3, n=66), saved: its exact Hessian is cheap."""
    return save_problem(tmp_path / "flat", synthetic("closest_flat"))


@pytest.fixture
def slow_small_flat(tmp_path, monkeypatch):
    """The small flat saved as if its exact Hessian were slow (threshold 0): fast tests of
    the user's option winning over the recommendation."""
    monkeypatch.setattr(closest_flat, "EXACT_HESSIAN_SLOW_SECONDS", 0.0)
    p = synthetic("closest_flat")
    rebuilt = closest_flat.closest_flat_problem(**p.inputs, **p.options)
    return save_problem(tmp_path / "flat", rebuilt)


def _old_format(path):
    """The same file as one written before problems declared their options."""
    m = json.loads(path.read_text())
    del m["recommended_options"]
    path.write_text(json.dumps(m))
    return path


def test_a_flat_recommends_limited_memory_where_the_exact_hessian_is_slow(large_flat,
                                                                         small_flat):
    assert read_manifest(large_flat)["recommended_options"] == {"ipopt": LBFGS}
    assert load_problem(large_flat).recommended_options == {"ipopt": LBFGS}
    # small flats keep IPOPT's exact Hessian (cheap to build, few iterations: TUNING.md)
    assert read_manifest(small_flat)["recommended_options"] == {}
    assert load_problem(small_flat).recommended_options == {}
    assert synthetic("mves").recommended_options == {}
    assert HAND_MADE["rosenbrock"]().recommended_options == {}


def test_the_size_rule():
    small = synthetic("closest_flat")
    N = small.structure.vb.shape[0]
    slow = closest_flat.EXACT_HESSIAN_SLOW_SECONDS
    assert closest_flat.exact_hessian_seconds(small.n, N) < slow
    assert closest_flat.recommended_options(small.n, N) == {}
    # the demo's H=6 flat (n=546, N=2663): minutes of build, far above the threshold
    assert closest_flat.exact_hessian_seconds(546, 2663) > 30 * slow
    assert closest_flat.recommended_options(546, 2663) == {"ipopt": LBFGS}


def test_cli_solve_of_a_large_saved_flat_uses_limited_memory_and_says_so(large_flat, no_cc,
                                                                        tmp_path, capsys):
    out = tmp_path / "r.json"
    main(["solve", str(large_flat), "--solver", "ipopt", "--time-limit", "2",
          "--out", str(out)])
    text = capsys.readouterr().out
    assert "recommended  hessian_approximation=limited-memory" in text
    d = json.loads(out.read_text())
    assert d["options"]["hessian_approximation"] == "limited-memory"
    assert d["recommended_options"] == LBFGS
    assert d["iterations"] > 0 and d["build_seconds"] < 2


def test_cli_compare_of_a_large_saved_flat_uses_limited_memory(large_flat, no_cc, capsys):
    rows = compare([load_problem(large_flat)], ["ipopt"], time_limit=2)
    assert rows[0]["options"]["hessian_approximation"] == "limited-memory"
    assert rows[0]["recommended_options"] == LBFGS
    assert "- large / ipopt: hessian_approximation=limited-memory" in markdown_table(rows)


def test_cli_solve_the_users_option_wins(slow_small_flat, tmp_path, capsys):
    out = tmp_path / "r.json"
    assert main(["solve", str(slow_small_flat), "--solver", "ipopt", "--option",
                 "hessian_approximation=exact", "--out", str(out)]) == 0
    captured = capsys.readouterr()
    assert "recommended" not in captured.out
    d = json.loads(out.read_text())
    assert d["options"]["hessian_approximation"] == "exact"
    assert d["recommended_options"] == {}
    # and the exact Hessian of a flat above the threshold was announced first
    assert "hsis: warning: closest flat: building CasADi's exact Hessian" in captured.err


def test_python_api_applies_them_unless_told_not_to(slow_small_flat):
    problem = load_problem(slow_small_flat)
    assert recommended_options(problem, "ipopt") == LBFGS
    assert recommended_options(problem, "ipopt", {"hessian_approximation": "exact"}) == {}
    assert recommended_options(problem, "alternating") == {}
    res = solve(problem, "ipopt", {"max_iter": 3})
    assert res.options["hessian_approximation"] == "limited-memory"
    assert res.recommended_options == LBFGS and res.summary()["recommended_options"] == LBFGS
    with pytest.warns(UserWarning, match="exact Hessian"):  # IPOPT's default: exact
        res = solve(problem, "ipopt", {"max_iter": 3}, recommended=False)
    assert "hessian_approximation" not in res.options and res.recommended_options == {}


def test_cli_compare_applies_them_per_row_and_lists_them(slow_small_flat, tmp_path, capsys):
    code = main(["compare", str(slow_small_flat), "--solvers",
                 "ipopt,ipopt[hessian_approximation=exact],alternating", "--time-limit", "20",
                 "--option", "max_iter=50",
                 "--out", str(tmp_path / "cmp"), "--no-plots"])
    assert code == 0
    text = capsys.readouterr().out
    assert "- flat / ipopt: hessian_approximation=limited-memory" in text
    applied = text.split("recommends")[1].split("Warnings:")[0]
    assert "- flat / ipopt: hessian_approximation=limited-memory" in applied
    assert "ipopt[hessian_approximation=exact]" not in applied.split("`")[2]
    rows = {r["solver"]: r for r in json.loads((tmp_path / "cmp" / "results.json").read_text())}
    assert rows["ipopt"]["options"]["hessian_approximation"] == "limited-memory"
    assert rows["ipopt"]["recommended_options"] == LBFGS
    exact = rows["ipopt[hessian_approximation=exact]"]
    assert exact["options"]["hessian_approximation"] == "exact"
    assert exact["recommended_options"] == {}
    assert exact["status"] == "success"
    assert any("exact Hessian" in w for w in exact["warnings"])
    assert rows["alternating"]["recommended_options"] == {}
    assert "hessian_approximation=limited-memory" in (tmp_path / "cmp" / "table.csv").read_text()


def test_an_old_file_without_the_declaration_gets_the_same_recommendation(large_flat, no_cc,
                                                                         small_flat):
    new = load_problem(large_flat).recommended_options
    old = load_problem(_old_format(large_flat))
    assert "recommended_options" not in old.manifest
    assert old.recommended_options == new == {"ipopt": LBFGS}
    rows = compare([old], ["ipopt"], time_limit=2)
    assert rows[0]["options"]["hessian_approximation"] == "limited-memory"
    assert rows[0]["recommended_options"] == LBFGS
    assert load_problem(_old_format(small_flat)).recommended_options == {}
    # the shipped flats were written before the declaration existed
    shipped = load_problem(PROBLEMS / "creature-h5-flat.json")
    assert "recommended_options" not in shipped.manifest
    assert shipped.recommended_options == {"ipopt": LBFGS}  # n=220, N=260: a 10 s build


def test_the_files_own_declaration_wins_and_is_checked(small_flat):
    m = json.loads(small_flat.read_text())
    m["recommended_options"] = {"ipopt": {"hessian_approximation": "limited-memory",
                                          "max_iter": 7}}
    small_flat.write_text(json.dumps(m))
    res = solve(load_problem(small_flat), "ipopt", {"max_iter": 2})
    assert res.recommended_options == LBFGS and res.iterations == 2
    m["recommended_options"] = {"ipopt": ["hessian_approximation"]}
    small_flat.write_text(json.dumps(m))
    with pytest.raises(ProblemError, match="recommended_options.*save the problem again"):
        load_problem(small_flat)


def test_ipopt_agrees_with_the_alternating_backend_on_a_small_flat(small_flat):
    # Both start from the same PCA flat (1.7x above the minimum); the alternating back-end
    # run to 1e-12 is the reference. The tolerance is the one a saved problem's reference
    # gets (problem_file.OBJECTIVE_RTOL, 1e-6 relative): IPOPT stops at tol 1e-8 on the
    # gradient, which leaves the objective about (1e-8)^2 / curvature above the minimum,
    # far inside 1e-6; another local minimum or an unconverged run would be off by more
    # (IPOPT's limited-memory Hessian: 3.3e-3 after its 3000 iterations, TUNING.md).
    problem = load_problem(small_flat)
    alt = solve(problem, "alternating", {"tol": 1e-12, "max_iter": 5000})
    ipopt = solve(problem, "ipopt")
    assert ipopt.recommended_options == {} and ipopt.status.value == "success", ipopt.message
    assert problem.evaluate(problem.x0) > 1.5 * alt.objective
    assert ipopt.objective == pytest.approx(alt.objective, rel=OBJECTIVE_RTOL)


def test_the_exact_hessian_of_a_slow_flat_warns_before_its_build(slow_small_flat):
    problem = load_problem(slow_small_flat)
    problem.f  # the objective IPOPT evaluates, built before: not the Hessian
    builds = []
    real = closest_flat.flat_objective
    with warnings.catch_warnings(record=True) as caught, pytest.MonkeyPatch.context() as mp:
        warnings.simplefilter("always")

        def flat_objective(*a, **k):  # the Hessian's own plain objective, then ca.hessian
            builds.append(sum("exact Hessian" in str(w.message) for w in caught))
            return real(*a, **k)

        mp.setattr(closest_flat, "flat_objective", flat_objective)
        res = solve(problem, "ipopt", {"hessian_approximation": "exact", "max_iter": 1})
    msgs = [str(w.message) for w in caught if "exact Hessian" in str(w.message)]
    assert len(msgs) == 1 and "not bounded by its time limit" in msgs[0]
    assert "hessian_approximation=limited-memory" in msgs[0] and "Ctrl-C" in msgs[0]
    assert builds == [1]  # one build, which started after the warning
    assert res.options["hessian_approximation"] == "exact"
    # no warning on the recommended path
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        solve(load_problem(slow_small_flat), "ipopt", {"max_iter": 1})
    assert not [w for w in caught if "exact Hessian" in str(w.message)]


def test_markdown_lists_no_recommendations_when_none_applied():
    rows = compare([("rb", HAND_MADE["rosenbrock"]())], ["ipopt"])
    assert "recommends" not in markdown_table(rows)
