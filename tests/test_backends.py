"""The solver back-ends: the Result contract over every back-end, agreement, nlopt specifics."""

import json

import casadi as ca
import numpy as np
import pytest

from _small_problems import HAND_MADE, synthetic
from hsis_nlp.backends import BACKENDS, accepts, check_options, get_backend, solve, time_option
from hsis_nlp.backends.nlopt import gradient_callbacks
from hsis_nlp.errors import SolverError
from hsis_nlp.problem import Problem
from hsis_nlp.result import Result, Status

#: quick options for every solver (the problems are tiny)
QUICK = {
    "ipopt": {"max_wall_time": 20},
    "alternating": {"max_iter": 2000, "max_time": 20},
    "varpro": {"max_time": 20},
}


def _opts(solver):
    if solver.startswith("nlopt"):
        return {"maxtime": 20}
    return dict(QUICK.get(solver, {}))


def _problem(name):
    return HAND_MADE[name]() if name in HAND_MADE else synthetic(name)


PROBLEMS = ["rosenbrock", "bounded_quadratic", "equality_qp", "disc", "closest_flat", "mves",
            "weights"]
SOLVERS = ["ipopt", "nlopt:LD_SLSQP", "nlopt:LD_MMA", "nlopt:LD_CCSAQ", "nlopt:LD_LBFGS",
           "nlopt:AUGLAG", "alternating", "barrier", "varpro"]
#: MMA / CCSAQ / AUGLAG on the flat and the weights: correct but slow, covered elsewhere
SLOW = {(p, s) for p in ("closest_flat", "weights")
        for s in ("nlopt:LD_MMA", "nlopt:LD_CCSAQ", "nlopt:AUGLAG")}
#: (problem, solver) pairs where the back-end takes the problem: its own accepts()
CONTRACT = [(p, s) for p in PROBLEMS for s in SOLVERS
            if accepts(_problem(p), s) and (p, s) not in SLOW]


#: MMA / CCSAQ crawl along Rosenbrock's valley; AUGLAG's inner L-BFGS ends in
#: nlopt's generic FAILURE on the equality QP although its point is right
KNOWN_NOT_OK = {
    ("rosenbrock", "nlopt:LD_MMA"): Status.ITERATION_LIMIT,
    ("rosenbrock", "nlopt:LD_CCSAQ"): Status.ITERATION_LIMIT,
    ("equality_qp", "nlopt:AUGLAG"): Status.NUMERICAL_TROUBLE,
}


@pytest.mark.parametrize("name,solver", CONTRACT)
def test_result_contract(name, solver):
    problem = _problem(name)
    res = solve(problem, solver, _opts(solver))
    assert isinstance(res, Result)
    assert isinstance(res.status, Status)
    assert res.solver.split(":")[0] == solver.split(":")[0]
    assert res.solver.startswith(solver.split(":")[0])
    x = np.asarray(res.x)
    assert x.shape == (problem.n,) and x.dtype == float
    # objective and violation are the Problem's own numbers, not the solver's
    assert res.objective == problem.evaluate(x)
    assert res.constraint_violation == problem.constraint_violation(x)
    assert res.seconds > 0
    assert res.iterations >= 0 and res.evaluations >= 1
    assert res.gradient_evaluations >= 0
    assert res.native_status is not None and isinstance(res.message, str)
    assert isinstance(res.options, dict) and res.options
    assert res.ok == (res.status in (Status.SUCCESS, Status.ACCEPTABLE))
    if res.history:
        t = np.array([h[0] for h in res.history])
        assert np.all(np.diff(t) >= 0) and t[0] >= 0
    # the summary is JSON, the status word is in the vocabulary
    d = json.loads(res.to_json())
    assert d["status"] in {s.value for s in Status}
    assert len(d["x"]) == problem.n
    if (name, solver) in KNOWN_NOT_OK:
        # a known non-success (see KNOWN_NOT_OK): reported as such, with progress made
        assert res.status is KNOWN_NOT_OK[name, solver]
        assert res.objective < problem.evaluate(problem.x0)
        assert np.allclose(x, problem.solution, atol=1e-2)
        return
    # these tiny problems are solved by every back-end that takes them
    assert res.ok, f"{solver} on {name}: {res.status} {res.message}"
    if hasattr(problem, "solution"):
        assert np.allclose(x, problem.solution, atol=2e-4), (x, problem.solution)


@pytest.mark.parametrize("name", ["rosenbrock", "bounded_quadratic", "equality_qp", "disc",
                                  "closest_flat", "mves", "weights"])
def test_ipopt_and_nlopt_agree(name):
    problem = _problem(name)
    a = solve(problem, "ipopt", {"tol": 1e-10})
    b = solve(problem, "nlopt:LD_SLSQP", {"maxtime": 20})
    assert a.ok and b.ok
    scale = max(1.0, abs(a.objective)) if name in HAND_MADE else abs(a.objective)
    assert abs(a.objective - b.objective) <= 1e-5 * scale, (a.objective, b.objective)
    assert b.constraint_violation <= 1e-6


def test_flat_solvers_agree_with_alternating():
    problem = synthetic("closest_flat")
    ref = solve(problem, "alternating", {"tol": 1e-12, "max_iter": 5000})
    for s in ("nlopt:LD_LBFGS", "ipopt"):
        r = solve(problem, s)
        assert r.ok
        assert abs(r.objective - ref.objective) <= 1e-5 * ref.objective
    # and every one of them improves on the PCA start
    assert ref.objective < 0.9 * problem.evaluate(problem.x0)


@pytest.mark.parametrize("name", ["rosenbrock", "disc", "equality_qp", "closest_flat", "mves",
                                  "weights"])
def test_nlopt_gradients_match_finite_differences(name):
    problem = _problem(name)
    objective, constraints = gradient_callbacks(problem)
    rng = np.random.default_rng(1)
    x = problem.x0 + 1e-2 * rng.standard_normal(problem.n) * np.maximum(1, np.abs(problem.x0))
    f, grad = objective(x)
    assert f == pytest.approx(problem.evaluate(x), rel=1e-13, abs=1e-15)
    g, jac = constraints(x)
    assert np.allclose(g, problem.constraints(x), rtol=1e-13, atol=1e-14)
    assert jac.shape == (problem.m, problem.n)
    # central differences along a few random directions (and the coordinate axes if small)
    dirs = [rng.standard_normal(problem.n) for _ in range(4)]
    if problem.n <= 20:
        dirs += list(np.eye(problem.n))
    for d in dirs:
        d = d / np.linalg.norm(d)
        h = 1e-6 * max(1.0, np.linalg.norm(x))
        fd = (problem.evaluate(x + h * d) - problem.evaluate(x - h * d)) / (2 * h)
        assert grad @ d == pytest.approx(fd, rel=1e-5, abs=1e-7 * max(1.0, abs(f)))
        if problem.m:
            gd = (problem.constraints(x + h * d) - problem.constraints(x - h * d)) / (2 * h)
            assert np.allclose(jac @ d, gd, rtol=1e-5, atol=1e-7)


# ---------------------------------------------------------------------------
# nlopt specifics


