"""The stages one by one: per-vertex fits, the flat chart and coordinates, MVES, weights."""

import numpy as np
import pytest

from hsis_nlp.backends import solve
from hsis_nlp.bilinear import flat_coordinates, handles_given_coefficients, reconstruct
from hsis_nlp.errors import ProblemError
from hsis_nlp.mesh import one_ring
from hsis_nlp.stages.closest_flat import FlatChart, closest_flat_problem, pca_flat
from hsis_nlp.stages.mves import barycentric, enclosing_simplex, mves_problem, simplex_vertices
from hsis_nlp.stages.per_vertex import (face_incidence, homogeneous, per_vertex_transforms,
                                        stacked_positions, vertex_normals)
from hsis_nlp.stages.weights import project_to_simplex, solve_weights, weights_problem
from hsis_nlp.synthetic import make_animation


@pytest.fixture(scope="module")
def anim():
    return make_animation(n_handles=4, n_poses=4, shape="tube", resolution=10, seed=5)


def _ipopt(prob, x0, loose=False, lam_g0=None):
    return solve(prob, "ipopt", {"tol": 1e-9}, x0=x0)


def test_per_vertex_is_exact_for_one_affine_motion(anim):
    rng = np.random.default_rng(0)
    T = np.eye(3, 4) + 0.2 * rng.standard_normal((3, 3, 4))  # P=3 affine maps
    poses = np.einsum("prc,nc->pnr", T, homogeneous(anim.rest))
    pv = per_vertex_transforms(anim.rest, poses, one_ring(anim.faces, len(anim.rest)),
                               faces=anim.faces)
    expected = T.reshape(-1)  # x[12p + 4r + c] = T_p[r, c]
    # rings with the virtual normal point move the normal rigidly, so only the
    # rings without it are exact
    exact = ~pv.augmented
    assert exact.any()
    np.testing.assert_allclose(pv.x[exact], np.tile(expected, (exact.sum(), 1)), atol=1e-8)
    assert np.isfinite(pv.x).all() and (pv.residual >= 0).all()


def test_vertex_normals_point_outwards_on_a_closed_tube(anim):
    n = vertex_normals(anim.rest, anim.faces)
    np.testing.assert_allclose(np.linalg.norm(n, axis=1), 1.0, atol=1e-12)
    c = anim.rest.mean(axis=0)
    assert np.mean(np.einsum("ni,ni->n", n, anim.rest - c) > 0) > 0.5


