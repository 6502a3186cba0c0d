"""E_RMS, max distance, KG distortion, compression ratio and evaluate()."""

import json
import math

import numpy as np
import pytest

from hsis_nlp.errors import MeshError, RigError
from hsis_nlp.metrics import (
    compression_ratio,
    e_rms,
    evaluate,
    kg_distortion,
    max_distance,
    normalise,
    per_pose_e_rms,
)
from hsis_nlp.rig import Rig


@pytest.fixture
def anim():
    """rest (N, 3), gt (P, N, 3), rec (P, N, 3) with a small random error."""
    rng = np.random.default_rng(0)
    rest = rng.normal(size=(30, 3))
    gt = rest + rng.normal(scale=0.3, size=(4, 30, 3))
    rec = gt + rng.normal(scale=0.01, size=gt.shape)
    return rest, gt, rec


def test_identical_poses_give_zero(anim):
    rest, gt, _ = anim
    assert e_rms(rest, gt, gt) == 0.0
    assert max_distance(rest, gt, gt) == 0.0
    assert kg_distortion(gt, gt) == 0.0
    np.testing.assert_array_equal(per_pose_e_rms(rest, gt, gt), 0.0)


def test_hand_computed_value():
    # rest bbox diagonal of the unit cube corners: sqrt(3), so s = sqrt(3)/2
    rest = np.array([[0, 0, 0], [1, 1, 1], [1, 0, 0], [0, 1, 1]], dtype=float)
    gt = rest[None].copy()
    rec = gt.copy()
    rec[0, 0, 0] += 0.4  # one coordinate off by 0.4
    s = math.sqrt(3) / 2
    # after centring each pose: the x error becomes 0.4 * (1 - 1/4) at vertex
    # 0 and -0.4/4 at the three others, everything divided by s
    d = np.array([0.3, -0.1, -0.1, -0.1]) / s
    expected = 1000 * np.linalg.norm(d) / math.sqrt(3 * 1 * 4)
    assert e_rms(rest, gt, rec) == pytest.approx(expected, rel=1e-12)
    assert max_distance(rest, gt, rec) == pytest.approx(1000 * 0.3 / s, rel=1e-12)


def test_translation_of_a_pose_is_ignored(anim):
    rest, gt, rec = anim
    base = e_rms(rest, gt, rec)
    shift = np.array([[[5.0, -2.0, 1.0]], [[0, 0, 0]], [[-3, 3, 3]], [[1, 1, 1]]])
    assert e_rms(rest, gt + shift, rec) == pytest.approx(base, rel=1e-10)
    assert e_rms(rest, gt, rec - shift) == pytest.approx(base, rel=1e-10)
    assert max_distance(rest, gt + shift, rec) == pytest.approx(
        max_distance(rest, gt, rec), rel=1e-10
    )
    # translating the rest pose changes nothing either
    assert e_rms(rest + 7.0, gt, rec) == pytest.approx(base, rel=1e-10)


def test_scaling(anim):
    rest, gt, rec = anim
    base = e_rms(rest, gt, rec)
    # scaling the whole animation (rest included) leaves E_RMS unchanged
    assert e_rms(3 * rest, 3 * gt, 3 * rec) == pytest.approx(base, rel=1e-10)
    # scaling only the error scales E_RMS linearly
    assert e_rms(rest, gt, gt + 2.5 * (rec - gt)) == pytest.approx(2.5 * base, rel=1e-10)
    # a larger rest mesh means a smaller normalised error
    assert e_rms(2 * rest, gt, rec) == pytest.approx(base / 2, rel=1e-10)
    # the kg distortion is scale free
    assert kg_distortion(3 * gt, 3 * rec) == pytest.approx(kg_distortion(gt, rec), rel=1e-10)


def test_per_pose_values_combine_to_the_total(anim):
    rest, gt, rec = anim
    pp = per_pose_e_rms(rest, gt, rec)
    assert pp.shape == (4,)
    assert math.sqrt(np.mean(pp**2)) == pytest.approx(e_rms(rest, gt, rec), rel=1e-12)
    assert e_rms(rest, gt[2:3], rec[2:3]) == pytest.approx(pp[2], rel=1e-12)


def test_normalise_centres_each_pose(anim):
    rest, gt, _ = anim
    n = normalise(rest, gt)
    np.testing.assert_allclose(n.mean(axis=1), 0.0, atol=1e-12)
    with pytest.raises(MeshError, match="zero bounding box"):
        normalise(np.ones((3, 3)), gt[:, :3])


