"""Rigid handles: the weighted Procrustes step (SSDR) and its CasADi NLP."""

import numpy as np
import pytest

from hsis_nlp.backends import solve
from hsis_nlp.errors import ProblemError
from hsis_nlp.stages.per_vertex import homogeneous, stacked_positions
from hsis_nlp.stages.rigid_handles import (
    nearest_rotations, region_rigid_fit, rigid_handles, rigid_handles_problem, rigidity_violation)
from hsis_nlp.synthetic import _rotation as _rodrigues
from hsis_nlp.synthetic import make_animation


def _rotation(axis, angle):
    axis = np.asarray(axis, float)
    return _rodrigues(axis / np.linalg.norm(axis, axis=-1, keepdims=True), np.asarray(angle))


@pytest.fixture(scope="module")
def rigid_anim():
    return make_animation(n_handles=3, n_poses=2, shape="tube", resolution=6, affine=False,
                          noise=0.01, seed=1)


def test_nearest_rotations_are_proper_and_optimal():
    rng = np.random.default_rng(0)
    C = rng.normal(size=(50, 3, 3))
    R = nearest_rotations(C)
    np.testing.assert_allclose(np.swapaxes(R, 1, 2) @ R, np.broadcast_to(np.eye(3), R.shape),
                               atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-12)
    best = np.einsum("nij,nji->n", R, C)
    for _ in range(20):
        Z = _rotation(rng.normal(size=(50, 3)), rng.uniform(0, np.pi, 50))
        assert (np.einsum("nij,nji->n", Z, C) <= best + 1e-12).all()


def _svd_rotations(C):
    """The SVD form of the Procrustes rotation: ``V diag(1, 1, det(V U^T)) U^T``."""
    U, _, Vt = np.linalg.svd(C)
    V = np.swapaxes(Vt, -1, -2).copy()
    Ut = np.swapaxes(U, -1, -2)
    d = np.sign(np.linalg.det(V @ Ut))
    V[..., :, 2] *= np.where(d == 0, 1.0, d)[..., None]
    return V @ Ut


def test_compiled_rotations_equal_the_svd_form_also_for_degenerate_inputs():
    """Horn's quaternion form (nearest_rotations) gives the SVD form's optimum."""
    rng = np.random.default_rng(3)
    C = rng.normal(size=(400, 3, 3))
    C[:40, :, 2] = 0.0  # rank 2
    C[40:80] = np.einsum("na,nb->nab", rng.normal(size=(40, 3)), rng.normal(size=(40, 3)))
    C[80:90] = 0.0
    C[90:100] = -np.eye(3)  # a half turn is optimal, about any axis
    C[100:140] = 5.0 * _svd_rotations(C[100:140]) + 1e-9 * rng.normal(size=(40, 3, 3))
    R, Rsvd = nearest_rotations(C), _svd_rotations(C)
    np.testing.assert_allclose(np.swapaxes(R, 1, 2) @ R, np.broadcast_to(np.eye(3), R.shape),
                               atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-12)
    tr = lambda Z: np.einsum("nij,nji->n", Z, C)
    assert (tr(R) >= tr(Rsvd) - 1e-12 * (1 + np.abs(C).sum(axis=(1, 2)))).all()
    # where the optimum is unique (full rank, distinct singular values) it is the same matrix
    np.testing.assert_allclose(R[140:], Rsvd[140:], atol=1e-10)
    assert nearest_rotations(C[:7].reshape(7, 1, 3, 3)).shape == (7, 1, 3, 3)


def test_region_fit_recovers_rigid_regions_exactly():
    rng = np.random.default_rng(1)
    N, P, H = 60, 3, 3
    rest = rng.normal(size=(N, 3))
    labels = np.arange(N) % H
    T = np.zeros((P, H, 3, 4))
    for p in range(P):
        for h in range(H):
            T[p, h, :, :3] = _rotation(rng.normal(size=3), rng.uniform(0, 3))
            T[p, h, :, 3] = rng.normal(size=3)
    poses = np.einsum("pnrc,nc->pnr", T[:, labels], homogeneous(rest))
    X = region_rigid_fit(homogeneous(rest), stacked_positions(poses), labels, H)
    np.testing.assert_allclose(X.T.reshape(H, P, 3, 4), T.transpose(1, 0, 2, 3), atol=1e-10)


def test_sweeps_never_increase_the_error_and_keep_rotations(rigid_anim):
    a = rigid_anim
    vb, Y, W = homogeneous(a.rest), stacked_positions(a.poses), a.rig.weights
    X = region_rigid_fit(vb, Y, np.argmax(W, axis=1), W.shape[1])
    E = [float(((np.einsum("nc,rch,nh->nr", vb, X.reshape(-1, 4, 3), W) - Y) ** 2).sum())]
    for _ in range(30):
        X, e = rigid_handles(vb, Y, W, X)
        E.append(e)
    assert (np.diff(E) <= 1e-12 * E[0]).all()
    assert E[-1] < E[0]
    orth, min_det = rigidity_violation(X)
    assert orth < 1e-12 and min_det > 0.999


@pytest.mark.parametrize("solver,opts", [("ipopt", {"tol": 1e-12}),
                                         ("nlopt:LD_SLSQP", {"ftol_rel": 1e-15,
                                                             "xtol_rel": 1e-12})])