@pytest.mark.parametrize("algo", ["LD_MMA", "LD_CCSAQ", "LD_LBFGS"])
def test_nlopt_refuses_equalities_naming_the_alternatives(algo):
    with pytest.raises(SolverError) as err:
        solve(HAND_MADE["equality_qp"](), f"nlopt:{algo}")
    msg = str(err.value)
    assert "1 equality" in msg and "LD_SLSQP" in msg and "AUGLAG" in msg and algo in msg


def test_nlopt_lbfgs_refuses_inequalities():
    with pytest.raises(SolverError, match=r"1 inequality constraints.*bounds only.*LD_MMA"):
        solve(HAND_MADE["disc"](), "nlopt:LD_LBFGS")


def test_nlopt_auglag_variants_take_equalities():
    p = HAND_MADE["equality_qp"]()
    for s in ("nlopt:AUGLAG", "nlopt:AUGLAG:LD_MMA", "nlopt:AUGLAG_EQ"):
        r = solve(p, s, {"maxeval": 20000})
        assert np.allclose(r.x, p.solution, atol=1e-4), (s, r.x, r.message)
        assert r.constraint_violation <= 1e-6
    assert solve(p, "nlopt:AUGLAG:LD_MMA").solver == "nlopt:AUGLAG:LD_MMA"
    assert solve(p, "nlopt:AUGLAG").options["local"] == "LD_LBFGS"


def test_nlopt_unknown_names_and_options():
    p = HAND_MADE["rosenbrock"]()
    with pytest.raises(SolverError, match="unknown or unsupported algorithm 'LD_FOO'.*LD_SLSQP"):
        solve(p, "nlopt:LD_FOO")
    with pytest.raises(SolverError, match="no algorithm given"):
        solve(p, "nlopt")
    with pytest.raises(SolverError, match="unknown option.*max_iter"):
        solve(p, "nlopt:LD_LBFGS", {"max_iter": 3})
    with pytest.raises(SolverError, match="takes no local algorithm"):
        solve(p, "nlopt:LD_SLSQP:LD_MMA")


def test_nlopt_refuses_a_dense_jacobian_too_large_with_its_size():
    p = synthetic("mves")  # 279 rows x 9 variables x 8 bytes = 0.02 MB
    with pytest.raises(SolverError) as err:
        solve(p, "nlopt:AUGLAG", {"max_dense_bytes": 10_000})
    msg = str(err.value)
    assert "constraint Jacobian 279 rows x 9 variables" in msg and "ipopt" in msg
    assert "max_dense_bytes = 0.0 MB" in msg
    # SLSQP also holds an n x n quasi-Newton matrix: the weights problem's 276 variables
    w = synthetic("weights")
    with pytest.raises(SolverError, match=r"SLSQP work arrays \(276 variables\)"):
        solve(w, "nlopt:LD_SLSQP", {"max_dense_bytes": 1_000_000})
    # the default (2 GiB) refuses SLSQP on a cat-sized weights problem (72,070 variables)
    from hsis_nlp.backends.nlopt import _memory_estimate

    assert _memory_estimate("LD_SLSQP", None, 72070, 7207)[0] > 2 * 1024 ** 3
    assert _memory_estimate("LD_MMA", None, 16, 7207 * 4)[0] == 8 * 16 * 7207 * 4


def test_nlopt_default_limits_are_set():
    r = solve(HAND_MADE["rosenbrock"](), "nlopt:LD_MMA")
    assert r.options["maxeval"] == 5000 and r.options["maxtime"] == 600
    with pytest.raises(SolverError, match="set maxeval or maxtime"):
        solve(HAND_MADE["rosenbrock"](), "nlopt:LD_MMA", {"maxeval": 0, "maxtime": 0})


def test_nlopt_status_mapping_of_limits():
    p = HAND_MADE["rosenbrock"]()
    r = solve(p, "nlopt:LD_MMA", {"maxeval": 7})
    assert r.status is Status.ITERATION_LIMIT and r.native_status == "MAXEVAL_REACHED"
    assert r.evaluations == 7 and not r.ok
    # a limit still returns the best point, not the start
    assert r.objective < p.evaluate(p.x0)


def test_nlopt_nan_objective_stops_and_reports():
    x = ca.MX.sym("x", 2)
    p = Problem(stage="test", x=x, f=ca.sqrt(x[0]) + x[1] ** 2, g=None, lbx=None, ubx=None,
                lbg=None, ubg=None, x0=[-1.0, 1.0])
    r = solve(p, "nlopt:LD_LBFGS", {"maxeval": 50})
    # it stops (nlopt never stops on a NaN by itself: the evaluation budget ends it)
    assert 1 <= r.evaluations <= 50
    assert not r.ok
    assert np.isnan(r.objective) or r.status is Status.NUMERICAL_TROUBLE


def test_nlopt_roundoff_limited_keeps_its_point():
    # |x - 1| has a kink at the solution: SLSQP stops there with ROUNDOFF_LIMITED,
    # which the python binding raises by default (losing the point)
    x = ca.MX.sym("x", 3)
    p = Problem(stage="test", x=x, f=ca.sum1(ca.fabs(x - 1)), g=None, lbx=None, ubx=None,
                lbg=None, ubg=None, x0=[0.3, -2.0, 5.0])
    r = solve(p, "nlopt:LD_SLSQP", {"ftol_rel": 0, "xtol_rel": 0})
    assert r.native_status == "ROUNDOFF_LIMITED"
    assert r.status is Status.NUMERICAL_TROUBLE and "point is kept" in r.message
    assert np.allclose(r.x, 1.0, atol=1e-6) and r.objective < 1e-5


def test_nlopt_invalid_arguments_become_an_error_result():
    x = ca.MX.sym("x", 2)
    p = Problem(stage="test", x=x, f=ca.sumsqr(x), g=None, lbx=[0.0, 2.0], ubx=[1.0, 1.0],
                lbg=None, ubg=None, x0=[0.5, 1.5])
    r = solve(p, "nlopt:LD_SLSQP")
    assert r.status is Status.ERROR
    assert "invalid arguments" in r.message and "lbx[1] = 2.0 > ubx[1] = 1.0" in r.message
    assert np.array_equal(r.x, [0.5, 1.5]) and r.objective == p.evaluate(r.x)
    q = Problem(stage="test", x=x, f=ca.sumsqr(x), g=x[0], lbx=None, ubx=None,
                lbg=[1.0], ubg=[0.0], x0=[0.5, 1.5])
    r = solve(q, "nlopt:LD_SLSQP")
    assert r.status is Status.ERROR and "lbg[0] = 1.0 > ubg[0] = 0.0" in r.message
    # a non-finite start is refused before any back-end runs (it was an error Result)
    with pytest.raises(SolverError, match="x0 holds NaN or Inf"):
        solve(HAND_MADE["rosenbrock"](), "nlopt:LD_LBFGS", x0=[np.nan, 0.0])


def test_nlopt_moves_x0_into_the_bounds():
    p = HAND_MADE["bounded_quadratic"]()
    r = solve(p, "nlopt:LD_LBFGS", x0=[5.0, 0.0, 0.0])
    assert r.ok and "x0 moved into the bounds at 1 entries" in r.message
    assert np.allclose(r.x, p.solution, atol=1e-6)