def test_kg_distortion_definition(anim):
    _, gt, rec = anim
    A = gt.reshape(gt.shape[0], -1).T  # (3N, P)
    Ar = rec.reshape(rec.shape[0], -1).T
    expected = 100 * np.linalg.norm(A - Ar) / np.linalg.norm(A - A.mean(axis=1, keepdims=True))
    assert kg_distortion(gt, rec) == pytest.approx(expected, rel=1e-12)
    assert math.isnan(kg_distortion(gt[:1], rec[:1]))  # one pose: undefined


def test_compression_ratio_formula():
    assert compression_ratio(1000, 10, 5, 4) == pytest.approx(3 * 10 * 1000 / (12 * 10 * 5 + 1000 * 4))
    assert compression_ratio(7207, 9, 10, 4) == pytest.approx(194589 / 29908)
    for bad in [(0, 1, 1, 1), (10, 1, 2, 3), (10, 1.5, 2, 1), (10, 2, 2, -1)]:
        with pytest.raises(RigError, match="compression_ratio"):
            compression_ratio(*bad)


def test_shape_errors(anim):
    rest, gt, rec = anim
    with pytest.raises(MeshError, match=r"29 vertices but the rest mesh has 30"):
        e_rms(rest, gt[:, :29], rec)
    with pytest.raises(MeshError, match=r"3 reconstructed poses but 4"):
        e_rms(rest, gt, rec[:3])
    with pytest.raises(MeshError, match=r"\(N, 3\)"):
        e_rms(rest[:, :2], gt, rec)
    bad = gt.copy()
    bad[0, 0, 0] = np.nan
    with pytest.raises(MeshError, match="NaN"):
        e_rms(rest, bad, rec)


def _rig_for(rest, n_poses, n_handles=3, seed=1):
    rng = np.random.default_rng(seed)
    w = rng.random((rest.shape[0], n_handles))
    w /= w.sum(axis=1, keepdims=True)
    t = np.tile(np.eye(3, 4), (n_poses, n_handles, 1, 1)) + rng.normal(
        scale=0.05, size=(n_poses, n_handles, 3, 4)
    )
    return Rig(w, t)


def test_evaluate_report(anim):
    rest, gt, _ = anim
    rig = _rig_for(rest, 4)
    rec = rig.reconstruct(rest)
    res = evaluate(rest, gt, rig)
    json.dumps(res, allow_nan=False)  # JSON-ready
    assert res["e_rms"] == pytest.approx(e_rms(rest, gt, rec), rel=1e-12)
    assert res["max_distance"] == pytest.approx(max_distance(rest, gt, rec), rel=1e-12)
    assert res["kg_distortion"] == pytest.approx(kg_distortion(gt, rec), rel=1e-12)
    assert res["per_pose"] == pytest.approx(list(per_pose_e_rms(rest, gt, rec)), rel=1e-12)
    assert res["weights_per_vertex"] == 3
    assert res["compression_ratio"] == pytest.approx(compression_ratio(30, 4, 3, 3))
    assert (res["n_vertices"], res["n_poses"], res["n_handles"]) == (30, 4, 3)
    assert max(res["per_pose_max_distance"]) == res["max_distance"]
    assert 0 <= res["max_distance_pose"] < 4 and 0 <= res["max_distance_vertex"] < 30
    # a perfect rig
    perfect = evaluate(rest, rec, rig)
    assert perfect["e_rms"] == pytest.approx(0.0, abs=1e-10)
    # one pose: KG distortion is undefined, reported as None (valid JSON)
    assert evaluate(rest, gt[:1], _rig_for(rest, 1))["kg_distortion"] is None


def test_evaluate_mismatch_messages(anim):
    rest, gt, _ = anim
    with pytest.raises(RigError, match="the rig has 31 vertices but the mesh has 30; use the rig made"):
        evaluate(rest, gt, _rig_for(np.zeros((31, 3)), 4))
    with pytest.raises(RigError, match="the rig has 3 poses but the animation has 4") as info:
        evaluate(rest, gt, _rig_for(rest, 3))
    assert "rest pose among the pose files" in str(info.value)
    with pytest.raises(RigError, match="the rig has 5 poses but the animation has 4") as info:
        evaluate(rest, gt, _rig_for(rest, 5))
    assert "first frame is the rest pose" in str(info.value)
    with pytest.raises(RigError, match="must be a Rig"):
        evaluate(rest, gt, "rig.npz")