def test_nlp_agrees_with_the_closed_form(rigid_anim, solver, opts):
    a = rigid_anim
    vb, Y, W = homogeneous(a.rest), stacked_positions(a.poses), a.rig.weights
    X0 = region_rigid_fit(vb, Y, np.argmax(W, axis=1), W.shape[1])
    X = X0
    for _ in range(300):
        X, E = rigid_handles(vb, Y, W, X)
    prob = rigid_handles_problem(a.rest, a.poses, W, X0)
    assert prob.evaluate(X.T.reshape(-1)) == pytest.approx(E, rel=1e-10)
    res = solve(prob, solver, opts)
    assert res.ok
    assert res.constraint_violation < 1e-8
    assert res.objective == pytest.approx(E, rel=1e-6)
    m = prob.stage_metrics(res.x)
    assert m["orthogonality"] < 1e-6 and m["min_det"] > 0.99


def test_nlp_refuses_wrong_shapes(rigid_anim):
    a = rigid_anim
    W = a.rig.weights
    with pytest.raises(ProblemError, match="handles must be"):
        rigid_handles_problem(a.rest, a.poses, W, np.zeros((5, 3)))
    with pytest.raises(ProblemError, match="weights must be"):
        rigid_handles_problem(a.rest, a.poses, W[:5], np.zeros((24, 3)))


def _direct_error(vb, Y, W, X):
    G = vb @ X.reshape(-1, 4, X.shape[1]).transpose(1, 0, 2).reshape(4, -1)
    rec = np.einsum("nrh,nh->nr", G.reshape(len(vb), -1, X.shape[1]), W)
    return float(((rec - Y) ** 2).sum())


def test_moment_form_equals_a_pass_over_the_vertices(rigid_anim):
    """Each handle step is the weighted Procrustes optimum given the others (written out
    per vertex here), and the returned energy is the reconstruction's."""
    a = rigid_anim
    vb, Y = homogeneous(a.rest), stacked_positions(a.poses)
    rng = np.random.default_rng(5)
    W = a.rig.weights * rng.uniform(0.5, 1.5, a.rig.weights.shape)
    W /= W.sum(axis=1, keepdims=True)
    N, H = W.shape
    P = Y.shape[1] // 3
    X0 = region_rigid_fit(vb, Y, np.argmax(W, axis=1), H)
    X, E = rigid_handles(vb, Y, W, X0, sweeps=2)
    assert E == pytest.approx(_direct_error(vb, Y, W, X), rel=1e-9)
    ref = X0.copy()
    for _ in range(2):
        for h in range(H):
            others = [k for k in range(H) if k != h]
            T = ref.T.reshape(H, P, 3, 4)
            rec = np.einsum("kprc,nc,nk->npr", T[others], vb, W[:, others]).reshape(N, -1)
            r = (Y - rec).reshape(N, P, 3)
            w = W[:, h]
            for p in range(P):
                vc = (w ** 2) @ vb[:, :3] / (w ** 2).sum()
                dc = w @ r[:, p] / (w ** 2).sum()
                C = np.einsum("n,nc,nd->cd", w, vb[:, :3] - vc, r[:, p] - w[:, None] * dc)
                Rp = nearest_rotations(C)
                T[h, p, :, :3] = Rp
                T[h, p, :, 3] = dc - Rp @ vc
            ref = T.reshape(H, -1).T.copy()
    np.testing.assert_allclose(X, ref, atol=1e-10)


def test_the_procrustes_kernel_refuses_shapes_it_would_misread():
    from hsis_nlp.stages.rigid_handles import _procrustes_sweeps

    H, P = 3, 2
    S4 = np.zeros((4, H, 4, H))
    S4[3, :, 3, :] = np.eye(H)
    A3, G3 = np.zeros((4, H, 3 * P)), np.zeros((3 * P, 4, H))
    _procrustes_sweeps(S4, A3, G3, np.arange(H), 1)  # the shapes it takes
    with pytest.raises(ValueError, match="order holds handles outside 0..2"):
        _procrustes_sweeps(S4, A3, G3, np.array([0, 3]), 1)
    with pytest.raises(ValueError, match="expected S4"):
        _procrustes_sweeps(S4[:, :2, :, :2], A3, G3, np.arange(H), 1)
    with pytest.raises(ValueError, match="expected S4"):
        _procrustes_sweeps(S4, A3[..., :3], G3, np.arange(H), 1)
    with pytest.raises(ValueError, match=r"G3: expected shape \(3P, 4, H\)"):
        _procrustes_sweeps(S4, A3, np.zeros((3 * P, 3, H)), np.arange(H), 1)
    with pytest.raises(ValueError, match=r"expected C of shape \(..., 3, 3\)"):
        nearest_rotations(np.eye(9).reshape(9, 9))  # 81 numbers: 9 matrices by size alone


def test_handles_in_any_memory_order_give_the_same_sweep(rigid_anim):
    # the C kernel writes into G3, a view of the copy of the handles: a Fortran-ordered
    # copy was no C-contiguous view (a TypeError; numba had taken any strides)
    a = rigid_anim
    vb, Y, W = homogeneous(a.rest), stacked_positions(a.poses), a.rig.weights
    X = region_rigid_fit(vb, Y, np.argmax(W, axis=1), W.shape[1])
    Xc, ec = rigid_handles(vb, Y, W, np.ascontiguousarray(X))
    Xf, ef = rigid_handles(vb, Y, W, np.asfortranarray(X))
    np.testing.assert_array_equal(Xf, Xc)
    assert ef == ec