class _Boom(ca.Callback):
    """f(x) = sum x^2 that raises where x[0] < 0.5 (the minimum is at 0)."""

    def __init__(self):
        ca.Callback.__init__(self)
        self.construct("boom", {"enable_fd": True})

    def get_n_in(self):
        return 1

    def get_n_out(self):
        return 1

    def get_sparsity_in(self, i):
        return ca.Sparsity.dense(2, 1)

    def eval(self, arg):
        if float(arg[0][0]) < 0.5:
            raise ValueError("boom from the callback")
        return [ca.sumsqr(arg[0])]


def test_nlopt_exception_in_a_callback_is_an_error_result():
    cb = _Boom()
    x = ca.MX.sym("x", 2)
    p = Problem(stage="test", x=x, f=cb(x), g=None, lbx=None, ubx=None, lbg=None, ubg=None,
                x0=[1.0, 1.0])
    r = solve(p, "nlopt:LD_LBFGS")
    assert r.status is Status.ERROR
    assert "exception in a callback" in r.message and "boom from the callback" in r.message
    # the best point seen before the exception is kept, evaluated by the Problem
    assert r.x[0] >= 0.5 and r.objective == p.evaluate(r.x) < 2.0


def test_nlopt_history_of_an_unconstrained_problem_is_the_running_minimum():
    p = HAND_MADE["rosenbrock"]()
    r = solve(p, "nlopt:LD_LBFGS")
    f = np.array([h[1] for h in r.history])
    assert len(f) == r.evaluations
    assert np.all(np.diff(f) <= 0)
    assert f[-1] == pytest.approx(r.objective, abs=1e-12)
    assert f[0] == pytest.approx(p.evaluate(p.x0))


def test_alternating_refuses_constrained_stages():
    with pytest.raises(SolverError, match="closest-flat problems only"):
        solve(synthetic("weights"), "alternating")


def test_alternating_warm_up_on_a_subsample_then_every_vertex():
    problem = synthetic("closest_flat")
    n = problem.structure.vb.shape[0]
    base = {"max_iter": 30, "tol": 0.0, "warmup_min_vertices": 10}
    cold = solve(problem, "alternating", base)
    warm = solve(problem, "alternating", {**base, "warmup_fraction": 0.5, "warmup_iter": 60})
    assert f"warm-up sweeps on {round(n / 2)} of {n} vertices" in warm.message
    assert "warm-up" not in cold.message
    assert warm.objective <= problem.evaluate(problem.x0)
    # the history is one point per sweep (plus the start and the end of the warm-up), in time order
    t = [s for s, _ in warm.history]
    assert t == sorted(t) and len(warm.history) == 30 + 2
    # too few vertices in the subsample: no warm-up at all
    small = solve(problem, "alternating", {**base, "warmup_fraction": 0.5,
                                           "warmup_min_vertices": n})
    assert "warm-up" not in small.message
    assert small.iterations == 30 + 100  # the warm-up's work (200 sweeps x 0.5) in full sweeps
    with pytest.raises(SolverError, match=r"warmup_fraction must be in \[0, 1\]"):
        solve(problem, "alternating", {"warmup_fraction": 1.5})


def test_varpro_refuses_other_stages_and_bad_options():
    with pytest.raises(SolverError, match="closest-flat problems only"):
        solve(synthetic("weights"), "varpro")
    flat = synthetic("closest_flat")
    with pytest.raises(SolverError, match="unknown option 'max_itr'; did you mean 'max_iter'"):
        solve(flat, "varpro", {"max_itr": 3})
    with pytest.raises(SolverError, match="option max_iter must be an integer, got 'abc'"):
        solve(flat, "varpro", {"max_iter": "abc"})
    with pytest.raises(SolverError, match="option max_iter must be an integer, got 2.5"):
        solve(flat, "varpro", {"max_iter": 2.5})
    with pytest.raises(SolverError, match="max_iter must be an integer >= 0, got -1"):
        solve(flat, "varpro", {"max_iter": -1})
    with pytest.raises(SolverError, match="tol must be a finite number >= 0, got nan"):
        solve(flat, "varpro", {"tol": float("nan")})
    with pytest.raises(SolverError, match="method must be one of lbfgs, gauss-newton"):
        solve(flat, "varpro", {"method": "newton"})
    # values from the command line arrive as text
    r = solve(flat, "varpro", {"tol": "1e-7", "max_iter": "2", "method": "gauss-newton"})
    assert r.options["tol"] == 1e-7 and r.options["max_iter"] == 2 and r.iterations <= 2
    # an integral float is an integer (as the other back-ends take it): 1.3e6, "2e0"
    r = solve(flat, "varpro", {"chunk_values": 1.3e6, "max_iter": "2e0", "max_time": 30})
    assert r.options["chunk_values"] == 1_300_000 and type(r.options["chunk_values"]) is int
    assert r.options["max_iter"] == 2 and r.options["max_time"] == 30.0


@pytest.mark.parametrize("options, words", [
    ({"max_iter": -100}, "alternating: max_iter must be an integer >= 0, got -100"),
    ({"max_time": -1}, "alternating: max_time must be a finite number >= 0, got -1.0"),
    ({"tol": "nan"}, "alternating: tol must be a finite number >= 0, got nan"),
    ({"atol": -1}, "alternating: atol must be a finite number >= 0, got -1.0"),
    ({"principal_rtol": float("inf")}, "principal_rtol must be a finite number >= 0, got inf"),
    ({"seed": -1}, "alternating: seed must be an integer >= 0, got -1"),
])
def test_alternating_refuses_values_that_mean_nothing(options, words):
    with pytest.raises(SolverError) as e:
        solve(synthetic("closest_flat"), "alternating", options)
    assert words in str(e.value)


@pytest.mark.parametrize("method", ["lbfgs", "gauss-newton"])
def test_varpro_converges_to_the_optimum(method):
    problem = synthetic("closest_flat")
    ref = solve(problem, "ipopt", {"tol": 1e-12})
    als = solve(problem, "alternating", {"tol": 0, "max_iter": 100})
    r = solve(problem, "varpro", {"method": method, "tol": 1e-12, "als_warmup_iter": 5})
    assert r.ok and r.optimality < 1e-12, r.message
    assert r.objective == pytest.approx(ref.objective, rel=1e-8)
    # where ALS, 100 sweeps on, is still above the optimum
    assert als.objective > r.objective * (1 + 1e-7)
    assert f"optimality {r.optimality:.2e} < tol" in r.message
    assert json.loads(r.to_json(include_x=False))["optimality"] == r.optimality
    # a loose tolerance stops earlier, at a point that does not meet the tight one
    loose = solve(problem, "varpro", {"method": method, "tol": 1e-3, "als_warmup_iter": 0})
    assert loose.ok and 1e-12 < loose.optimality < 1e-3
    assert loose.iterations < r.iterations


def test_varpro_optimality_is_the_decrease_of_one_als_half_step():
    from hsis_nlp.backends.varpro import _Point, orthonormal_flat
    from hsis_nlp.bilinear import flat_coordinates, handles_given_coefficients, reconstruct
    from hsis_nlp.flat_data import FlatData

    problem = synthetic("closest_flat")
    st = problem.structure
    vb, Y = st.vb, st.Y
    r = solve(problem, "varpro", {"max_iter": 3, "als_warmup_iter": 0, "tol": 0})
    assert r.status is Status.ITERATION_LIMIT and r.iterations == 3
    W = orthonormal_flat(st.to_W(r.x))
    z, _ = flat_coordinates(W, vb, Y)
    C = np.column_stack([np.ones(len(z)), z])
    E = float(((reconstruct(W, C, vb) - Y) ** 2).sum())
    E_half = float(((reconstruct(handles_given_coefficients(C, vb, Y), C, vb) - Y) ** 2).sum())
    theta = _Point(W, FlatData(vb, Y)).optimality
    assert theta == pytest.approx(r.optimality, rel=1e-6)
    assert (E - E_half) / E == pytest.approx(theta, rel=1e-5)


