"""skin(): accuracy on synthetic ground truth, errors, determinism; `hsis skin` files."""

import json
import re

import numpy as np
import pytest
from scipy.optimize import linear_sum_assignment

from hsis_nlp import HsisError, load_rig, skin
from hsis_nlp import pipeline
from hsis_nlp.cli import main
from hsis_nlp.metrics import e_rms
from hsis_nlp.normalised import normalise_animation
from hsis_nlp.synthetic import make_animation, write_animation


@pytest.fixture(scope="module")
def small():
    return make_animation(n_handles=4, n_poses=5, shape="tube", resolution=10, seed=3)


@pytest.fixture(scope="module")
def skinned(small):
    return skin(small, handles=4,
                flat_options={"max_iter": 3000, "tol": 1e-14})


def test_synthetic_ground_truth_is_recovered(small, skinned):
    rig, report = skinned
    assert report["e_rms"] <= 1e-3
    assert e_rms(small.rest, small.poses, rig.reconstruct(small.rest)) == pytest.approx(
        report["e_rms"])
    # handles match the ground truth up to a permutation
    gt = small.rig.transforms.transpose(1, 0, 2, 3).reshape(4, -1)
    got = rig.transforms.transpose(1, 0, 2, 3).reshape(4, -1)
    cost = np.linalg.norm(gt[:, None] - got[None], axis=2)
    r, c = linear_sum_assignment(cost)
    assert cost[r, c].max() < 1e-2 * np.linalg.norm(gt, axis=1).max()
    # weights are on the simplex
    assert rig.weights.min() >= 0
    np.testing.assert_allclose(rig.weights.sum(axis=1), 1.0, atol=1e-9)


def test_report_contents(small, skinned):
    _, report = skinned
    stages = ("per_vertex", "closest_flat", "mves", "weights", "refine")
    # every stage ran and was timed, within the run's own time (the stages are its parts)
    assert tuple(report["stages"]) == stages
    seconds = [report["stages"][s]["seconds"] for s in stages]
    assert all(t > 0 for t in seconds) and sum(seconds) <= report["seconds"]
    assert report["flat_lower_bound_e_rms"] == report["stages"]["closest_flat"]["e_rms"]
    # the report's numbers are the rig's: the refined energy is the final E_RMS's (E_RMS
    # centres each pose, which can only lower it), up to the round-off of an energy from Gram
    # terms, sum_i w^T Q_i w - 2 q_i^T w + ||y_i||^2: a few eps * sum ||y_i||^2 (normalised)
    E = report["stages"]["refine"]["energy"]
    slack = 16 * np.finfo(float).eps * float((normalise_animation(small.rest, small.poses)[1]
                                              ** 2).sum())
    rms_lo, rms_hi = (1000 * np.sqrt(max(e, 0.0) / small.poses.size) for e in (E - slack,
                                                                               E + slack))
    assert 0.99 * rms_lo <= report["e_rms"] <= rms_hi * (1 + 1e-9)
    assert report["stages"]["mves"]["status"] in ("success", "acceptable")
    assert "casadi" in report["versions"]
    json.dumps(report)  # JSON-ready


def test_refinement_does_not_increase_the_error(small):
    kw = dict(handles=3, flat_options={"max_iter": 30})
    _, plain = skin(small, refine=False, **kw)
    _, refined = skin(small, refine=True, **kw)
    assert refined["e_rms"] <= plain["e_rms"] + 1e-12
    assert "refine" not in plain["stages"]


def test_default_flat_of_an_exact_animation_converges_without_a_warning():
    # an exact LBS animation: varpro's line search ends at the rounding level of E, which is
    # convergence (not numerical trouble, not a warning); a K-sparse rig keeps ALS's flat
    anim = make_animation(n_handles=5, n_poses=6, shape="creature", seed=2)
    said = []
    _, rep = skin(anim, handles=5, refine=False, flat_options={"tol": 0},
                  progress=lambda s, m: said.append(m))
    flat = rep["stages"]["closest_flat"]
    assert any("converged in" in m and "(at the rounding level of E)" in m for m in said), said
    assert flat["solver"] == "varpro" and flat["status"] == "success", flat["message"]
    assert "rounding level" in flat["message"] and flat["e_rms"] < 1e-3
    assert not [w for w in rep["warnings"] if "closest flat" in w]
    assert pipeline.skin_options(max_influences=4).flat_solver == "alternating"
    assert pipeline.skin_options(rigid=True).flat_solver == "alternating"
    assert pipeline.skin_options(flat_solver="ipopt").flat_solver == "ipopt"


