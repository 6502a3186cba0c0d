"""K-sparse / rigid rigs from the dense one: the alternation, skin() and the command line."""

import json

import numpy as np
import pytest

from hsis_nlp import evaluate
from hsis_nlp.errors import HsisError
from hsis_nlp.pipeline import skin
from hsis_nlp.stages.per_vertex import homogeneous, stacked_positions
from hsis_nlp.stages.rigid_handles import rigidity_violation
from hsis_nlp.stages.shippable import shippable_rig
from hsis_nlp.synthetic import make_animation


@pytest.fixture(scope="module")
def anim():
    return make_animation(n_handles=6, n_poses=4, shape="creature", resolution=6, affine=False,
                          noise=0.002, seed=2)


@pytest.fixture(scope="module")
def dense(anim):
    return skin(anim, handles=6)


def _normalised(anim):
    c = anim.rest.mean(axis=0)
    s = np.linalg.norm(anim.rest.max(axis=0) - anim.rest.min(axis=0)) / 2
    return homogeneous((anim.rest - c) / s), stacked_positions((anim.poses - c) / s)


@pytest.mark.parametrize("rigid", [False, True])
def test_alternation_is_monotone_sparse_and_rigid(anim, rigid):
    vb, Y = _normalised(anim)
    rng = np.random.default_rng(0)
    H = 6
    w = rng.dirichlet(np.ones(H), size=vb.shape[0])
    X = np.tile(np.eye(3, 4).reshape(-1), 4)[:, None].repeat(H, axis=1)
    X = X + 0.01 * rng.normal(size=X.shape)
    res = shippable_rig(vb, Y, X, w, 2, rigid=rigid, tol=0.0, max_iter=8)
    h = np.array(res.history)
    assert (np.diff(h) <= 1e-12 * h[0]).all()
    assert h[-1] < h[0]
    assert ((res.weights > 0).sum(axis=1) <= 2).all()
    assert (res.weights >= 0).all()
    np.testing.assert_allclose(res.weights.sum(axis=1), 1.0, atol=1e-12)
    if rigid:
        orth, min_det = rigidity_violation(res.handles)
        assert orth < 1e-10 and min_det > 0


def test_skin_k4_rigid_rig(anim, dense):
    rig, report = skin(anim, handles=6, max_influences=2,
                       rigid=True)
    assert rig.metadata["influences"] <= 2 and rig.metadata["handle_kind"] == "rigid"
    assert report["options"]["max_influences"] == 2 and report["options"]["rigid"] is True
    st = report["stages"]["shippable"]
    assert st["handles"] == "rigid" and st["max_influences"] == 2
    assert (np.diff(st["e_rms_history"]) <= 1e-9).all()
    A = rig.transforms[..., :3]
    np.testing.assert_allclose(np.swapaxes(A, -1, -2) @ A, np.broadcast_to(np.eye(3), A.shape),
                               atol=1e-9)
    assert (np.linalg.det(A) > 0).all()
    assert ((rig.weights > 0).sum(axis=1) <= 2).all()
    # its dense start used the rigid rig's shorter flat (pipeline.RIGID_FLAT_DEFAULTS)
    from hsis_nlp.pipeline import RIGID_FLAT_DEFAULTS
    fo = report["stages"]["closest_flat"]["solver_options"]
    assert fo["warmup_iter"] == RIGID_FLAT_DEFAULTS["alternating"]["warmup_iter"]
    e = evaluate(anim.rest, anim.poses, rig)["e_rms"]
    assert e == pytest.approx(report["e_rms"])
    # a rigid ground truth with 2 influences is far better than cutting the dense rig
    cut = dense[0].weights.copy()
    small = np.argsort(-cut, axis=1)[:, 2:]
    np.put_along_axis(cut, small, 0.0, axis=1)
    cut /= cut.sum(axis=1, keepdims=True)
    from hsis_nlp.rig import Rig
    e_cut = evaluate(anim.rest, anim.poses, Rig(cut, dense[0].transforms))["e_rms"]
    assert e < 0.5 * e_cut


def test_skin_refuses_bad_max_influences(anim):
    for bad in (0, -1, 2.5, True):
        with pytest.raises(HsisError, match="max_influences"):
            skin(anim, handles=6, max_influences=bad)