@pytest.fixture(scope="module")
def creature_flat():
    """The closest-flat problem of a noisy generated creature (2663 vertices, P=8, H=6)."""
    from hsis_nlp import pipeline
    from hsis_nlp.stages.closest_flat import closest_flat_problem, initial_flat
    from hsis_nlp.synthetic import make_animation

    a = make_animation(n_handles=6, n_poses=8, shape="creature", seed=4, noise=0.002)
    inp = pipeline.SkinInputs.of(a.rest, a.poses, a.faces, 6)
    pv, _ = pipeline.per_vertex_stage({"inputs": inp}, pipeline.skin_options(handles=6),
                                      pipeline.StageLog())
    return closest_flat_problem(inp.rest_n, inp.poses_n, 6, initial_flat(pv, 6))


def test_varpro_subsample_phase_is_reported_and_kept_only_when_it_helps(creature_flat):
    base = {"tol": 1e-10, "warmup_min_vertices": 500}  # a quarter is 666 vertices
    without = solve(creature_flat, "varpro", {**base, "sub_iter": 0})
    assert "L-BFGS iterations on" not in without.message and without.ok
    kept = solve(creature_flat, "varpro", {**base, "sub_iter": 100})
    assert "100 L-BFGS iterations on 666 of 2663 vertices" in kept.message
    assert "not kept" not in kept.message and kept.ok
    assert kept.iterations < without.iterations  # fewer on every vertex after it
    # run to its own optimum, the subsample's flat fits the other vertices worse than the
    # ALS start: it is dropped, and the run is the one without it
    dropped = solve(creature_flat, "varpro", {**base, "sub_iter": 400})
    assert "(not kept: no lower on all vertices)" in dropped.message
    assert dropped.iterations == without.iterations
    assert dropped.objective == without.objective
    # too few vertices for a subsample (the default minimum, 1000): no phase, as ALS's
    small = solve(creature_flat, "varpro", {"tol": 1e-10, "sub_iter": 100})
    assert "L-BFGS iterations on" not in small.message
    with pytest.raises(SolverError, match="sub_iter must be an integer >= 0"):
        solve(creature_flat, "varpro", {"sub_iter": -3})


def test_varpro_mid_phase_runs_on_twice_the_subsample_and_reports_it(creature_flat):
    from hsis_nlp.backends.varpro import check_options, mid_size

    base = {"tol": 1e-10, "warmup_min_vertices": 500, "sub_iter": 60, "max_iter": 5}
    one = solve(creature_flat, "varpro", base)
    two = solve(creature_flat, "varpro", {**base, "mid_iter": 40})
    assert "60 L-BFGS iterations on 666 of 2663 vertices" in one.message
    assert "then" not in one.message.partition("L-BFGS")[2]
    assert ("60 L-BFGS iterations on 666 of 2663 vertices, then 40 L-BFGS iterations on "
            "1332 of 2663 vertices") in two.message
    assert two.iterations == one.iterations == 5  # the full iterations alone are counted
    # 40 iterations on half the vertices move the flat towards the whole problem's optimum
    assert two.objective < one.objective
    # twice the subsample would be all the vertices: no second phase
    half = {**base, "mid_iter": 40, "als_warmup_fraction": 0.5}
    assert mid_size(2663, 6, check_options(half)) == 0
    assert "then" not in solve(creature_flat, "varpro", half).message.partition("L-BFGS")[2]
    with pytest.raises(SolverError, match="mid_iter must be an integer >= 0"):
        solve(creature_flat, "varpro", {"mid_iter": -1})


def test_varpro_chunks_in_turn_replace_the_subsample_phases_on_large_data(creature_flat,
                                                                         monkeypatch):
    from hsis_nlp.backends import varpro
    from hsis_nlp.backends.varpro import check_options, chunk_count

    columns = creature_flat.structure.Y.shape[1]  # 3P
    base = {"tol": 1e-10, "warmup_min_vertices": 200, "sub_iter": 60, "mid_iter": 40,
            "max_iter": 5, "chunk_fraction": 0.1, "chunk_every": 7, "chunk_iter": 30}
    # the quarter (666 vertices) holds 666 x 3P values: from that many on the chunks run
    assert chunk_count(2663, 6, columns, check_options({**base, "chunk_values": 666 * columns}))\
        == 10
    assert chunk_count(2663, 6, columns, check_options({**base, "chunk_values": 667 * columns}))\
        == 0
    assert chunk_count(2663, 6, columns, check_options({**base, "chunk_values": 0})) == 0
    assert chunk_count(2663, 6, columns, check_options({**base, "chunk_values": 1,
                                                        "chunk_iter": 0})) == 0
    # fewer chunks where a tenth is below the minimum; two must fit
    assert chunk_count(2663, 6, 1, check_options({**base, "warmup_min_vertices": 600,
                                                  "chunk_values": 1})) == 4
    assert chunk_count(2663, 6, 1, check_options({**base, "warmup_min_vertices": 600,
                                                  "chunk_values": 1,
                                                  "chunk_fraction": 0.7})) == 0
    seen = []
    real = varpro.FlatData

    def recording(vb, Y, constants=None, parts=None):
        data = real(vb, Y, constants, parts)
        if vb.shape[0] < 2663:  # a chunk (the others are all the vertices)
            seen.append(({tuple(r) for r in np.column_stack([vb, Y])}, len(data.parts)))
        return data
    monkeypatch.setattr(varpro, "FlatData", recording)
    chunked = solve(creature_flat, "varpro", {**base, "chunk_values": 1, "chunk_iter": 100})
    monkeypatch.setattr(varpro, "FlatData", real)
    # 100 iterations, 7 on each chunk: 15 turns over the 10 chunks, no phase on the half
    assert ("100 L-BFGS iterations on 10 of 10 chunks of 266-267 of 2663 vertices in turn "
            "(at most 7 on each)") in chunked.message, chunked.message
    assert "1332" not in chunked.message and chunked.iterations == 5
    assert len(seen) == 15
    rows = [r for r, _ in seen]
    assert all(rows[j] == rows[j + 10] for j in range(5))  # the same ten again, in order
    assert all(not (a & b) for i, a in enumerate(rows[:10]) for b in rows[i + 1:10])
    assert sum(len(r) for r in rows[:10]) == 2663  # they cover the vertices
    assert all(n == 1 for _, n in seen)  # below 2 x MIN_PART_VERTICES: one part each
    # on so small a problem the chunks' flat fits all vertices worse than the ALS start
    # did: it is dropped, and the run goes on from the start as without any phase
    assert "(not kept: no lower on all vertices)" in chunked.message
    without = solve(creature_flat, "varpro", {**base, "sub_iter": 0, "mid_iter": 0})
    assert chunked.objective == without.objective
    # a time limit ends the phase before its first step: no iterations on chunks
    late = solve(creature_flat, "varpro", {**base, "chunk_values": 1, "max_time": 0.0})
    assert "0 L-BFGS iterations on 0 of 10 chunks" in late.message
    # 30 iterations, 7 on each: five of the ten chunks
    short = solve(creature_flat, "varpro", {**base, "chunk_values": 1})
    assert "30 L-BFGS iterations on 5 of 10 chunks" in short.message
    # chunks of at least 2 x MIN_PART_VERTICES vertices run in two parts
    seen.clear()
    monkeypatch.setattr(varpro, "FlatData", recording)
    halves = solve(creature_flat, "varpro", {**base, "chunk_values": 1, "chunk_fraction": 0.5})
    monkeypatch.setattr(varpro, "FlatData", real)
    assert "on 2 of 2 chunks of 1331-1332 of 2663" in halves.message
    assert seen and all(n == 2 for _, n in seen)
    # below the size: the quarter and the half, as without chunks
    plain = solve(creature_flat, "varpro", {**base, "chunk_values": 10 ** 9})
    assert ("60 L-BFGS iterations on 666 of 2663 vertices, then 40 L-BFGS iterations on "
            "1332 of 2663 vertices") in plain.message and "chunks" not in plain.message
    off = solve(creature_flat, "varpro", {**base, "chunk_values": 0})  # 0: never chunks
    assert "chunks" not in off.message and "then 40 L-BFGS iterations on 1332" in off.message
    for bad, match in (({"chunk_fraction": 1.0}, "chunk_fraction must be in"),
                       ({"chunk_fraction": 0}, "chunk_fraction must be in"),
                       ({"chunk_every": 0}, "chunk_every must be >= 1"),
                       ({"chunk_values": -1}, "chunk_values must be an integer >= 0")):
        with pytest.raises(SolverError, match=match):
            solve(creature_flat, "varpro", bad)