def test_varpro_default_iterations_on_all_vertices_follow_the_phases_that_ran():
    opts = pipeline.skin_options(handles=20)
    # a quarter of 7207 vertices is a subsample, half of them the second one: 30 after it
    assert pipeline.flat_options(opts, 7207, 20)["max_iter"] == \
        pipeline.VARPRO_MAX_ITER_AFTER_MID < pipeline.FLAT_DEFAULTS["varpro"]["max_iter"]
    # a quarter of 2663 is below warmup_min_vertices: ALS on all, then the full budget
    assert pipeline.flat_options(opts, 2663, 5)["max_iter"] == \
        pipeline.FLAT_DEFAULTS["varpro"]["max_iter"]
    # the user's max_iter, and the options without a mesh, are left as they are
    mine = pipeline.skin_options(handles=20, flat_options={"max_iter": 77})
    assert pipeline.flat_options(mine, 7207, 20)["max_iter"] == 77
    assert pipeline.flat_options(opts)["max_iter"] == pipeline.FLAT_DEFAULTS["varpro"]["max_iter"]
    no_mid = pipeline.skin_options(handles=20, flat_options={"mid_iter": 0})
    assert pipeline.flat_options(no_mid, 7207, 20)["max_iter"] == \
        pipeline.FLAT_DEFAULTS["varpro"]["max_iter"]


def test_varpro_chunks_in_turn_on_long_sequences_and_large_meshes_only():
    from hsis_nlp.backends.varpro import check_options, chunk_count, mid_size

    opts = pipeline.skin_options(handles=20)
    vo = check_options(pipeline.flat_options(opts))
    # the shared animations' quarters hold far fewer values than the threshold:
    # cat-poses (7207 vertices, 9 poses) and horse-gallop (8431, 48) keep their phases
    assert chunk_count(7207, 20, 27, vo) == 0 and mid_size(7207, 20, vo) == 3604
    assert chunk_count(8431, 20, 144, vo) == 0
    # 10,069 vertices x 400 poses and 40,892 x 50: ten chunks; 5094 x 400: five of 1000+
    assert chunk_count(10069, 20, 1200, vo) == 10 and chunk_count(40892, 20, 150, vo) == 10
    assert chunk_count(5094, 10, 1200, vo) == 5
    # after the chunks, 30 iterations on all vertices, as after the half; with no half
    # (mid_iter=0) too, since the chunks replace it
    assert pipeline.flat_options(opts, 10069, 20, 1200)["max_iter"] \
        == pipeline.VARPRO_MAX_ITER_AFTER_MID
    no_mid = pipeline.skin_options(handles=20, flat_options={"mid_iter": 0})
    assert pipeline.flat_options(no_mid, 10069, 20, 1200)["max_iter"] \
        == pipeline.VARPRO_MAX_ITER_AFTER_MID
    assert pipeline.flat_options(no_mid, 7207, 20, 27)["max_iter"] \
        == pipeline.FLAT_DEFAULTS["varpro"]["max_iter"]


def test_varpro_flat_reports_its_convergence(small):
    lines = []
    kw = dict(handles=3, refine=False)
    rig, report = skin(small, flat_solver="varpro",
                       flat_options={"tol": 1e-10}, progress=lambda s, m: lines.append(m), **kw)
    flat = report["stages"]["closest_flat"]
    assert flat["solver"] == "varpro" and flat["status"] == "success"
    assert flat["optimality"] < 1e-10 and flat["options"]["tol"] == 1e-10
    assert any(re.match(r"converged in \d+ iterations \(optimality", m) for m in lines), lines
    # at least as low a flat as ALS's default sweep budget
    _, als = skin(small, flat_solver="alternating", **kw)
    assert report["flat_lower_bound_e_rms"] <= als["flat_lower_bound_e_rms"] + 1e-9
    assert "optimality" not in als["stages"]["closest_flat"]


def test_recent_decrease_is_the_relative_fall_per_iteration_over_the_last_ones():
    hist = [(0.0, 100.0), (1.0, 10.0), (2.0, 9.0), (3.0, 8.1)]
    # over the last two iterations: (10 - 8.1) / 10 / 2
    assert pipeline.recent_decrease(hist, 2) == (pytest.approx(0.095), 2)
    # a window longer than the history uses all of it
    assert pipeline.recent_decrease(hist, 10) == (pytest.approx((100 - 8.1) / 100 / 3), 3)
    assert pipeline.recent_decrease(hist[:1], 5) is None
    assert pipeline.recent_decrease(hist, 0) is None


