"""hsis compare / hsis solve and the compare module: rows, table, CSV, plots, shipped suite."""

import csv
import json
from pathlib import Path

import pytest

from _small_problems import HAND_MADE, synthetic
from hsis_nlp.cli import main
from hsis_nlp.compare import (
    COLUMNS,
    compare,
    markdown_table,
    parse_spec,
    solver_options,
    split_solvers,
    write_outputs,
)
from hsis_nlp.errors import HsisError
from hsis_nlp.problem_file import load_problem, read_manifest, save_problem
from hsis_nlp.result import Status

PROBLEMS = Path(__file__).resolve().parent.parent / "problems"
SUITE_SMALL = sorted(PROBLEMS.glob("tube-h3-*.json"))


def test_solver_options_routing():
    opts = {"nlopt": {"maxeval": 10}, "nlopt:LD_MMA": {"maxeval": 20}, "ipopt": {"tol": 1}}
    assert solver_options("nlopt:LD_SLSQP", opts) == {"maxeval": 10}
    assert solver_options("nlopt:LD_MMA", opts) == {"maxeval": 20}
    assert solver_options("ipopt", opts, time_limit=5) == {"tol": 1, "max_wall_time": 5.0}
    assert solver_options("alternating", None, time_limit=5) == {"max_time": 5.0}
    assert solver_options("nlopt:LD_MMA", {"nlopt": {"maxtime": 1}}, 5) == {"maxtime": 1}


def test_solver_specs_with_inline_options():
    assert split_solvers("ipopt, ipopt[hessian_approximation=limited-memory,tol=1e-6],"
                         "nlopt:LD_MMA[maxeval=5]") == [
        "ipopt", "ipopt[hessian_approximation=limited-memory,tol=1e-6]", "nlopt:LD_MMA[maxeval=5]"]
    assert parse_spec("ipopt[tol=1e-6;max_iter=3]") == ("ipopt", {"tol": "1e-6", "max_iter": "3"})
    assert parse_spec("nlopt:AUGLAG:LD_MMA") == ("nlopt:AUGLAG:LD_MMA", {})
    with pytest.raises(HsisError, match="inline options are key=value"):
        parse_spec("ipopt[tol]")
    # inline options win over the per-back-end ones
    assert solver_options("ipopt[tol=1]", {"ipopt": {"tol": 2, "max_iter": 5}}) == {
        "tol": "1", "max_iter": 5}
    rows = compare([("rb", HAND_MADE["rosenbrock"]())],
                   ["nlopt:LD_MMA[maxeval=5]", "nlopt:LD_MMA[maxeval=9]"])
    assert [r["solver"] for r in rows] == ["nlopt:LD_MMA[maxeval=5]", "nlopt:LD_MMA[maxeval=9]"]
    assert [r["evaluations"] for r in rows] == [5, 9]


def test_compare_rows_with_refusals_and_unknown_solvers():
    problems = [("eq", HAND_MADE["equality_qp"]()), ("rb", HAND_MADE["rosenbrock"]())]
    rows = compare(problems, ["ipopt", "nlopt:LD_MMA", "alternating", "gurobi"])
    assert [(r["problem"], r["solver"]) for r in rows] == [
        (p, s) for p in ("eq", "rb") for s in ("ipopt", "nlopt:LD_MMA", "alternating", "gurobi")]
    by = {(r["problem"], r["solver"]): r for r in rows}
    assert by["eq", "ipopt"]["status"] == "success"
    assert by["eq", "ipopt"]["objective"] == pytest.approx(25 / 3)
    refused = by["eq", "nlopt:LD_MMA"]
    assert refused["status"] == "error" and "LD_SLSQP" in refused["message"]
    assert refused["objective"] is None and refused["history"] == []
    assert "closest-flat problems only" in by["rb", "alternating"]["message"]
    assert "unknown back-end 'gurobi'" in by["rb", "gurobi"]["message"]
    assert by["rb", "nlopt:LD_MMA"]["status"] == "iteration_limit"
    for r in rows:
        assert set(k for k, _ in COLUMNS) <= set(r)
        assert r["status"] in {s.value for s in Status}