def test_varpro_reports_each_iteration_of_its_subsample_and_chunk_phases(creature_flat):
    base = {"tol": 1e-10, "warmup_min_vertices": 200, "sub_iter": 60, "mid_iter": 40,
            "max_iter": 5, "chunk_every": 7, "chunk_iter": 30}
    calls, full = [], []
    r = solve(creature_flat, "varpro", base, phase_callback=lambda *a: calls.append(a),
              callback=lambda it, E: full.append(it))
    # 60 on the quarter, then 40 on the half: one call each, counted over both phases
    assert [c[0] for c in calls] == list(range(1, 101)) and {c[1] for c in calls} == {100}
    assert {c[3] for c in calls[:60]} == {"on 666 of 2663 vertices"}
    assert {c[3] for c in calls[60:]} == {"on 1332 of 2663 vertices"}
    # the sample's energy scaled to all the vertices: the size of the whole problem's
    assert all(0.5 * r.objective < c[2] < 2.0 * r.history[0][1] for c in calls)
    assert full == list(range(1, r.iterations + 1))  # the full iterations as before
    calls.clear()
    solve(creature_flat, "varpro", {**base, "chunk_values": 1},
          phase_callback=lambda *a: calls.append(a))
    assert [c[0] for c in calls] == list(range(1, 31)) and {c[1] for c in calls} == {30}
    assert {c[3] for c in calls} == {"on chunks of 266-267 of 2663 vertices in turn"}


def test_varpro_skips_a_subsample_too_small_for_its_als_matrix():
    # N = 92, H = 3: a tenth is 9 vertices, fewer than 4H (its S would be singular); with no
    # minimum set the phase must still not run (nor crash), and the record says what ran
    problem = synthetic("closest_flat")
    r = solve(problem, "varpro", {"warmup_min_vertices": 0, "als_warmup_fraction": 0.1,
                                  "als_warmup_iter": 0, "tol": 1e-10})
    assert r.ok and "L-BFGS iterations on" not in r.message
    assert r.history[-1][1] == pytest.approx(r.objective, rel=1e-6)


def test_barrier_refuses_other_stages():
    for stage in ("closest_flat", "weights"):
        with pytest.raises(SolverError, match="MVES problems only"):
            solve(synthetic(stage), "barrier")


def test_barrier_and_ipopt_agree_and_warm_start_each_other():
    from hsis_nlp.stages.mves import mves_problem

    # points of a known simplex (its corners among them): the MVES is unique (the
    # problem is not convex; on generic clouds the two may find different local minima)
    rng = np.random.default_rng(3)
    S = rng.standard_normal((5, 4))
    z = np.vstack([S, rng.dirichlet(np.ones(5), 295) @ S])
    for facets in (None, (rng.random((300, 5)) < 0.7) | (np.arange(300) < 5)[:, None]):
        prob = mves_problem(z, facets=facets)
        a = solve(prob, "ipopt", {"tol": 1e-10})
        b = solve(prob, "barrier", {"tol": 1e-10})
        assert a.ok and b.ok, (a.message, b.message)
        # IPOPT relaxes the bounds by 1e-8 (bound_relax_factor): its simplex is a little
        # smaller, with weights down to -1e-8; the barrier's iterates stay inside
        assert b.objective == pytest.approx(a.objective, rel=1e-6)
        assert b.constraint_violation <= 1e-12  # interior iterates: feasible throughout
        # IPOPT started from the barrier's point and multipliers (same sign convention) has
        # nothing left to do
        c = solve(prob, "ipopt", {"tol": 1e-8, "warm_start_init_point": "yes", "mu_init": 1e-9,
                                  "warm_start_bound_push": 1e-9, "warm_start_mult_bound_push": 1e-9},
                  x0=b.x, lam_g0=b.multipliers["lam_g"])
        assert c.ok and c.iterations <= 3, (c.iterations, c.message)
        if facets is None:  # (with some facets left out, the multipliers are not unique)
            np.testing.assert_allclose(b.multipliers["lam_g"], a.multipliers["lam_g"],
                                       atol=1e-5)


def test_barrier_gives_the_same_solve_with_or_without_its_kept_gram_parts(monkeypatch):
    from hsis_nlp.backends import barrier
    from hsis_nlp.stages.mves import mves_problem

    rng = np.random.default_rng(3)
    S = rng.standard_normal((5, 4))
    z = np.vstack([S, rng.dirichlet(np.ones(5), 295) @ S])
    sparse = (rng.random((300, 5)) < 0.25) | (np.arange(300) < 5)[:, None]
    for facets in (None, sparse):  # every pair (packed products) / few (each facet's rows)
        prob = mves_problem(z, facets=facets)
        kept = solve(prob, "barrier", {"tol": 1e-10})
        with monkeypatch.context() as m:
            m.setattr(barrier, "FACET_ROWS_MAX", 0)  # nothing kept: the sums over the rows
            bare = solve(prob, "barrier", {"tol": 1e-10})
        assert kept.ok and bare.ok
        assert bare.objective == pytest.approx(kept.objective, rel=1e-10)
        np.testing.assert_allclose(bare.x, kept.x, rtol=0, atol=1e-8)