def test_a_flat_stopped_by_its_budget_says_how_fast_e_was_still_falling(small):
    noise = make_animation(n_handles=4, n_poses=5, shape="tube", resolution=10, seed=3,
                           noise=1e-3)
    # varpro: its 4 iterations on all vertices, not the start and ALS entries before them
    for solver, per, n in (("varpro", "iteration", 4), ("alternating", "sweep", 5)):
        lines = []
        _, report = skin(noise, handles=4, refine=False, flat_solver=solver,
                         flat_options={"max_iter": 4, "tol": 0.0},
                         progress=lambda s, m: lines.append(m))
        flat = report["stages"]["closest_flat"]
        assert flat["status"] == "iteration_limit", flat["message"]
        rate = flat["recent_decrease"]
        assert 0 < rate < 1
        said = [m for m in lines if "still falling" in m]
        assert said and f"by {rate:.1e} per {per} over the last {n}" in said[0], lines
    # a flat that converged has nothing to say about it
    _, done = skin(small, handles=3, refine=False, flat_solver="varpro",
                   flat_options={"tol": 1e-10})
    assert done["stages"]["closest_flat"]["status"] == "success"
    assert "recent_decrease" not in done["stages"]["closest_flat"]


def test_mves_time_limit_is_a_warning_and_the_rig_stays_exact_on_the_flat():
    anim = make_animation(n_handles=6, n_poses=6, shape="creature", resolution=14, seed=4,
                          noise=1e-3)
    kw = dict(handles=6, refine=False, flat_options={"max_iter": 30})
    _, full = skin(anim, **kw)
    _, cut = skin(anim, mves_time_limit=0.0, **kw)
    assert full["stages"]["mves"]["complete"] and not full["warnings"]
    assert not cut["stages"]["mves"]["complete"]
    assert any("mves: time limit" in w and "enlarged" in w for w in cut["warnings"])
    assert len(cut["warnings"]) == 1  # not also the capped round's iteration limit
    # an enclosing simplex, however large, gives exact barycentric weights: the flat's error
    assert cut["e_rms"] == pytest.approx(cut["flat_lower_bound_e_rms"], rel=1e-6, abs=1e-9)
    assert cut["stages"]["mves"]["log_volume"] > full["stages"]["mves"]["log_volume"]


def test_mves_round_solvers_agree_and_ipopt_finishes_what_the_barrier_does_not(monkeypatch):
    from hsis_nlp import pipeline

    anim = make_animation(n_handles=6, n_poses=6, shape="creature", resolution=14, seed=4,
                          noise=1e-3)
    kw = dict(handles=6, refine=False, flat_options={"max_iter": 30})
    _, fast = skin(anim, **kw)
    _, pure = skin(anim, mves_rounds="ipopt", **kw)
    mf, mp = fast["stages"]["mves"], pure["stages"]["mves"]
    assert mf["complete"] and mp["complete"]
    assert mf["round_solver"] == "barrier" and mf["barrier_iterations"] > 0
    assert fast["stages"]["mves"]["solver_options"]["barrier"]["final"]["tol"] > 0
    assert pure["stages"]["mves"]["solver_options"]["barrier"] is None
    assert mp["barrier_iterations"] == 0 and mp["ipopt_iterations"] == mp["iterations"]
    # barrier rounds hold every facet of each working-set point; IPOPT's only the near ones
    assert mf["constraints"] == 6 * mf["working_set"]
    assert 0 < mp["constraints"] < 6 * mp["working_set"]
    # the barrier solves its final rounds to its KKT tolerance: no second solver, and the
    # report says so
    assert mf["ipopt_solves"] == 0 and mf["status"] == "success"
    assert mf["final_solver"] == "barrier" and mf["optimality"] <= 1e-9
    assert "KKT error" in mf["final_message"]
    # a final round the barrier leaves unconverged goes on to IPOPT (and it agrees soon)
    monkeypatch.setitem(pipeline.MVES_BARRIER_FINAL, "max_iter", 3)
    _, cut = skin(anim, **kw)
    mc = cut["stages"]["mves"]
    assert mc["complete"] and mc["ipopt_solves"] >= 1 and mc["final_solver"] == "ipopt"
    assert mc["status"] == "success" and "optimality" not in mc
    assert abs(mc["log_volume"] - mf["log_volume"]) < 0.5
    # the simplex is exact either way: the rig's error is the flat's
    for rep in (fast, pure):
        assert rep["e_rms"] == pytest.approx(rep["flat_lower_bound_e_rms"], rel=1e-6, abs=1e-9)
    # a local minimum of a non-convex problem: volumes close, not equal
    assert abs(mf["log_volume"] - mp["log_volume"]) < 0.5
    with pytest.raises(HsisError, match="mves_rounds: expected one of barrier, ipopt"):
        skin(anim, mves_rounds="simplex", **kw)