def test_cli_skin_writes_a_k_sparse_rigid_rig(tmp_path, anim):
    from hsis_nlp.cli import main
    from hsis_nlp.rig import load_rig
    from hsis_nlp.synthetic import write_animation

    paths = write_animation(tmp_path / "anim", anim)
    out = tmp_path / "out"
    rc = main(["skin", str(paths.rest), str(paths.poses[0].parent), "-H", "6", "-o", str(out),
               "--max-influences", "2", "--rigid", "-q"])
    assert rc in (0, None)
    rig = load_rig(out / "rig.npz")
    assert ((rig.weights > 0).sum(axis=1) <= 2).all()
    rep = json.loads((out / "report.json").read_text())
    assert rep["options"]["rigid"] is True and rep["stages"]["shippable"]["max_influences"] == 2


def test_warm_up_on_a_vertex_subset_then_every_vertex(anim, monkeypatch):
    import hsis_nlp.stages.shippable as sh

    vb, Y = _normalised(anim)
    rng = np.random.default_rng(1)
    w = rng.dirichlet(np.ones(6), size=vb.shape[0])
    X = np.tile(np.eye(3, 4).reshape(-1), 4)[:, None].repeat(6, axis=1)
    monkeypatch.setattr(sh, "MIN_WARMUP_VERTICES", 10)
    plain = shippable_rig(vb, Y, X, w, 2, rigid=True, tol=0.0, max_iter=3)
    warm = shippable_rig(vb, Y, X, w, 2, rigid=True, tol=0.0, max_iter=3, warmup_iter=5)
    h = np.array(warm.history)
    assert len(h) == 4 and (np.diff(h) <= 1e-12 * h[0]).all()
    assert not np.allclose(warm.handles, plain.handles)
    assert ((warm.weights > 0).sum(axis=1) <= 2).all()
    monkeypatch.setattr(sh, "MIN_WARMUP_VERTICES", 10 ** 9)  # too few vertices: no warm-up
    skipped = shippable_rig(vb, Y, X, w, 2, rigid=True, tol=0.0, max_iter=3, warmup_iter=5)
    np.testing.assert_allclose(skipped.handles, plain.handles)


def test_extrapolated_rigid_handles_stay_rotations_and_affine_ones_are_linear():
    from hsis_nlp.stages.shippable import _extrapolated
    from hsis_nlp.synthetic import _rotation

    rng = np.random.default_rng(7)
    P, H = 3, 4
    T = np.zeros((P, H, 3, 4))
    axes = rng.normal(size=(P, H, 3))
    T[..., :3] = _rotation(axes / np.linalg.norm(axes, axis=-1, keepdims=True),
                           rng.uniform(0, 2, (P, H)))
    T[..., 3] = rng.normal(size=(P, H, 3))
    X = T.transpose(0, 2, 3, 1).reshape(-1, H)  # X[12p + 4r + c, h]
    Xn = X + 0.05 * rng.normal(size=X.shape)
    np.testing.assert_allclose(_extrapolated(X, Xn, 3.0, False), X + 3.0 * (Xn - X))
    Xe = _extrapolated(X, Xn, 3.0, True)
    orth, min_det = rigidity_violation(Xe)
    assert orth < 1e-12 and min_det > 0.999
    # translations are extrapolated as they are; a rotation already rigid stays itself
    Te = Xe.reshape(P, 3, 4, H)
    np.testing.assert_allclose(Te[:, :, 3], (X + 3.0 * (Xn - X)).reshape(P, 3, 4, H)[:, :, 3])
    np.testing.assert_allclose(_extrapolated(X, X, 5.0, True), X, atol=1e-12)


def test_rigid_flat_defaults_yield_to_the_users_and_leave_other_rigs_alone():
    from hsis_nlp.pipeline import FLAT_DEFAULTS, RIGID_FLAT_DEFAULTS, flat_options, skin_options

    short = RIGID_FLAT_DEFAULTS["alternating"]["warmup_iter"]
    dense = FLAT_DEFAULTS["alternating"]["warmup_iter"]
    assert short != dense
    assert flat_options(skin_options(rigid=True, max_influences=4))["warmup_iter"] == short
    assert flat_options(skin_options(max_influences=4))["warmup_iter"] == dense
    assert flat_options(skin_options(rigid=True))["warmup_iter"] == dense
    given = skin_options(rigid=True, max_influences=4, flat_options={"warmup_iter": 7})
    assert flat_options(given)["warmup_iter"] == 7