def test_barrier_warm_mu_is_the_complementarity_of_a_warm_start():
    from hsis_nlp.backends import barrier
    from hsis_nlp.stages.mves import mves_problem

    # the rule: the mean of lam w over the positive multipliers, within the bounds
    w = np.array([1.0, 2.0, 3.0, 0.5])
    assert barrier._warm_mu(w, np.array([1e-6, 1e-6, 0.0, 0.0]), 1.0) == pytest.approx(1.5e-6)
    assert barrier._warm_mu(w, np.zeros(4), 0.25) == 0.25
    assert barrier._warm_mu(w, np.full(4, 1.0), 1.0) == barrier.WARM_MU_MAX
    assert barrier._warm_mu(w, np.full(4, 1e-20), 1.0) == barrier.WARM_MU_MIN
    # without multipliers the option changes nothing
    prob = mves_problem(np.random.default_rng(3).standard_normal((300, 4)))
    a = solve(prob, "barrier", {"tol": 1e-8})
    b = solve(prob, "barrier", {"tol": 1e-8, "mu_warm": True})
    assert a.ok and a.iterations == b.iterations and a.objective == b.objective
    with pytest.raises(SolverError, match="mu_warm"):
        solve(prob, "barrier", {"mu_warm": "sometimes"})


def test_barrier_reports_a_start_outside_and_limits():
    from hsis_nlp.stages.mves import mves_problem

    z = np.random.default_rng(4).standard_normal((50, 2))
    prob = mves_problem(z)
    outside = prob.x0.copy()
    outside[:] = np.eye(3).ravel()  # the corner simplex of the unit box: points fall outside
    r = solve(prob, "barrier", x0=outside)
    assert r.status is Status.ERROR and "not strictly inside" in r.message
    r = solve(prob, "barrier", {"max_iter": 2})
    assert r.status is Status.ITERATION_LIMIT and r.iterations == 2
    assert r.objective < prob.evaluate(prob.x0)
    with pytest.raises(SolverError, match="barrier: option tol must be a number, got 'tight'"):
        solve(prob, "barrier", {"tol": "tight"})


@pytest.mark.parametrize("options,name", [
    ({"tol": 0}, "tol"), ({"tol": -1e-8}, "tol"), ({"mu_init": 0}, "mu_init"),
    ({"mu_init": -1e-2}, "mu_init"), ({"kappa": 0}, "kappa"), ({"tau_min": 0}, "tau_min"),
    ({"tau_min": 1.5}, "tau_min"), ({"max_iter": -1}, "max_iter"),
    ({"tol": float("nan")}, "tol"),
])
def test_barrier_refuses_option_values_it_cannot_work_with(options, name):
    from hsis_nlp.stages.mves import mves_problem

    # mu_init -1e-2 ran 200 iterations on negative multipliers and returned an
    # iteration-limit point the pipeline would take; tol 0 could never succeed
    prob = mves_problem(np.random.default_rng(4).standard_normal((50, 2)))
    with pytest.raises(SolverError, match=f"barrier: {name} must be"):
        solve(prob, "barrier", options)


def test_barrier_checks_the_size_and_values_of_its_warm_start():
    from hsis_nlp.stages.mves import mves_problem

    prob = mves_problem(np.random.default_rng(4).standard_normal((50, 2)))
    # a lam_g0 of the wrong size was ignored without a word (IPOPT reports an error)
    with pytest.raises(SolverError, match=rf"lam_g0 has 5 entries, the problem has {prob.m}"):
        solve(prob, "barrier", lam_g0=np.ones(5))
    # NaN multipliers reached scipy's triangular solve: a ValueError, not a Result
    with pytest.raises(SolverError, match="lam_g0 holds NaN or Inf"):
        solve(prob, "barrier", lam_g0=np.full(prob.m, np.nan))
    with pytest.raises(SolverError, match=rf"x0 has 3 entries, the problem has {prob.n}"):
        solve(prob, "barrier", x0=np.ones(3))
    r = solve(prob, "barrier", lam_g0=-np.ones(prob.m))
    assert r.ok


def test_barrier_warm_start_with_a_left_out_pair_exactly_on_its_facet():
    import warnings

    from hsis_nlp.stages.mves import mves_problem

    z = np.random.default_rng(2).dirichlet(np.ones(3), 40)[:, :2] * 0.5 + 0.1
    z = np.vstack([z, [[0.0, 0.3]]])  # w_0 = 0 exactly in the start A = I, b = 0
    facets = np.ones((41, 3), bool)
    facets[-1, 0] = False
    prob = mves_problem(z, np.eye(2), np.zeros(2), facets=facets)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # was: divide by zero in the multipliers' clip
        r = solve(prob, "barrier", lam_g0=np.zeros(prob.m))
    assert r.ok, r.message


def test_barrier_newton_matrix_that_is_not_finite_is_numerical_trouble():
    from hsis_nlp.backends.barrier import _regularised_cholesky

    # np.linalg.cholesky returns NaN for a NaN matrix instead of failing
    for delta in (0.0, 1e-3):
        L, _ = _regularised_cholesky(np.array([[np.nan, 0.0], [0.0, 1.0]]), delta)
        assert L is None


# ---------------------------------------------------------------------------
# the declared contract: DEFAULTS, TIME_OPTION, accepts, check_options


def test_every_backend_declares_the_contract():
    for name in BACKENDS:
        mod = get_backend(name)
        assert isinstance(mod.DEFAULTS, dict)
        assert callable(mod.accepts) and callable(mod.check_options) and callable(mod.solve)
        algo = "LD_SLSQP" if name == "nlopt" else None
        # the time option is an option the back-end takes
        key = time_option(name)
        opts = mod.check_options({key: "7.5"}, algo)
        assert opts[key] == 7.5
    # the capability list is the back-ends' own
    assert accepts(synthetic("closest_flat"), "alternating")
    assert not accepts(synthetic("mves"), "alternating")
    assert accepts(synthetic("mves"), "barrier") and not accepts(synthetic("weights"), "barrier")
    assert not accepts(HAND_MADE["equality_qp"](), "nlopt:LD_MMA")
    assert accepts(HAND_MADE["equality_qp"](), "nlopt:AUGLAG")
    assert all(accepts(_problem(p), "ipopt") for p in PROBLEMS)


def test_a_time_limit_reaches_each_backend_through_its_declared_option():
    from hsis_nlp.compare import solver_options

    for solver, key in (("ipopt", "max_wall_time"), ("nlopt:LD_SLSQP", "maxtime"),
                        ("alternating", "max_time"), ("barrier", "max_time"),
                        ("varpro", "max_time")):
        assert solver_options(solver, time_limit=3) == {key: 3.0}
    # a time limit of almost nothing stops the flat's sweeps: the option is the one used
    r = solve(synthetic("closest_flat"), "alternating",
              solver_options("alternating", {"alternating": {"tol": 0}}, time_limit=1e-9))
    assert r.status is Status.TIME_LIMIT