@pytest.mark.slow
def test_mves_final_rounds_converge_in_the_barrier_on_cat_poses_h15(shared_data):
    from hsis_nlp import load_animation

    # before the barrier's Armijo test allowed the round-off of phi, a final round here
    # stalled at KKT error ~5e-10 (steps halved to 1e-8 until 300 iterations) and IPOPT
    # had to finish it
    anim = load_animation(shared_data / "cat-poses.obj", shared_data / "cat-poses")
    _, report = skin(anim, handles=15, refine=False)
    m = report["stages"]["mves"]
    assert m["complete"] and m["final_solver"] == "barrier" and m["status"] == "success"
    assert m["ipopt_solves"] == 0 and m["optimality"] <= 1e-9
    assert report["e_rms"] == pytest.approx(report["flat_lower_bound_e_rms"], rel=1e-6)


def test_mves_round_keeps_the_barrier_point_of_a_time_limit(monkeypatch):
    from hsis_nlp import pipeline
    from hsis_nlp.result import Status
    from hsis_nlp.stages.mves import mves_problem

    # the barrier's iterates are strictly feasible: one cut by the time limit is as good a
    # start as one cut by its iteration limit. It was thrown away and IPOPT restarted from
    # the round's start (measured: a final round of 3000 points, H=25, deadline passed:
    # barrier 1.0 s to objective 102.8, then IPOPT 3.9 s more, returning 112.5)
    prob = mves_problem(np.random.default_rng(0).standard_normal((200, 4)))
    monkeypatch.setitem(pipeline.MVES_BARRIER_LOOSE, "max_time", 0.0)
    monkeypatch.setitem(pipeline.MVES_BARRIER_FINAL, "max_time", 0.0)
    log = []
    r = pipeline._mves_round(prob, prob.x0, True, None, "barrier", None, log)
    assert [x.solver for x in log] == ["barrier"] and r.status is Status.TIME_LIMIT
    log = []
    r = pipeline._mves_round(prob, prob.x0, False, None, "barrier", None, log)
    assert [x.solver for x in log] == ["barrier", "ipopt"] and log[0].status is Status.TIME_LIMIT
    assert r.options["warm_start_init_point"] == "yes"  # from the barrier's point and multipliers
    assert r.ok


def test_mves_warm_rounds_start_from_their_complementarity(monkeypatch):
    from hsis_nlp import pipeline
    from hsis_nlp.stages.mves import enclosing_simplex

    # a Gaussian cloud's working-set rounds, with and without mu_warm: the same simplex in
    # fewer barrier iterations (the warm rounds need not climb back to mu_init first)
    z = np.random.default_rng(0).standard_normal((2000, 5))
    runs = []
    for warm in (False, True):
        monkeypatch.setitem(pipeline.MVES_BARRIER_WARM, "mu_warm", warm)
        monkeypatch.setitem(pipeline.MVES_BARRIER_FINAL, "mu_warm", warm)
        solves = []
        s = enclosing_simplex(z, lambda p, x0, loose, lam: pipeline._mves_round(
            p, x0, loose, lam, "barrier", None, solves))
        assert s.complete and solves[-1].ok
        runs.append((sum(r.iterations for r in solves), -np.linalg.slogdet(s.A)[1]))
    (cold, v_cold), (warm, v_warm) = runs
    assert v_warm == pytest.approx(v_cold, abs=1e-6)
    assert warm < cold, runs


def test_deterministic(small):
    kw = dict(handles=3, flat_options={"max_iter": 20}, refine_max_iter=3)
    a, _ = skin(small, **kw)
    b, _ = skin(small, **kw)
    np.testing.assert_array_equal(a.weights, b.weights)
    np.testing.assert_array_equal(a.transforms, b.transforms)


