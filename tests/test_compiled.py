"""Compiled CasADi functions (hsis_nlp.compiled) and the closest flat's compiled objective."""

import json
import warnings

import casadi as ca
import numpy as np
import pytest

from hsis_nlp import compiled
from hsis_nlp.backends import solve
from hsis_nlp.backends.nlopt import gradient_callbacks
from hsis_nlp.stages.closest_flat import closest_flat_problem, pca_flat
from hsis_nlp.stages.per_vertex import homogeneous, stacked_positions
from hsis_nlp.synthetic import make_animation

needs_cc = pytest.mark.skipif(compiled.compiler() is None,
                              reason="no C compiler (cc or gcc) on the PATH")


@pytest.fixture
def cache(tmp_path, monkeypatch):
    monkeypatch.setenv("HSIS_CACHE", str(tmp_path / "cache"))
    return tmp_path / "cache" / "compiled"


@pytest.fixture(scope="module")
def anim():
    return make_animation(n_handles=3, n_poses=2, shape="tube", resolution=6, noise=1e-3, seed=2)


def _term():
    a = ca.SX.sym("a", 2)
    y = ca.SX.sym("y")
    w = ca.SX.sym("w", 3)
    return ca.Function("t", [a, y, w], [ca.sumsqr(a * w[:2] - y) * w[2] + ca.sin(a[0] * w[1])])


def _data(n=7, seed=1):
    rng = np.random.default_rng(seed)
    return rng.standard_normal((n, 2)), rng.standard_normal((n, 1)), rng.standard_normal(3)


@needs_cc
def test_summed_map_value_and_both_gradients_match_casadis_map(cache):
    term = _term()
    A, Y, w0 = _data()
    n = len(A)
    F, info = compiled.summed_map(term, n, [2], "test_sum")
    assert info["evaluation"] == "compiled" and not info["cached"]
    w = ca.MX.sym("w", 3)
    a = ca.MX.sym("a", 2 * n)
    mine = F(w, a, ca.DM(Y.ravel()))
    plain = term.map("m", "serial", n, [2], [0])(ca.reshape(a, 2, n), ca.DM(Y.T), w)
    for e in (mine, plain):
        assert e.size() == (1, 1)
    fm = ca.Function("fm", [w, a], [mine, ca.gradient(mine, w), ca.gradient(mine, a)])
    fp = ca.Function("fp", [w, a], [plain, ca.gradient(plain, w), ca.gradient(plain, a)])
    for k in range(3):
        wk, ak = w0 + 0.3 * k, A.ravel() * (1 + 0.1 * k)
        for u, v in zip(fm(wk, ak), fp(wk, ak)):
            np.testing.assert_allclose(np.array(u), np.array(v), rtol=1e-12, atol=1e-12)


@needs_cc
def test_library_is_cached_and_a_corrupt_or_stale_file_is_rebuilt(cache):
    term = _term()
    n = 4
    _, first = compiled.summed_map(term, n, [2], "test_sum")
    _, again = compiled.summed_map(term, n, [2], "test_sum")
    assert again["cached"] and again["key"] == first["key"]
    so = cache / f"test_sum-{first['key']}.so"
    record = cache / f"test_sum-{first['key']}.json"
    assert so.is_file() and json.loads(record.read_text())["casadi"] == ca.__version__
    # a truncated library (its checksum no longer matches): compiled again, not loaded
    # (written as a new file: the loaded library's pages must stay as they are)
    bad = so.with_suffix(".bad")
    bad.write_bytes(so.read_bytes()[:100])
    bad.replace(so)
    F, info = compiled.summed_map(term, n, [2], "test_sum")
    assert not info["cached"] and info["key"] == first["key"]
    A, Y, w0 = _data(n)
    plain = term.map("m", "serial", n, [2], [0])(ca.DM(A.T), ca.DM(Y.T), ca.DM(w0))
    assert float(F(w0, A.ravel(), Y.ravel())) == pytest.approx(float(plain), rel=1e-13)
    # a record that is not JSON: compiled again
    record.write_text("{not json")
    assert not compiled.summed_map(term, n, [2], "test_sum")[1]["cached"]
    # another source (other n) is another key; no temporary files are left behind
    assert compiled.summed_map(term, n + 1, [2], "test_sum")[1]["key"] != first["key"]
    assert sorted(p.suffix for p in cache.iterdir()) == [".json", ".json", ".so", ".so"]