@pytest.mark.parametrize("solver,options,pattern", [
    ("alternating", {"max_itr": 3}, r"alternating: unknown option 'max_itr'; did you mean "
                                     r"'max_iter'\?"),
    ("alternating", {"max_iter": "abc"}, r"alternating: option max_iter must be an integer, "
                                          r"got 'abc'"),
    ("alternating", {"max_iter": 2.5}, "option max_iter must be an integer"),
    ("alternating", {"extrapolate": "maybe"}, "option extrapolate must be true or false"),
    # a fractional value of any float type, and numpy's bools, are no integers
    ("alternating", {"max_iter": np.float32(5.5)}, "option max_iter must be an integer"),
    ("alternating", {"max_iter": np.True_}, "option max_iter must be an integer"),
    ("varpro", {"chunk_iter": np.array(5.7)}, "option chunk_iter must be an integer"),
    ("varpro", {"tol": True}, "option tol must be a number"),
    ("barrier", {"mu_int": 1e-3}, r"barrier: unknown option 'mu_int'; did you mean 'mu_init'\?"),
    ("barrier", {"max_iter": "many"}, "barrier: option max_iter must be an integer"),
    ("nlopt:LD_SLSQP", {"max_eval": 3}, r"unknown option 'max_eval'; did you mean 'maxeval'\?"),
    ("nlopt:LD_SLSQP", {"maxtime": "soon"}, "option maxtime must be a number, got 'soon'"),
    ("ipopt", {"max_itr": 3}, r"ipopt: unknown option 'max_itr'; did you mean 'max_iter'\?"),
    ("ipopt", {"max_iter": "abc"}, "ipopt: option max_iter must be an integer, got 'abc'"),
    ("ipopt", {"max_iter": 2.5}, "ipopt: option max_iter must be an integer, got 2.5"),
    ("ipopt", {"tol": "tight"}, "ipopt: option tol must be a number, got 'tight'"),
    ("ipopt", {"mu_strategy": "adaptiv"}, r"mu_strategy must be one of monotone, adaptive, got "
                                          r"'adaptiv'; did you mean 'adaptive'\?"),
    ("ipopt", {"mu_strategy": 3}, "ipopt: option mu_strategy must be a string"),
])
def test_every_backend_refuses_unknown_options_and_wrong_types(solver, options, pattern):
    with pytest.raises(SolverError, match=pattern):
        check_options(solver, options)
    # and solve() refuses them before solving, with the same words
    problem = {"alternating": synthetic("closest_flat"), "varpro": synthetic("closest_flat"),
               "barrier": synthetic("mves")}.get(solver, HAND_MADE["rosenbrock"]())
    with pytest.raises(SolverError, match=pattern):
        solve(problem, solver, options)


def test_ipopt_options_come_from_ipopt():
    from hsis_nlp.backends.ipopt import ipopt_options

    known = ipopt_options()
    assert len(known) > 200
    assert known["max_iter"][0] == "integer" and known["tol"][0] == "real"
    assert known["hessian_approximation"] == ("string", ("exact", "limited-memory"))
    # command-line strings are converted, and casadi.* plugin options pass through
    opts = check_options("ipopt", {"max_iter": "100", "casadi.print_time": True})
    assert opts["max_iter"] == 100 and opts["print_level"] == 0


def test_barrier_regulariser_is_bounded_by_the_simplex_metric():
    from hsis_nlp.backends.barrier import _regularised_cholesky

    # the Hessian of -log|det A| plus the metric ||A^{-1} dA||^2 is positive semi-definite:
    # an indefinite K (a tiny constraint part) is factored with delta <= 1
    rng = np.random.default_rng(5)
    k = 4
    A = rng.standard_normal((k, k))
    Ai = np.linalg.inv(A)
    Hf = np.einsum("cg,dh->hcgd", Ai, Ai).reshape(k * k, k * k)
    G = np.einsum("hg,cd->hcgd", Ai.T @ Ai, np.eye(k)).reshape(k * k, k * k)
    assert np.linalg.eigvalsh(Hf).min() < -1e-3  # not convex
    assert np.linalg.eigvalsh(Hf + G).min() > -1e-10
    K = Hf + 1e-8 * np.eye(k * k)
    L, delta = _regularised_cholesky(K, 0.0, G)
    assert L is not None and 0 < delta <= 1.0 + 1e-6
    np.testing.assert_allclose(L @ L.T, K + delta * G, atol=1e-9)
    L2, d2 = _regularised_cholesky(K, 0.0)  # the identity rule still works
    assert L2 is not None and d2 > 0


def test_barrier_metric_by_its_entries_factors_exactly_as_the_dense_metric():
    from hsis_nlp.backends.barrier import (_metric_entries, _metric_pattern,
                                           _newton_matrix, _regularised_cholesky)

    rng = np.random.default_rng(11)
    k = 5
    H = k + 1
    n = k * H
    theta = rng.standard_normal((k, H)) + 2 * np.eye(k, H)
    Ai = np.linalg.inv(theta[:, :k])
    # the dense metric ||A^{-1} dA||^2: AiTAi[h, g] at ((h, c), (g, c)), c < k
    G4 = np.zeros((k, H, k, H))
    ar = np.arange(k)
    G4[:, ar, :, ar] = (Ai.T @ Ai)[None]
    G = G4.reshape(n, n)
    rows, cols, vals = _metric_entries(Ai, _metric_pattern(k, H))
    assert len(set(zip(rows.tolist(), cols.tolist()))) == rows.size  # no entry twice
    assert set(rows[rows == cols].tolist()) == set(range(n))  # every diagonal entry
    dense = np.zeros((n, n))
    dense[rows, cols] = vals
    np.testing.assert_array_equal(dense, G)
    # an indefinite Newton matrix (tiny pair Grams), stored column-major as the barrier's
    S = 1e-6 * np.stack([np.eye(H)] * H)
    K = _newton_matrix(S, Ai)
    assert K.flags.f_contiguous and np.linalg.eigvalsh(K).min() < 0
    L1, d1 = _regularised_cholesky(K, 0.0, G)
    L2, d2 = _regularised_cholesky(K, 0.0, lambda: (rows, cols, vals))
    L3, d3 = _regularised_cholesky(np.ascontiguousarray(K), 0.0, G)
    assert d1 == d2 == d3 > 0
    np.testing.assert_array_equal(L1, L2)  # the same factor, bit for bit
    np.testing.assert_array_equal(L1, L3)
    # the metric's diagonal shift is the documented one
    Gs = G + 1e-12 * np.abs(np.diag(G)).max() * np.eye(n)
    np.testing.assert_allclose(L1 @ L1.T, K + d1 * Gs, rtol=0, atol=1e-12)


def test_barrier_newton_matrix_is_the_pairs_gauss_newton_part_plus_the_logdet_hessian():
    from hsis_nlp.backends.barrier import _newton_matrix, _pair_grams

    rng = np.random.default_rng(8)
    N, k = 40, 3
    H = k + 1
    Z = np.column_stack([rng.standard_normal((N, k)), np.ones(N)])
    mask = rng.random((N, H)) < 0.6
    sig = np.where(mask, rng.random((N, H)), 0.0)
    theta = rng.standard_normal((k, H)) + 3 * np.eye(k, H)
    Ai = np.linalg.inv(theta[:, :k])
    K = _newton_matrix(_pair_grams(sig, Z, mask), Ai)
    # the facets' rows kept through a solve give the same sums, as does the unmasked sum
    # (sig is zero off the mask)
    from hsis_nlp.backends.barrier import _facet_rows, _packed_products

    np.testing.assert_allclose(_pair_grams(sig, Z, mask, _facet_rows(Z, mask)),
                               _pair_grams(sig, Z), rtol=1e-12, atol=1e-12)
    # and one product with the packed outer products (both triangles filled)
    packed = _pair_grams(sig, Z, mask, _packed_products(Z))
    np.testing.assert_allclose(packed, _pair_grams(sig, Z), rtol=1e-12, atol=1e-12)
    np.testing.assert_array_equal(packed, packed.transpose(0, 2, 1))
    # J^T Sigma J from the Jacobian rows of the pairs: w_ih = theta_h . zh_i (h < k),
    # w_ik = 1 - sum_h theta_h . zh_i; theta flattened row-major
    Kc = np.zeros((k * H, k * H))
    for i in range(N):
        for h in range(H):
            if mask[i, h]:
                row = np.zeros((k, H))
                row[:] = -Z[i] if h == k else 0.0
                if h < k:
                    row[h] = Z[i]
                Kc += sig[i, h] * np.outer(row.ravel(), row.ravel())
    # Hessian of -log|det A| by central differences of its gradient -A^{-T} (b has none)
    def grad(t):
        g = np.zeros((k, H))
        g[:, :k] = -np.linalg.inv(t.reshape(k, H)[:, :k]).T
        return g.ravel()
    e = 1e-6
    x = theta.ravel()
    Hf = np.column_stack([(grad(x + e * u) - grad(x - e * u)) / (2 * e) for u in np.eye(k * H)])
    np.testing.assert_allclose(K, Kc + Hf, atol=1e-6)