@pytest.mark.parametrize("handles, pattern", [
    (1, "at least 2 handles"),
    (10 ** 6, r"H can be at most 15 here .*; use H <= 15"),
    (17, r"H can be at most 15 here .*; use H <= 15"),
])
def test_bad_handle_counts(small, handles, pattern):
    with pytest.raises(HsisError, match=pattern):
        skin(small, handles=handles)


def test_static_animation_is_refused(small):
    poses = np.repeat(small.rest[None], 3, axis=0)
    with pytest.raises(HsisError, match="static animation"):
        skin(small.rest, small.faces, poses, handles=3)


def test_nan_and_shape_errors(small):
    poses = small.poses.copy()
    poses[0, 5, 1] = np.nan
    with pytest.raises(HsisError, match="NaN"):
        skin(small.rest, small.faces, poses, handles=3)
    with pytest.raises(HsisError, match="same vertices"):
        skin(small.rest, small.faces, small.poses[:, :-1], handles=3)


def test_cli_skin_writes_rig_and_report(tmp_path, small, capsys):
    paths = write_animation(tmp_path / "anim", small)
    out = tmp_path / "out"
    code = main(["skin", str(paths.rest), str(tmp_path / "anim" / "poses"), "-H", "4",
                 "-o", str(out), "--write-poses", "-q", "--flat-option", "max_iter=3000", "--flat-option", "tol=1e-14"])
    assert code == 0
    rig = load_rig(out / "rig.npz")
    rep = json.loads((out / "report.json").read_text())
    assert rig.weights.shape == (small.rest.shape[0], 4)
    assert rep["e_rms"] <= 1e-3
    assert len(list((out / "poses").glob("*.obj"))) == small.poses.shape[0]
    assert "E_RMS" in capsys.readouterr().out
    # nothing half-written is left beside OUT
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".hsis-")]


def test_cli_skin_error_writes_nothing(tmp_path, small, capsys):
    paths = write_animation(tmp_path / "anim", small)
    out = tmp_path / "out"
    code = main(["skin", str(paths.rest), str(tmp_path / "anim" / "poses"), "-H", "1",
                 "-o", str(out), "-q"])
    assert code == 2
    assert "at least 2 handles" in capsys.readouterr().err
    assert not out.exists()


def test_skin_and_the_recipes_start_from_the_same_flat(small):
    # one weighted-PCA start (stages.closest_flat.initial_flat) and one normalisation
    from hsis_nlp.problem_file import flat_problem_from_animation

    probs = []
    skin(small, handles=3, refine=False,
         flat_options={"max_iter": 2}, problems_out=probs)
    recipe = flat_problem_from_animation(small.rest, small.faces, small.poses, 3)
    np.testing.assert_array_equal(probs[0].x0, recipe.x0)
    np.testing.assert_array_equal(probs[0].inputs["poses"], recipe.inputs["poses"])


def test_unknown_skin_option_names_the_closest(small):
    with pytest.raises(HsisError, match=r"unknown option 'refine_tl'; did you mean 'refine_tol'"):
        skin(small, handles=3, refine_tl=1e-3)


def test_a_stage_added_to_the_sequence_is_run_and_reported(small):
    from hsis_nlp import pipeline

    seen = {}

    def halve_weights_of_handle_0(values, options, log):
        # a stage after the weights: reads the last fit, returns a new one and its entry
        fit = pipeline.last_fit(values)
        seen["before"] = fit.w.copy()
        w = fit.w.copy()
        w[:, 0] *= 0.5
        log.warn("test", "test stage ran")
        return pipeline.LbsFit(fit.X, w / w.sum(axis=1, keepdims=True)), {"changed": True}

    opts = pipeline.skin_options(handles=3, flat_options={"max_iter": 5}, refine=False)
    inputs = pipeline.SkinInputs.of(small.rest, small.poses, small.faces, 3)
    log = pipeline.StageLog()
    stages = pipeline.STAGES[:4] + (("test", halve_weights_of_handle_0),) + pipeline.STAGES[4:]
    values, entries = pipeline.run_stages(inputs, opts, log, stages)
    assert list(entries) == ["per_vertex", "closest_flat", "mves", "weights", "test"]
    assert entries["test"]["changed"] and entries["test"]["seconds"] > 0
    assert values["refine"] is None and log.warnings == ["test stage ran"]
    # the rig comes from the last fit: the test stage's
    last = pipeline.last_fit(values)
    assert last is values["test"] and not np.allclose(last.w, seen["before"])
    np.testing.assert_array_equal(seen["before"], values["weights"].w)