def test_table_csv_json_and_plots(tmp_path):
    problem = synthetic("closest_flat")
    ref = compare([problem], ["alternating"], {"alternating": {"tol": 1e-12}})[0]
    path = save_problem(tmp_path / "flat", problem, reference={
        "objective": ref["objective"], "objective_tol": 1e-6 * ref["objective"],
        "e_rms": ref["e_rms"]})
    loaded = load_problem(path)
    rows = compare([loaded], ["alternating", "nlopt:LD_LBFGS", "ipopt", "nlopt:LD_MMA"],
                   {"nlopt:LD_MMA": {"maxeval": 5}})
    out = write_outputs(rows, tmp_path / "out", command="hsis compare flat.json")
    md = out["markdown"].read_text()
    assert md.startswith("Made by `hsis compare flat.json`")
    assert md.count("\n| flat |") == 4
    assert "| E_RMS |" in md and "| iterations | evaluations | seconds |" in md
    assert "flat / nlopt:LD_MMA: iteration_limit: MAXEVAL_REACHED" in md
    with open(out["csv"]) as fh:
        table = list(csv.DictReader(fh))
    assert [t["solver"] for t in table] == ["alternating", "nlopt:LD_LBFGS", "ipopt",
                                             "nlopt:LD_MMA"]
    for t, r in zip(table, rows):
        assert float(t["objective"]) == pytest.approx(r["objective"], rel=1e-12)
        assert float(t["e_rms"]) == pytest.approx(r["e_rms"])
        assert float(t["seconds"]) > 0
    by = {t["solver"]: t for t in table}
    assert by["alternating"]["reached"] == "True"
    assert by["nlopt:LD_MMA"]["reached"] == "False"
    data = json.loads(out["json"].read_text())
    assert data[0]["history_points"] > 1
    (png,) = out["plots"]
    assert png.name == "flat.png" and png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


@pytest.mark.parametrize("manifest", SUITE_SMALL, ids=lambda p: p.stem)
def test_every_backend_that_takes_a_shipped_problem_reaches_its_reference(manifest):
    # (this test passed when every solver timed out: a limit is now a failure, and the
    # back-ends' own accepts() says which must solve the problem)
    from hsis_nlp.backends import accepts

    problem = load_problem(manifest)
    solvers = ["ipopt", "nlopt:LD_SLSQP", "nlopt:LD_LBFGS", "alternating"]
    rows = compare([problem], solvers, time_limit=120)
    for r in rows:
        if not accepts(problem, r["solver"]):
            assert r["status"] == "error" and r["message"]  # a refusal with its reason
            continue
        assert r["status"] == "success", (r["solver"], r["status"], r["message"])
        assert r["reached"], (r["solver"], r["objective"], r["reference"], r["message"])
        assert r["constraint_violation"] <= 1e-6
    assert accepts(problem, "ipopt") and accepts(problem, "nlopt:LD_SLSQP")


def test_cli_solve_prints_and_writes_json(tmp_path, capsys):
    manifest = PROBLEMS / "tube-h3-mves.json"
    out = tmp_path / "r.json"
    code = main(["solve", str(manifest), "--solver", "nlopt:LD_SLSQP",
                 "--option", "maxeval=500", "--out", str(out)])
    text = capsys.readouterr().out
    assert code == 0
    assert "status       success" in text and "log_volume" in text
    assert "reached" in text and "NOT reached" not in text
    d = json.loads(out.read_text())
    assert d["solver"] == "nlopt:LD_SLSQP" and d["options"]["maxeval"] == 500
    assert d["reference_check"]["reached"] is True
    assert d["stage"] == "mves" and len(d["x"]) == 9
    ref = read_manifest(manifest)["reference"]["objective"]
    assert d["objective"] == pytest.approx(ref, rel=1e-4)


