"""Issue 10, point 4: hsis compare ends by itself and plots on a plain install."""

import json
import sys
import tomllib
from pathlib import Path

import pytest

from hsis_nlp.cli import build_parser, main

ROOT = Path(__file__).resolve().parents[1]
PROBLEMS = ROOT / "problems"


def _compare_help():
    parser = build_parser()
    sub = next(a for a in parser._actions if a.dest == "command")
    return sub.choices["compare"].format_help()


def test_help_shows_the_default_time_limit():
    assert "(default 60; 0 for none)" in " ".join(_compare_help().split())


def test_every_solve_gets_the_default_limit_and_the_table_records_it(tmp_path, capsys):
    out = tmp_path / "cmp"
    code = main(["compare", str(PROBLEMS / "tube-h3-weights.json"),
                 "--solvers", "ipopt,nlopt:LD_SLSQP", "--out", str(out), "--no-plots"])
    assert code == 0
    rows = json.loads((out / "results.json").read_text())
    assert [r["time_limit"] for r in rows] == [60.0, 60.0]
    assert rows[0]["options"]["max_wall_time"] == 60.0
    assert rows[1]["options"]["maxtime"] == 60.0
    table = (out / "table.md").read_text()
    assert "time limit (s)" in table and "--time-limit 60" in table
    assert all(line.rstrip().endswith("| 60 |") for line in table.splitlines()
               if line.startswith("| tube"))
    assert "time_limit" in (out / "table.csv").read_text().splitlines()[0]


def test_time_limit_zero_means_none(tmp_path, capsys):
    code = main(["compare", str(PROBLEMS / "tube-h3-weights.json"), "--solvers", "ipopt",
                 "--time-limit", "0", "--out", str(tmp_path / "c"), "--no-plots"])
    assert code == 0
    rows = json.loads((tmp_path / "c" / "results.json").read_text())
    assert rows[0]["time_limit"] is None and "max_wall_time" not in rows[0]["options"]


def test_negative_time_limit_is_refused(capsys):
    assert main(["compare", str(PROBLEMS / "tube-h3-weights.json"), "--time-limit", "-1"]) == 2
    assert "--time-limit: expected finite seconds >= 0" in capsys.readouterr().err


@pytest.mark.parametrize("extra, words", [
    (["--solvers", "bogus,ipopt"], "unknown back-end 'bogus'"),
    (["--solvers", "ipopt[max_iter=abc]"], "option max_iter must be an integer, got 'abc'"),
    (["--solvers", "ipopt", "--option", "bogus=1"], "ipopt: unknown option 'bogus'"),
    (["--solvers", "ipopt", "--option", "tol=-1"], "option tol must be > 0 (IPOPT's range)"),
    (["--solvers", "ipopt", "--option", "nlopt/maxeval=5"], "'nlopt' is none of the solvers"),
    (["--solvers", "ipopt", "--time-limit", "nan"], "--time-limit: expected finite seconds >= 0"),
])
def test_solvers_and_options_are_checked_before_the_first_solve(monkeypatch, capsys, extra,
                                                                  words):
    import hsis_nlp.compare as compare

    monkeypatch.setattr(compare, "solve", lambda *a, **k: pytest.fail("a solve started"))
    assert main(["compare", str(PROBLEMS / "tube-h3-weights.json"), *extra]) == 2
    assert words in capsys.readouterr().err


def test_an_option_for_a_solver_spec_with_options_of_its_own(tmp_path):
    out = tmp_path / "c"
    assert main(["compare", str(PROBLEMS / "tube-h3-weights.json"),
                 "--solvers", "ipopt,ipopt[tol=1e-9]", "--option", "ipopt[tol=1e-9]/max_iter=7",
                 "--option", "ipopt/print_level=0", "--out", str(out), "--no-plots"]) == 0
    rows = json.loads((out / "results.json").read_text())
    plain, spec = rows[0]["options"], rows[1]["options"]
    assert spec["max_iter"] == 7 and spec["tol"] == 1e-9 and "max_iter" not in plain


@pytest.mark.parametrize("extra, words", [
    (["--time-limit", "-1"], "--time-limit: expected finite seconds >= 0 (0 for none), got -1"),
    (["--time-limit", "nan"], "--time-limit: expected finite seconds >= 0 (0 for none), got nan"),
    (["--option", "max_iter=-1"], "ipopt: option max_iter must be >= 0 (IPOPT's range)"),
    (["--option", "bound_frac=0.7"], "option bound_frac must be > 0 and <= 0.5"),
])
def test_solve_refuses_out_of_range_values_before_the_solve(monkeypatch, capsys, extra, words):
    import hsis_nlp.backends as backends

    monkeypatch.setattr(backends, "solve", lambda *a, **k: pytest.fail("the solve started"))
    assert main(["solve", str(PROBLEMS / "tube-h3-weights.json"), *extra]) == 2
    assert words in capsys.readouterr().err


def test_plots_without_matplotlib_are_refused_before_the_work(tmp_path, capsys, monkeypatch):
    monkeypatch.setitem(sys.modules, "matplotlib", None)  # as if not installed
    out = tmp_path / "cmp"
    code = main(["compare", str(PROBLEMS / "tube-h3-weights.json"), "--solvers", "ipopt",
                 "--out", str(out)])
    err = capsys.readouterr().err
    assert code == 2 and "the plots need matplotlib" in err and "--no-plots" in err
    assert not out.exists()


def test_matplotlib_and_hypothesis_are_dependencies():
    meta = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    assert any(d.startswith("matplotlib") for d in meta["dependencies"])
    assert any(d.startswith("hypothesis") for d in meta["optional-dependencies"]["dev"])