def test_no_compiler_gives_the_plain_expression_and_a_warning(anim, cache, monkeypatch):
    monkeypatch.setenv("HSIS_CC", "none")
    assert compiled.compiler() is None
    W0 = pca_flat(_stage1(anim), 3)
    prob = closest_flat_problem(anim.rest, anim.poses, 3, W0)
    with pytest.warns(UserWarning, match="not compiled.*no C compiler"):
        prob.f
    assert prob.evaluation["evaluation"] == "plain"
    assert prob.evaluate_symbolic(prob.x0) == pytest.approx(prob.evaluate(prob.x0), rel=1e-10)
    assert not cache.exists()


def _stage1(anim):
    from hsis_nlp.mesh import one_ring
    from hsis_nlp.stages.per_vertex import per_vertex_transforms

    return per_vertex_transforms(anim.rest, anim.poses, one_ring(anim.faces, len(anim.rest)),
                                 faces=anim.faces).x


@needs_cc
def test_compiled_and_plain_flat_objective_agree_on_random_points(anim, cache):
    W0 = pca_flat(_stage1(anim), 3)
    fast = closest_flat_problem(anim.rest, anim.poses, 3, W0)
    plain = closest_flat_problem(anim.rest, anim.poses, 3, W0, compile=False)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # neither warns
        fast.f, plain.f
    assert fast.evaluation["evaluation"] == "compiled"
    assert plain.evaluation["evaluation"] == "plain"
    rng = np.random.default_rng(3)
    gf, gp = fast.function("grad_f"), plain.function("grad_f")
    for k in range(5):
        x = fast.x0 + (0.05 * k) * rng.standard_normal(fast.n)
        f1, f2 = fast.evaluate_symbolic(x), plain.evaluate_symbolic(x)
        assert f1 == pytest.approx(f2, rel=1e-12)
        # the numpy twin (explicit residuals, another gauge) agrees to rounding too
        assert f1 == pytest.approx(fast.evaluate(x), rel=1e-8)
        np.testing.assert_allclose(np.array(gf(x, [])).ravel(), np.array(gp(x, [])).ravel(),
                                   rtol=1e-10, atol=1e-12 * max(1.0, f1))
    # nlopt's callbacks are the compiled functions: their gradient is the objective's
    obj, _ = gradient_callbacks(fast)
    x = fast.x0 + 0.01 * rng.standard_normal(fast.n)
    f, g = obj(x)
    d = rng.standard_normal(fast.n)
    h = 1e-6
    fd = (fast.evaluate_symbolic(x + h * d) - fast.evaluate_symbolic(x - h * d)) / (2 * h)
    assert g @ d == pytest.approx(fd, rel=1e-5, abs=1e-9)


@needs_cc
def test_ipopt_exact_hessian_still_works_on_the_compiled_flat(anim, cache):
    # the compiled objective has first derivatives only: the exact Hessian comes from
    # the plain expression of the same term (Problem.hess_lag)
    W0 = pca_flat(_stage1(anim), 3)
    prob = closest_flat_problem(anim.rest, anim.poses, 3, W0)
    exact = solve(prob, "ipopt", {"tol": 1e-10, "max_iter": 200})
    assert prob.evaluation["evaluation"] == "compiled"
    plain = closest_flat_problem(anim.rest, anim.poses, 3, W0, compile=False)
    same = solve(plain, "ipopt", {"tol": 1e-10, "max_iter": 200})
    assert exact.status.ok and same.status.ok
    assert exact.objective == pytest.approx(same.objective, rel=1e-9)
    assert abs(exact.iterations - same.iterations) <= 2
    assert exact.objective < 0.9 * prob.evaluate(prob.x0)