@pytest.mark.parametrize("kw,pattern", [
    (dict(flat_solver="alternating", flat_options={"max_itr": 400}),
     r"alternating: unknown option 'max_itr'; did you mean 'max_iter'\?"),
    (dict(flat_solver="alternating", flat_options={"max_iter": "abc"}),
     "alternating: option max_iter must be an integer"),
    # the default flat back-end of a dense rig
    (dict(flat_options={"memroy": 2}), r"varpro: unknown option 'memroy'; did you mean "
                                       r"'memory'\?"),
    (dict(flat_options={"max_iter": -1}), "varpro: max_iter must be an integer >= 0"),
    (dict(flat_solver="ipopt", flat_options={"tol": "x"}), "ipopt: option tol must be a number"),
    (dict(mves_options={"mu_strategi": "adaptive"}), r"ipopt: unknown option 'mu_strategi'; "
                                                     r"did you mean 'mu_strategy'\?"),
])
def test_bad_back_end_options_are_refused_before_any_work(small, kw, pattern):
    said = []
    with pytest.raises(HsisError, match=pattern):
        skin(small.rest, small.poses, small.faces, handles=3,
             progress=lambda stage, msg: said.append(stage), **kw)
    assert said == []  # not even Stage 1 ran


def test_cli_refuses_a_misspelt_flat_option(tmp_path, small, capsys):
    paths = write_animation(tmp_path / "anim", small)
    code = main(["skin", str(paths.rest), str(tmp_path / "anim" / "poses"), "-H", "3",
                 "-o", str(tmp_path / "out"), "-q", "--flat-option", "max_itr=400"])
    assert code == 2
    assert "did you mean 'max_iter'" in capsys.readouterr().err
    assert not (tmp_path / "out").exists()


def test_a_run_that_would_not_fit_in_memory_is_warned_before_any_work(monkeypatch):
    from hsis_nlp import memory, pipeline

    # the estimate grows with the input and the handles, about linearly in N and P
    est = memory.estimate_peak_mib
    assert est(10000, 400, 20) > est(10000, 400, 10) > est(10000, 100, 10) > memory.BASE_MIB
    assert est(20000, 100, 10) - memory.BASE_MIB == pytest.approx(
        2 * (est(10000, 100, 10) - memory.BASE_MIB))
    assert 3.5 < (est(10000, 400, 10) - memory.BASE_MIB) / (est(10000, 100, 10)
                                                            - memory.BASE_MIB) < 4
    assert memory.memory_warning(1000, 10, 10, available=1e9) is None
    msg = memory.memory_warning(40000, 400, 30, available=100.0)
    assert "MiB" in msg and "N=40000" in msg and "fewer poses" in msg
    assert memory.available_mib("/nonexistent/meminfo") is None
    anim = make_animation(n_handles=3, n_poses=3, shape="tube", resolution=8, seed=0)
    seen = []

    def stop_before_the_stages(inputs, options, log):
        seen.append(list(log.warnings))
        raise KeyboardInterrupt

    monkeypatch.setattr(memory, "available_mib", lambda meminfo=None: 1.0)
    monkeypatch.setattr(pipeline, "run_stages", stop_before_the_stages)
    with pytest.raises(KeyboardInterrupt):
        skin(anim, handles=3)
    assert seen and any(w.startswith("memory: this run needs about") for w in seen[0])


def test_the_flat_says_when_it_works_on_principal_coordinates():
    # 4 of 10 noisy poses repeat: 12 of the 30 pose coordinates add no direction
    a = make_animation(n_handles=5, n_poses=6, shape="creature", seed=2, noise=0.002)
    poses = np.concatenate([a.poses, a.poses[:4]])
    for solver in ("varpro", "alternating"):
        lines = []
        _, report = skin(a.rest, a.faces, poses, handles=5, refine=False, flat_solver=solver,
                         progress=lambda s, m: lines.append(m))
        said = [m for m in lines if "principal directions" in m]
        assert len(said) == 1 and "on 18 of the poses' 30 coordinates" in said[0], lines
        assert "18 of 30 principal coordinates" in report["stages"]["closest_flat"]["message"]
    lines = []
    skin(a.rest, a.faces, poses, handles=5, refine=False, progress=lambda s, m: lines.append(m),
         flat_options={"principal_rtol": 0})
    assert not any("principal" in m for m in lines)
