"""The closest flat's vertex data in parts (hsis_nlp.flat_data) and the flat back-ends on it."""

import numpy as np
import pytest

from hsis_nlp import flat_data, solve, threads
from hsis_nlp.bilinear import _flat_solve, flat_constants, handles_given_coefficients
from hsis_nlp.flat_data import FlatData, part_count
from hsis_nlp.threads import limited_threads


def _data(N=1500, P=6, H=5, seed=0):
    rng = np.random.default_rng(seed)
    vb = np.column_stack([rng.standard_normal((N, 3)), np.ones(N)])
    Y = rng.standard_normal((N, 3 * P))
    W = np.linalg.qr(rng.standard_normal((12 * P, H)))[0]
    return vb, Y, W


def test_part_count_splits_only_large_data():
    big = flat_data.PARTS * flat_data.MIN_PART_ENTRIES
    assert part_count(10_000, 27) == 1  # a shared animation's 3P = 27 columns
    assert part_count(10_000, 1200) == flat_data.PARTS  # 400 poses
    n = -(-big // 150)  # the fewest vertices of 150 values that make two parts
    assert part_count(n, 150) == flat_data.PARTS
    assert part_count(n - 1, 150) == 1
    # many values but too few vertices for a part
    assert part_count(2 * flat_data.MIN_PART_VERTICES - 1, 10**6) == 1


def test_parts_give_the_whole_data_solve_and_normal_terms():
    vb, Y, W = _data()
    whole = FlatData(vb, Y, parts=1)
    parted = FlatData(vb, Y, parts=3)
    assert [p[0].shape[0] for p in parted.parts] == [500, 500, 500]
    assert np.shares_memory(parted.parts[1][1], Y)  # views, not copies of the poses
    rows1, e1 = whole.solve(W, 1e-12)
    rows3, e3 = parted.solve(W, 1e-12)
    np.testing.assert_allclose(np.concatenate(rows3, axis=1), rows1[0], rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(np.concatenate(e3), e1[0], rtol=1e-11)
    S1, KY1 = whole.normal_terms(rows1)
    S3, KY3 = parted.normal_terms(rows3)
    np.testing.assert_allclose(S3, S1, rtol=1e-12)
    np.testing.assert_allclose(KY3, KY1, rtol=1e-11, atol=1e-11 * np.abs(KY1).max())
    # the ALS half-steps by parts are bilinear's, in W's own gauge
    Wg = W @ np.triu(np.ones((W.shape[1], W.shape[1])))  # another basis of the same flat
    rows, e = parted.flat_solve(Wg)
    ref_rows, ref_e = _flat_solve(Wg, vb, Y, constants=flat_constants(vb, Y))
    np.testing.assert_allclose(np.concatenate(rows, axis=1), ref_rows, rtol=1e-9, atol=1e-10)
    np.testing.assert_allclose(np.concatenate(e), ref_e, rtol=1e-9)
    C = np.concatenate(rows, axis=1)[:W.shape[1]].T
    np.testing.assert_allclose(parted.handles(rows), handles_given_coefficients(C, vb, Y),
                               rtol=1e-9, atol=1e-10)


def test_threads_give_the_same_bits_as_one_thread():
    from hsis_nlp.stages import kernels

    vb, Y, W = _data()
    serial = FlatData(vb, Y, parts=2)
    threaded = FlatData(vb, Y, parts=2)
    serial.workers, threaded.workers = 1, 2
    lib = kernels.available()
    before = lib.hsis_threads() if lib is not None else None
    for _ in range(3):  # the pool reused
        (r1, e1), (r2, e2) = serial.solve(W, 1e-12), threaded.solve(W, 1e-12)
        assert all(np.array_equal(a, b) for a, b in zip(r1 + e1, r2 + e2))
        (S1, K1), (S2, K2) = serial.normal_terms(r1), threaded.normal_terms(r2)
        assert np.array_equal(S1, S2) and np.array_equal(K1, K2)
    # the workers' kernels share the caller's OpenMP threads; the caller's count is untouched
    if lib is not None:
        assert lib.hsis_threads() == before
        per_worker = threads.side_by_side(lib.hsis_threads, [(), (), ()], 2)
        assert per_worker == [max(1, before // 2)] * 3


@pytest.mark.parametrize("solver, opts", [
    ("varpro", {"max_iter": 25, "sub_iter": 30, "als_warmup_iter": 10,
                "warmup_min_vertices": 300}),
    ("alternating", {"max_iter": 25, "tol": 0, "warmup_fraction": 0.5, "warmup_iter": 10,
                     "warmup_min_vertices": 300})])
def test_flat_back_ends_on_parts(monkeypatch, solver, opts):
    # the same problem with its vertices in one part and in two (on one thread, then on two):
    # the parts change only the rounding of the sums (and so, a little, the path of the
    # iterations), and threads change nothing
    from hsis_nlp import pipeline
    from hsis_nlp.stages.closest_flat import closest_flat_problem, initial_flat
    from hsis_nlp.synthetic import make_animation

    a = make_animation(n_handles=5, n_poses=6, shape="creature", seed=2, noise=0.002)
    inp = pipeline.SkinInputs.of(a.rest, a.poses, a.faces, 5)
    pv, _ = pipeline.per_vertex_stage({"inputs": inp}, pipeline.skin_options(handles=5),
                                      pipeline.StageLog())
    problem = closest_flat_problem(inp.rest_n, inp.poses_n, 5, initial_flat(pv, 5))
    N = problem.structure.vb.shape[0]
    with limited_threads(1):
        one = solve(problem, solver, opts)
        monkeypatch.setattr(flat_data, "MIN_PART_ENTRIES", 1)
        monkeypatch.setattr(flat_data, "MIN_PART_VERTICES", 1)
        assert part_count(N, 18) == 2
        monkeypatch.setattr(threads, "pool_threads", lambda jobs: 1)
        serial = solve(problem, solver, opts)
        monkeypatch.setattr(threads, "pool_threads", lambda jobs: min(jobs, 2))
        threaded = solve(problem, solver, opts)
    assert np.array_equal(serial.x, threaded.x) and serial.objective == threaded.objective
    assert serial.iterations == threaded.iterations
    assert threaded.objective == pytest.approx(one.objective, rel=1e-2)
    assert threaded.objective < problem.evaluate(problem.x0)