@pytest.fixture(scope="module")
def repeated_poses_flat():
    """A closest-flat problem whose poses repeat (6 noisy poses, 4 of them twice, H=5):
    12 of its 30 pose rows add no direction to the data."""
    from hsis_nlp import pipeline
    from hsis_nlp.stages.closest_flat import closest_flat_problem, initial_flat
    from hsis_nlp.synthetic import make_animation

    a = make_animation(n_handles=5, n_poses=6, shape="creature", seed=2, noise=0.002)
    poses = np.concatenate([a.poses, a.poses[:4]])
    inp = pipeline.SkinInputs.of(a.rest, poses, a.faces, 5)
    pv, _ = pipeline.per_vertex_stage({"inputs": inp}, pipeline.skin_options(handles=5),
                                      pipeline.StageLog())
    return closest_flat_problem(inp.rest_n, inp.poses_n, 5, initial_flat(pv, 5))


@pytest.mark.parametrize("solver, opts", [("varpro", {"tol": 1e-10}),
                                          ("alternating", {"max_iter": 100, "tol": 0})])
def test_flat_back_ends_work_on_the_principal_coordinates_of_the_data(repeated_poses_flat,
                                                                       solver, opts):
    from hsis_nlp.backends.varpro import _Point, orthonormal_flat
    from hsis_nlp.flat_data import FlatData

    problem = repeated_poses_flat
    st = problem.structure
    reduced = solve(problem, solver, opts)
    full = solve(problem, solver, {**opts, "principal_rtol": 0})
    assert "on 18 of 30 principal coordinates of the data, 0 on all" in reduced.message
    assert "principal" not in full.message
    assert reduced.objective == pytest.approx(full.objective, rel=1e-7)
    assert reduced.history[-1][1] == pytest.approx(reduced.objective, rel=1e-7)
    # dropping directions that matter at the energy reached: the solve goes on with all the
    # data, and (varpro) ends at a point stationary for the whole problem
    coarse = solve(problem, solver, {**opts, "principal_rtol": 0.1})
    n_all = int(coarse.message.split(" principal coordinates of the data, ")[1].split()[0])
    assert "of 30 principal coordinates" in coarse.message and n_all > 0
    if solver == "varpro":
        assert coarse.ok and coarse.optimality < 1e-10
        W = orthonormal_flat(st.to_W(coarse.x))
        assert _Point(W, FlatData(st.vb, st.Y)).optimality < 1e-9
        assert coarse.objective == pytest.approx(full.objective, rel=0.02)


@pytest.mark.parametrize("solver", ["alternating", "varpro"])
@pytest.mark.parametrize("kind", ["rank one", "zero"])
def test_flat_back_ends_keep_at_least_H_principal_directions(solver, kind):
    # data of rank one (or none): dropping all but a direction or two would leave the flat
    # fewer rows than its H - 1 basis vectors and its chart need; at least H are kept
    from hsis_nlp.stages.closest_flat import closest_flat_problem

    rng = np.random.default_rng(0)
    N, P, H = 300, 2, 6
    rest = rng.standard_normal((N, 3))
    poses = rng.standard_normal(N)[None, :, None] * rng.standard_normal((P, 1, 3))
    if kind == "zero":
        poses = np.zeros((P, N, 3))
    problem = closest_flat_problem(rest, poses, H, rng.standard_normal((12 * P, H)),
                                   compile=False)
    assert problem.structure.principal_coordinates(1e300) is None  # 3P = 6 = H: no room
    r = solve(problem, solver, {"max_iter": 20})
    plain = solve(problem, solver, {"max_iter": 20, "principal_rtol": 0})
    # the same run as without the reduction (on zero data ALS's flat collapses, which
    # the chart reports, with or without it)
    assert r.status is plain.status and np.isfinite(r.objective), r.message
    assert r.objective == pytest.approx(plain.objective, abs=1e-12)
    if kind == "rank one":
        assert r.status is not Status.ERROR, r.message


def test_flat_principal_coordinates_are_computed_once_per_problem(repeated_poses_flat):
    st = repeated_poses_flat.structure
    a = st.principal_coordinates(1e-6)
    assert a is not None and a.U.shape[1] == 18
    assert st.principal_coordinates(1.0000001e-6) is a  # the same rank: the same copy
    assert st.principal_coordinates(float("inf")) is None  # not finite: no reduction
    assert st.principal_coordinates(float("nan")) is None


@pytest.mark.parametrize("solver", ["alternating", "varpro"])
def test_a_coarse_reduction_never_returns_a_point_above_the_start(repeated_poses_flat, solver):
    # the start's part in dropped directions may fit the data better than what one
    # iteration on the reduced data reaches: the start is kept then
    problem = repeated_poses_flat
    x = solve(problem, "alternating", {"max_iter": 300, "principal_rtol": 0}).x
    opts = {"max_iter": 1, "principal_rtol": 0.1}
    if solver == "varpro":
        opts.update(als_warmup_iter=0, sub_iter=0)
    r = solve(problem, solver, opts, x0=x)
    assert r.objective <= problem.evaluate(x)


@pytest.mark.parametrize("solver", ["ipopt", "alternating", "varpro"])
@pytest.mark.parametrize("x0, words", [
    ("nan", "x0 holds NaN or Inf"), ("short", "x0 has 3 entries, the problem has"),
    ("text", "x0 must be"), ("complex", "x0 must be"),
])
def test_solve_checks_the_start_point_for_every_back_end(solver, x0, words):
    problem = synthetic("closest_flat")
    start = {"nan": np.full(problem.n, np.nan), "short": np.zeros(3), "text": ["a"] * problem.n,
             "complex": problem.x0 + 1j}[x0]
    with pytest.raises(SolverError, match=words):
        solve(problem, solver, x0=start)


@pytest.mark.parametrize("args, words", [
    (("flat.json",), "expected a Problem"), ((None,), "expected a Problem"),
    (("P", 5), "solver must be a name"), (("P", "ipopt", "max_iter=3"), "options must be a dict"),
])
def test_solve_refuses_arguments_of_the_wrong_kind(args, words):
    args = tuple(synthetic("closest_flat") if a == "P" else a for a in args)
    with pytest.raises(SolverError, match=words):
        solve(*args)