def test_cli_solve_not_converged_exits_1(capsys):
    code = main(["solve", str(PROBLEMS / "tube-h3-flat.json"), "--solver", "nlopt:LD_LBFGS",
                 "--option", "maxeval=3"])
    text = capsys.readouterr().out
    assert code == 1 and "iteration_limit" in text and "NOT reached" in text


def test_cli_solve_bad_input(tmp_path, capsys):
    assert main(["solve", str(tmp_path / "none.json")]) == 2
    assert "does not exist" in capsys.readouterr().err
    assert main(["solve", str(PROBLEMS / "tube-h3-weights.json"), "--solver", "nlopt:LD_MMA"]) == 2
    err = capsys.readouterr().err
    assert "hsis: error:" in err and "LD_SLSQP" in err
    assert main(["solve", str(PROBLEMS / "tube-h3-mves.json"), "--option", "oops"]) == 2
    assert "expected KEY=VALUE" in capsys.readouterr().err


def test_cli_compare_writes_the_outputs(tmp_path, capsys):
    files = [str(PROBLEMS / "tube-h3-mves.json"), str(PROBLEMS / "tube-h3-weights.json")]
    code = main(["compare", *files, "--solvers", "ipopt,nlopt:LD_SLSQP,alternating",
                 "--option", "nlopt/maxeval=2000", "--time-limit", "20",
                 "--out", str(tmp_path / "cmp")])
    assert code == 0
    text = capsys.readouterr().out
    assert text.count("| tube-h3-") == 6
    md = (tmp_path / "cmp" / "table.md").read_text()
    assert "--option nlopt/maxeval=2000" in md and "--time-limit 20" in md
    assert sorted(p.name for p in (tmp_path / "cmp").glob("*.png")) == [
        "tube-h3-mves.png", "tube-h3-weights.png"]
    rows = list(csv.DictReader(open(tmp_path / "cmp" / "table.csv")))
    alt = [r for r in rows if r["solver"] == "alternating"]
    assert all(r["status"] == "error" for r in alt)
    slsqp = [r for r in rows if r["solver"] == "nlopt:LD_SLSQP"]
    assert all(r["status"] == "success" and r["reached"] == "True" for r in slsqp)
    res = json.loads((tmp_path / "cmp" / "results.json").read_text())
    assert all(r["options"].get("maxeval") == 2000 for r in res if r["solver"].startswith("nlopt"))


def test_markdown_table_marks_missing_numbers():
    rows = compare([("rb", HAND_MADE["rosenbrock"]())], ["alternating"])
    md = markdown_table(rows)
    assert "| rb | alternating | error |" in md and "n/a" in md


@pytest.mark.parametrize("solver,option,words", [
    ("alternating", "max_itr=3", "alternating: unknown option 'max_itr'; did you mean 'max_iter'?"),
    ("ipopt", "max_itr=3", "ipopt: unknown option 'max_itr'; did you mean 'max_iter'?"),
    ("ipopt", "max_iter=abc", "ipopt: option max_iter must be an integer, got 'abc'"),
    ("nlopt:LD_LBFGS", "max_eval=3", "unknown option 'max_eval'; did you mean 'maxeval'?"),
])
def test_cli_solve_refuses_a_bad_option_naming_it(solver, option, words, capsys):
    # alternating dropped typos silently (exit 0); IPOPT's own words were
    # ".../ipopt_interface.cpp:320: No such IPOPT option" and "Assertion is_int() failed"
    code = main(["solve", str(PROBLEMS / "tube-h3-flat.json"), "--solver", solver,
                 "--option", option])
    err = capsys.readouterr().err
    assert code == 2 and words in err
    assert ".cpp" not in err and "Traceback" not in err


def test_compare_row_of_a_bad_option_says_which():
    rows = compare([("rb", HAND_MADE["rosenbrock"]())], ["ipopt[max_itr=3]", "ipopt"])
    assert rows[0]["status"] == "error" and "did you mean 'max_iter'" in rows[0]["message"]
    assert rows[1]["status"] == "success"