def test_vertex_normals_of_some_vertices_and_several_poses_are_those_of_all(anim):
    faces, poses = anim.faces, anim.poses
    N = anim.rest.shape[0]
    # the area-weighted sum of the faces' cross products, face by face
    tri = poses[:, faces]  # (P, F, 3, 3)
    fn = np.cross(tri[:, :, 1] - tri[:, :, 0], tri[:, :, 2] - tri[:, :, 0])
    ref = np.zeros_like(poses)
    for k in range(3):
        np.add.at(ref, (slice(None), faces[:, k]), fn)
    ref /= np.linalg.norm(ref, axis=-1, keepdims=True)
    every = vertex_normals(poses, faces)
    np.testing.assert_allclose(every, ref, atol=1e-12)
    some = np.array([0, 3, N // 2, N - 1])
    part = vertex_normals(poses, faces, face_incidence(faces, N)[some])
    assert part.shape == (poses.shape[0], some.size, 3)
    np.testing.assert_array_equal(part, every[:, some])  # the same sums, bit for bit
    np.testing.assert_array_equal(vertex_normals(poses[1], faces), every[1])


def test_flat_chart_round_trip_and_gauge(anim):
    P = anim.poses.shape[0]
    rng = np.random.default_rng(1)
    W = rng.standard_normal((12 * P, 4))
    chart = FlatChart(W)
    W2 = chart.to_W(chart.to_x(W))
    # same flat: same point p up to the span of B, same span of B
    B, B2 = W[:, 1:], W2[:, 1:]
    proj = B2 @ np.linalg.lstsq(B2, B, rcond=None)[0]
    np.testing.assert_allclose(proj, B, atol=1e-9)
    d = W[:, 0] - W2[:, 0]
    np.testing.assert_allclose(B2 @ np.linalg.lstsq(B2, d, rcond=None)[0], d, atol=1e-9)
    M = rng.standard_normal((3, 3)) + 3 * np.eye(3)  # another basis of the same flat
    np.testing.assert_allclose(chart.to_x(np.column_stack([W[:, 0], B @ M])),
                               chart.to_x(W), atol=1e-9)


def test_flat_energy_matches_explicit_residuals_and_problem(anim):
    vb, Y = homogeneous(anim.rest), stacked_positions(anim.poses)
    pv = per_vertex_transforms(anim.rest, anim.poses, one_ring(anim.faces, len(anim.rest)))
    W = pca_flat(pv.x, 3)
    z, e = flat_coordinates(W, vb, Y)
    rec = reconstruct(W, np.column_stack([np.ones(len(z)), z]), vb)
    np.testing.assert_allclose(e, ((rec - Y) ** 2).sum(axis=1), rtol=1e-6, atol=1e-12)
    prob = closest_flat_problem(anim.rest, anim.poses, 3, W)
    assert prob.evaluate(prob.x0) == pytest.approx(e.sum(), rel=1e-8)
    # z is optimal: perturbing it increases the residual
    rec2 = reconstruct(W, np.column_stack([np.ones(len(z)), z + 1e-3]), vb)
    assert ((rec2 - Y) ** 2).sum() > e.sum()


def test_handles_given_coefficients_recovers_ground_truth(anim):
    vb, Y = homogeneous(anim.rest), stacked_positions(anim.poses)
    X = handles_given_coefficients(anim.rig.weights, vb, Y)
    gt = anim.rig.transforms.transpose(1, 0, 2, 3).reshape(4, -1).T
    np.testing.assert_allclose(X, gt, atol=1e-8)


def test_mves_recovers_a_known_simplex():
    rng = np.random.default_rng(0)
    k = 4
    S = rng.standard_normal((k + 1, k)) * 2
    w = rng.dirichlet(np.full(k + 1, 0.5), 800)
    w[: k + 1] = np.eye(k + 1)
    res = enclosing_simplex(w @ S, _ipopt)
    d = np.linalg.norm(res.corners[:, None] - S[None], axis=2)
    assert d.min(axis=1).max() < 1e-5
    assert res.weights.min() > -1e-7
    np.testing.assert_allclose(res.weights.sum(axis=1), 1.0, atol=1e-12)
    assert res.working_set.size < 800  # constraint generation kept it small


def test_robust_mves_discards_outliers_and_shrinks():
    rng = np.random.default_rng(2)
    k = 3
    S = rng.standard_normal((k + 1, k))
    z = rng.dirichlet(np.ones(k + 1), 600) @ S
    z[:6] += 3.0 * rng.standard_normal((6, k))  # a few wild points
    hard = enclosing_simplex(z, _ipopt)
    robust = enclosing_simplex(z, _ipopt, outlier_fraction=0.02)
    assert robust.excluded.size == 12
    assert set(range(6)) <= set(robust.excluded.tolist())
    vol = lambda r: -np.linalg.slogdet(r.A)[1]  # noqa: E731
    assert vol(robust) < vol(hard) - 0.5


def test_mves_problem_rejects_bad_points():
    with pytest.raises(ProblemError, match="NaN"):
        mves_problem(np.array([[0.0, np.nan], [1, 0], [0, 1]]))
    with pytest.raises(ProblemError, match="need at least 3"):
        mves_problem(np.zeros((2, 2)))


def test_simplex_vertices_have_unit_barycentric_coordinates():
    rng = np.random.default_rng(3)
    A, b = rng.standard_normal((3, 3)) + 3 * np.eye(3), rng.standard_normal(3)
    np.testing.assert_allclose(barycentric(A, b, simplex_vertices(A, b)), np.eye(4), atol=1e-12)


def test_project_to_simplex():
    w = project_to_simplex(np.array([[2.0, 0.0, 0.0], [0.3, 0.3, 0.3], [-1, 0.5, 0.7]]))
    np.testing.assert_allclose(w.sum(axis=1), 1.0)
    assert (w >= 0).all()
    np.testing.assert_allclose(w[0], [1, 0, 0])


def test_batched_weights_match_ipopt_on_the_same_qp(anim):
    rng = np.random.default_rng(4)
    P = anim.poses.shape[0]
    X = anim.rig.transforms.transpose(1, 0, 2, 3).reshape(4, -1).T
    X = X + 0.05 * rng.standard_normal(X.shape)  # off the truth: weights become a real QP
    vb, Y = homogeneous(anim.rest), stacked_positions(anim.poses)
    from hsis_nlp.bilinear import vertex_matrices
    w, _, done = solve_weights(vertex_matrices(X, vb), Y)
    assert done.all() and w.min() >= 0
    np.testing.assert_allclose(w.sum(axis=1), 1.0, atol=1e-12)
    prob = weights_problem(anim.rest, anim.poses, X)
    res = solve(prob, "ipopt", {"tol": 1e-10})
    assert res.ok
    assert prob.evaluate(w.ravel()) <= res.objective + 1e-7
    assert prob.constraint_violation(w.ravel()) < 1e-10
    assert P == 4


@pytest.mark.parametrize("k", [1, 2, 5, 9])
def test_initial_simplex_is_regular_and_encloses_every_point(k):
    from hsis_nlp.stages.mves import initial_simplex

    z = np.random.default_rng(k).standard_normal((300, k)) * 3 + 1
    A, b = initial_simplex(z)
    w = barycentric(A, b, z)
    assert w.min() > 0
    np.testing.assert_allclose(w.sum(axis=1), 1.0, atol=1e-12)
    # regular: all edges of the simplex have the same length
    S = simplex_vertices(A, b)
    d = np.linalg.norm(S[:, None] - S[None], axis=2)[np.triu_indices(k + 1, 1)]
    np.testing.assert_allclose(d, d[0], rtol=1e-10)


def test_pushed_facets_move_out_only_where_pairs_are_violated():
    from hsis_nlp.stages.mves import _facets_pushed, _homogeneous, initial_simplex

    rng = np.random.default_rng(3)
    k = 4
    H = k + 1
    z = rng.standard_normal((400, k))
    A, b = initial_simplex(z)
    # facets 0 and 1 moved in (the push's map with c < 0): some points are outside them only
    c_in = np.array([-0.12, -0.1, 0.0, 0.0, 0.0])
    At = (np.eye(H) + np.outer(c_in, np.ones(H))) / (1 + c_in.sum()) @ _homogeneous(A, b)
    A, b = At[:k, :k], At[:k, k]
    pairs = np.zeros((400, H), bool)
    pairs[:150] = True
    w = barycentric(A, b, z)
    violated = (np.where(pairs, w, np.inf) < 0).any(axis=0)
    assert violated.tolist() == [True, True, False, False, False]
    A2, b2 = _facets_pushed(A, b, z, pairs, margin=0.05)
    w2 = barycentric(A2, b2, z)
    assert w2[pairs].min() > 0  # every pair strictly holds: an interior start
    # w' = (w + c) / (1 + 1^T c) with c = 0 on the facets no pair violated: those facets
    # did not move (their points keep w_ih / w'_ih = 1 + 1^T c) ...
    scale = w[:, ~violated] / w2[:, ~violated]
    np.testing.assert_allclose(scale, scale[0, 0], rtol=1e-9)
    C = scale[0, 0] - 1.0
    c = w2 * (1 + C) - w
    np.testing.assert_allclose(c - c[0], 0.0, atol=1e-9)  # one shift per facet (the formula)
    assert np.all(c[0, ~violated] == pytest.approx(0.0, abs=1e-12)) and np.all(c[0, violated] > 0)
    # ... the old simplex lies inside the new one, whose volume grew by (1 + 1^T c)^k
    assert barycentric(A2, b2, simplex_vertices(A, b)).min() > -1e-12
    grow = np.linalg.slogdet(A)[1] - np.linalg.slogdet(A2)[1]
    assert grow == pytest.approx(k * np.log1p(C), rel=1e-9)
    # nothing to push: the same simplex
    A3, b3 = _facets_pushed(A2, b2, z, pairs)
    assert A3 is A2 and b3 is b2


def test_mves_hess_lag_matches_the_dense_formula_and_finite_differences():
    import casadi as ca

    from hsis_nlp.stages.mves import MvesHessLag

    H = 4
    A = np.random.default_rng(1).standard_normal((H, H)) + 3 * np.eye(H)
    hl = MvesHessLag(H, 3)
    T = np.asarray(ca.DM(hl(A.ravel(order="F"), ca.DM(0, 1), 2.5, np.zeros(3))))
    assert np.allclose(T, np.triu(T))  # upper triangle only
    full = T + np.triu(T, 1).T
    # Hessian of 2.5 * (-log|det A|) by central differences of its gradient -A^{-T}
    x = A.ravel(order="F")

    def grad(v):
        return -2.5 * np.linalg.inv(v.reshape(H, H, order="F")).T.ravel(order="F")

    e = 1e-6
    fd = np.column_stack([(grad(x + e * u) - grad(x - e * u)) / (2 * e) for u in np.eye(H * H)])
    np.testing.assert_allclose(full, fd, atol=1e-6)


def test_mves_problem_with_a_facet_subset_has_only_those_constraints():
    rng = np.random.default_rng(4)
    z = rng.standard_normal((30, 2))
    mask = np.zeros((30, 3), bool)
    mask[::2, 0] = True
    mask[1::3, 2] = True
    prob = mves_problem(z, facets=mask)
    assert prob.m == int(mask.sum()) + 3  # the pairs plus the H sum-to-one rows
    with pytest.raises(ProblemError, match=r"facets must be \(30, 3\)"):
        mves_problem(z, facets=mask[:, :2])


def test_mves_point_pairs_and_whole_points_both_enclose_everything():
    rng = np.random.default_rng(5)
    k = 3
    S = rng.standard_normal((k + 1, k))
    z = rng.dirichlet(np.full(k + 1, 0.7), 1500) @ S
    a = enclosing_simplex(z, _ipopt, whole_points=True)
    b = enclosing_simplex(z, _ipopt, whole_points=False)
    for r in (a, b):
        assert r.complete
        assert r.weights.min() > -1e-7
    vol = lambda r: -np.linalg.slogdet(r.A)[1]  # noqa: E731
    assert abs(vol(a) - vol(b)) < 1e-3


def test_mves_reports_the_working_set_it_solved_when_the_rounds_run_out():
    import re

    rng = np.random.default_rng(6)
    z = rng.standard_normal((2000, 4))
    said = []
    for whole in (True, False):
        res = enclosing_simplex(z, _ipopt, max_rounds=1, whole_points=whole,
                                progress=said.append)
        assert not res.complete and len(res.results) == 1
        points, pairs = map(int, re.search(r"(\d+) points, (\d+) constraints",
                                           said[-2]).groups())
        # the round's points and pairs, not the ones added after it for a round not run
        assert (res.working_set.size, res.constraints) == (points, pairs)
        if whole:
            assert pairs == 5 * points


def test_mves_time_limit_still_encloses_every_point():
    rng = np.random.default_rng(6)
    z = rng.standard_normal((2000, 4))
    res = enclosing_simplex(z, _ipopt, max_time=0.0)
    assert not res.complete
    assert "time limit" in res.message and "enlarged" in res.message
    assert len(res.results) == 1
    assert res.weights.min() >= 0.0
    np.testing.assert_allclose(res.weights.sum(axis=1), 1.0, atol=1e-12)


def test_flat_numeric_objective_is_the_symbolic_one(anim):
    W0 = pca_flat(per_vertex_transforms(anim.rest, anim.poses, one_ring(anim.faces, len(anim.rest)),
                                        faces=anim.faces).x, 4)
    prob = closest_flat_problem(anim.rest, anim.poses, 4, W0)
    rng = np.random.default_rng(1)
    for x in (prob.x0, prob.x0 + 0.05 * rng.standard_normal(prob.n)):
        assert prob.numeric_f is not None
        assert prob.evaluate(x) == pytest.approx(prob.evaluate_symbolic(x), rel=1e-9)
    assert prob.constraint_violation(prob.x0) == 0.0


def test_flat_numeric_objective_keeps_the_last_two_points_only(anim):
    W0 = pca_flat(per_vertex_transforms(anim.rest, anim.poses, one_ring(anim.faces, len(anim.rest)),
                                        faces=anim.faces).x, 4)
    prob = closest_flat_problem(anim.rest, anim.poses, 4, W0)
    calls = []
    f = prob.numeric_f
    prob.numeric_f = lambda x: calls.append(1) or f(x)
    x1 = prob.x0 + 0.01
    e0, e1 = prob.evaluate(prob.x0), prob.evaluate(x1)
    assert (prob.evaluate(prob.x0), prob.evaluate(x1)) == (e0, e1) and len(calls) == 2
    x2 = prob.x0 - 0.01
    e2 = prob.evaluate(x2)
    assert e2 != e0 and len(calls) == 3
    assert prob.evaluate(prob.x0) == e0 and len(calls) == 4  # x0 was the oldest of three
    # another objective is evaluated again, not read from what the first one gave
    prob.numeric_f = lambda x: 2.0 * f(x)
    assert prob.evaluate(prob.x0) == pytest.approx(2.0 * e0, rel=1e-15)


def test_flat_symbolic_objective_is_built_only_when_asked(anim):
    W0 = pca_flat(per_vertex_transforms(anim.rest, anim.poses, one_ring(anim.faces, len(anim.rest)),
                                        faces=anim.faces).x, 4)
    prob = closest_flat_problem(anim.rest, anim.poses, 4, W0)
    res = solve(prob, "alternating", {"max_iter": 5})
    assert "_f_builder" in prob.__dict__  # the alternating back-end never needed it
    assert res.objective == prob.evaluate(res.x)
    f = prob.nlp()["f"]  # first use builds it, once
    assert "_f_builder" not in prob.__dict__ and prob.f is f
    assert prob.evaluate_symbolic(res.x) == pytest.approx(res.objective, rel=1e-9)
    with pytest.raises(AttributeError, match="no attribute 'nonsense'"):
        prob.nonsense


def test_flat_kernels_do_not_depend_on_the_gauge(anim):
    # the same flat in a badly conditioned basis: B -> B T, p -> p + B c
    from hsis_nlp.bilinear import flat_energy, orthonormal_gauge

    vb, Y = homogeneous(anim.rest), stacked_positions(anim.poses)
    W = pca_flat(per_vertex_transforms(anim.rest, anim.poses, one_ring(anim.faces, len(anim.rest)),
                                       faces=anim.faces).x, 4)
    rng = np.random.default_rng(2)
    U, _ = np.linalg.qr(rng.standard_normal((3, 3)))
    T = U @ np.diag([1.0, 1e-3, 1e3]) @ U.T  # condition number 1e6
    Wb = np.column_stack([W[:, 0] + W[:, 1:] @ rng.standard_normal(3), W[:, 1:] @ T])
    assert flat_energy(Wb, vb, Y) == pytest.approx(flat_energy(W, vb, Y), rel=1e-9)
    z, _ = flat_coordinates(Wb, vb, Y)
    rec = reconstruct(Wb, np.column_stack([np.ones(len(z)), z]), vb)
    z0, _ = flat_coordinates(W, vb, Y)
    rec0 = reconstruct(W, np.column_stack([np.ones(len(z0)), z0]), vb)
    np.testing.assert_allclose(rec, rec0, atol=1e-8 * np.abs(rec0).max())
    Wq, R, c = orthonormal_gauge(Wb)
    np.testing.assert_allclose(Wq[:, 1:].T @ Wq[:, 1:], np.eye(3), atol=1e-12)
    np.testing.assert_allclose(Wq[:, 1:].T @ Wq[:, 0], 0.0, atol=1e-12)


def test_weights_from_gram_terms_match_the_per_vertex_matrices(monkeypatch):
    from hsis_nlp import bilinear
    from hsis_nlp.bilinear import lbs_grams, reconstruct, vertex_matrices
    from hsis_nlp.stages.weights import lbs_energy, solve_weights, solve_weights_lbs

    rng = np.random.default_rng(7)
    N, P, H = 300, 5, 6
    vb = np.column_stack([rng.standard_normal((N, 3)), np.ones(N)])
    X = rng.standard_normal((12 * P, H))
    Y = rng.standard_normal((N, 3 * P))
    G = vertex_matrices(X, vb)
    Q, q, yy = lbs_grams(X, vb, Y)
    np.testing.assert_allclose(Q, np.einsum("nrh,nrk->nhk", G, G), rtol=1e-10, atol=1e-10)
    np.testing.assert_allclose(q, np.einsum("nrh,nr->nh", G, Y), rtol=1e-10, atol=1e-10)
    np.testing.assert_allclose(yy, (Y ** 2).sum(axis=1), rtol=1e-12)
    w_ref, _, conv_ref = solve_weights(G, Y)
    # small blocks: several of them, and the same weights and energy as all at once
    monkeypatch.setattr(bilinear, "BLOCK_BYTES", 8 * 4 * H * H * 64)
    w, sweeps, conv, E = solve_weights_lbs(X, vb, Y)
    assert conv.all() and conv_ref.all() and sweeps >= 1
    np.testing.assert_allclose(w, w_ref, atol=1e-9)
    E_ref = float(((np.einsum("nrh,nh->nr", G, w_ref) - Y) ** 2).sum())
    assert E == pytest.approx(E_ref, rel=1e-9)
    assert lbs_energy(X, w, vb, Y) == pytest.approx(E_ref, rel=1e-9)
    # reconstruct by blocks of 7 vertices: the per-vertex products
    monkeypatch.setattr(bilinear, "BLOCK_BYTES", 8 * 4 * H * 7)
    assert len(bilinear.vertex_blocks(len(vb), 8 * 4 * H)) > 1
    np.testing.assert_allclose(reconstruct(X, w, vb), (G @ w[..., None])[..., 0], rtol=1e-12,
                               atol=1e-13)


def test_per_vertex_transforms_by_blocks_are_the_same_arithmetic(monkeypatch):
    from hsis_nlp import bilinear

    anim = make_animation(n_handles=4, n_poses=5, shape="creature", resolution=12, seed=3,
                          noise=1e-3)
    adj = one_ring(anim.faces, anim.rest.shape[0])
    whole = per_vertex_transforms(anim.rest, anim.poses, adj, faces=anim.faces)
    assert whole.augmented.any()  # the normal points (and their pose blocks) are exercised
    monkeypatch.setattr(bilinear, "BLOCK_BYTES", 1)  # one vertex / one pose per block
    blocks = per_vertex_transforms(anim.rest, anim.poses, adj, faces=anim.faces)
    np.testing.assert_array_equal(blocks.x, whole.x)
    np.testing.assert_array_equal(blocks.residual, whole.residual)


def test_per_vertex_blocks_side_by_side_give_the_same_values(monkeypatch):
    from hsis_nlp import bilinear, threads
    from hsis_nlp.threads import limited_threads

    anim = make_animation(n_handles=4, n_poses=5, shape="creature", resolution=12, seed=3,
                          noise=1e-3)
    adj = one_ring(anim.faces, anim.rest.shape[0])
    whole = per_vertex_transforms(anim.rest, anim.poses, adj, faces=anim.faces)
    calls = []
    real = threads.side_by_side

    def spy(fn, jobs, n):
        calls.append((fn.__name__, len(jobs), n))
        return real(fn, jobs, n)

    P = anim.poses.shape[0]
    monkeypatch.setattr(bilinear, "BLOCK_BYTES", 8 * 4 * 12 * P * 64)  # 64 vertices a block
    monkeypatch.setattr(threads, "side_by_side", spy)
    monkeypatch.setattr(threads, "pool_threads", lambda jobs: min(jobs, 2))
    with limited_threads(1):
        parallel = per_vertex_transforms(anim.rest, anim.poses, adj, faces=anim.faces)
    np.testing.assert_array_equal(parallel.x, whole.x)
    np.testing.assert_array_equal(parallel.residual, whole.residual)
    solves = [c for c in calls if c[0] == "solve_block"]
    N = anim.rest.shape[0]
    assert solves == [("solve_block", -(-N // 32), 2)]  # blocks of half the size, 2 threads
    # one pose's normals are more than half a block: one pose a block, on one thread
    assert ("normals_block", P, 1) in calls


def test_batched_cholesky_solve_matches_lapack():
    from hsis_nlp.stages.weights import _batched_cholesky_solve

    rng = np.random.default_rng(3)
    for k in (1, 2, 5, 11):
        A = rng.standard_normal((50, k, k))
        A = A @ np.swapaxes(A, 1, 2) + 0.1 * np.eye(k)
        B = rng.standard_normal((50, k, 3))
        ref = np.linalg.solve(A, B)
        got = _batched_cholesky_solve(np.moveaxis(A, 0, -1).copy(), np.moveaxis(B, 0, -1).copy())
        np.testing.assert_allclose(np.moveaxis(got, -1, 0), ref, rtol=1e-9, atol=1e-9)


def test_weight_qp_is_the_best_of_every_face_on_small_supports():
    """The active-set solution equals brute force over all faces of the simplex (k <= 4)."""
    import itertools

    from hsis_nlp.stages.weights import solve_weights_gram

    rng = np.random.default_rng(4)
    N, k = 300, 4
    G = rng.standard_normal((N, 6, k))
    y = rng.standard_normal((N, 6)) * 2.0
    Q = np.einsum("nrh,nrk->nhk", G, G)
    q = np.einsum("nrh,nr->nh", G, y)
    w, _, done = solve_weights_gram(Q, q)
    assert done.all()
    assert (w >= 0).all() and np.allclose(w.sum(axis=1), 1.0)
    best = np.full(N, np.inf)
    for r in range(1, k + 1):
        for F in itertools.combinations(range(k), r):
            F = list(F)
            QF = Q[:, F][:, :, F]
            # KKT of the face: [[2 Q_F, 1], [1^T, 0]] [w; nu] = [2 q_F; 1]
            Kkt = np.zeros((N, r + 1, r + 1))
            Kkt[:, :r, :r] = 2 * QF
            Kkt[:, :r, r] = Kkt[:, r, :r] = 1.0
            rhs = np.concatenate([2 * q[:, F], np.ones((N, 1))], axis=1)
            sol = np.linalg.solve(Kkt, rhs[..., None])[..., 0][:, :r]
            feas = (sol >= -1e-12).all(axis=1)
            val = np.einsum("nh,nhk,nk->n", sol, QF, sol) - 2 * np.einsum("nh,nh->n", q[:, F], sol)
            best = np.where(feas, np.minimum(best, val), best)
    got = np.einsum("nh,nhk,nk->n", w, Q, w) - 2 * np.einsum("nh,nh->n", q, w)
    np.testing.assert_allclose(got, best, rtol=1e-9, atol=1e-9)


def test_mves_numeric_objective_and_constraints_match_casadis_and_g_is_built_only_on_use():
    rng = np.random.default_rng(8)
    z = rng.standard_normal((60, 4))
    for facets in (None, (rng.random((60, 5)) < 0.5) | (np.arange(60) < 5)[:, None]):
        prob = mves_problem(z, facets=facets)
        assert "_g_builder" in prob.__dict__  # not built by the builder itself
        m = prob.m
        # the barrier back-end runs on numeric_f / numeric_g: still no expression after it
        r = solve(prob, "barrier", {"max_iter": 5})
        assert np.isfinite(r.objective) and "_g_builder" in prob.__dict__
        for x in (prob.x0, r.x, prob.x0 + 0.1 * rng.standard_normal(prob.n)):
            f_sym, g_sym = prob._fg(x, prob.p_value)  # builds g now
            assert prob.evaluate(x) == pytest.approx(float(f_sym), rel=1e-13)
            np.testing.assert_allclose(prob.constraints(x), np.asarray(g_sym).ravel(),
                                       rtol=1e-13, atol=1e-13)
        assert "_g_builder" not in prob.__dict__ and prob.m == m == prob.g.numel()
    # a singular simplex: the numeric objective is +inf, as the CasADi callback's
    assert mves_problem(z).evaluate(np.zeros(25)) == np.inf


def test_mves_grows_again_after_a_strict_round_that_leaves_points_outside():
    # the first strict round is spoilt (its simplex shrunk about the centroid, so points
    # fall outside): the rounds after it must be loose again, then end with a strict one
    from dataclasses import replace

    from hsis_nlp.stages.mves import _homogeneous

    rng = np.random.default_rng(7)
    k = 3
    z = rng.dirichlet(np.full(k + 1, 0.7), 800) @ rng.standard_normal((k + 1, k))
    flags, spoilt = [], []

    def solve_(prob, x0, loose, lam_g0=None):
        flags.append(loose)
        r = _ipopt(prob, x0)
        if not loose and not spoilt:
            spoilt.append(len(flags))
            A, b = prob.structure.simplex(r.x)
            s = 1.05
            r = replace(r, x=_homogeneous(s * A, s * b + (1 - s) / (k + 1)).ravel(order="F"))
        return r

    res = enclosing_simplex(z, solve_)
    assert spoilt and len(flags) > spoilt[0]
    assert flags[spoilt[0]] is True  # the round after the spoilt strict one grows again
    assert flags[-1] is False and res.complete
    assert res.weights.min() > -1e-7


def test_mves_round_limit_after_a_growing_round_with_no_point_outside_says_so():
    # the last allowed round grows the set and leaves no point outside: the strict round
    # never runs, and the message must not claim points were outside
    rng = np.random.default_rng(7)
    k = 3
    z = rng.dirichlet(np.full(k + 1, 0.7), 800) @ rng.standard_normal((k + 1, k))
    seen = 0
    for m in range(1, 8):
        flags = []

        def solve_(prob, x0, loose, lam_g0=None):
            flags.append(loose)
            return _ipopt(prob, x0)

        res = enclosing_simplex(z, solve_, max_rounds=m)
        assert res.weights.min() > -1e-7
        if not res.complete and len(flags) == m and flags[-1]:
            assert "with 0 points outside" not in res.message
            if "points outside" not in res.message:
                seen += 1
                assert "every point inside" in res.message and "did not run" in res.message
    assert seen >= 1