def _tube_flat(anim):
    return closest_flat_problem(anim.rest, anim.poses, 3, pca_flat(_stage1(anim), 3))


@needs_cc
def test_compare_says_what_evaluated_each_row_and_how_fast(anim, cache, tmp_path):
    from hsis_nlp.compare import compare, write_outputs

    rows = compare([("tube", _tube_flat(anim))],
                   ["ipopt[hessian_approximation=limited-memory]", "nlopt:LD_LBFGS",
                    "alternating"], options={"ipopt": {"max_iter": 20}}, time_limit=20)
    by = {r["solver"].split("[")[0]: r for r in rows}
    assert by["ipopt"]["evaluation"] == "compiled C"
    assert by["nlopt:LD_LBFGS"]["evaluation"] == "compiled C"
    assert by["alternating"]["evaluation"] == "own"
    for s in ("ipopt", "nlopt:LD_LBFGS"):
        assert by[s]["f_per_second"] > 0 and by[s]["grad_per_second"] > 0
        assert not by[s]["warnings"]
    out = write_outputs(rows, tmp_path / "out", plots=False)
    head = out["markdown"].read_text().splitlines()[0]
    assert "f evals/s" in head and "grad evals/s" in head and "evaluated by" in head
    import csv

    with open(out["csv"]) as fh:
        csv_rows = list(csv.DictReader(fh))
    assert csv_rows[0]["evaluation"] == "compiled C" and float(csv_rows[0]["grad_per_second"]) > 0


def test_compare_shows_the_warning_when_nothing_compiles(anim, cache, monkeypatch, tmp_path):
    from hsis_nlp.compare import compare, markdown_table

    monkeypatch.setenv("HSIS_CC", "none")
    rows = compare([("tube", _tube_flat(anim))], ["nlopt:LD_LBFGS"], time_limit=10)
    assert rows[0]["evaluation"] == "CasADi"
    assert any("not compiled" in w for w in rows[0]["warnings"])
    assert "Warnings:" in markdown_table(rows) and "not compiled" in markdown_table(rows)


@needs_cc
def test_hsis_solve_prints_the_evaluation_rates_and_what_evaluated(cache, capsys, monkeypatch):
    from pathlib import Path

    from hsis_nlp.cli import main

    flat = Path(__file__).resolve().parent.parent / "problems" / "tube-h3-flat.json"
    assert main(["solve", str(flat), "--solver", "nlopt:LD_LBFGS"]) == 0
    line = next(x for x in capsys.readouterr().out.splitlines() if x.startswith("evaluations  f"))
    assert line.endswith("(compiled C)") and float(line.split()[2].rstrip("/s,")) > 0
    assert main(["solve", str(flat), "--solver", "alternating"]) == 0
    assert "(own)" in capsys.readouterr().out
    monkeypatch.setenv("HSIS_CC", "none")
    assert main(["solve", str(flat), "--solver", "ipopt"]) == 0
    assert "(CasADi)" in capsys.readouterr().out


def test_a_stale_build_folder_is_removed_and_a_fresh_one_kept(tmp_path):
    import os
    import time

    from hsis_nlp.compiled import COMPILE_TIMEOUT, _remove_stale_builds

    old = tmp_path / ".hsis_flat-old"
    new = tmp_path / ".hsis_flat-new"
    other = tmp_path / ".other-old"
    for d in (old, new, other):
        d.mkdir()
        (d / "hsis_flat.so").write_bytes(b"x")
    past = time.time() - 2 * COMPILE_TIMEOUT
    os.utime(old, (past, past))
    os.utime(other, (past, past))
    _remove_stale_builds(tmp_path, "hsis_flat")
    assert not old.exists() and new.exists() and other.exists()
