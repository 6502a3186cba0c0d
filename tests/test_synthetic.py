"""Tests of hsis_nlp.synthetic: meshes, ground-truth weights and motion, files."""

import numpy as np
import pytest
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from hsis_nlp.errors import HsisError
from hsis_nlp.rig import lbs, load_rig
from hsis_nlp.synthetic import (
    DEFAULT_RESOLUTION,
    SHAPES,
    SyntheticAnimation,
    demo_animation,
    make_animation,
    make_mesh,
    write_animation,
)


@pytest.fixture(scope="module", params=SHAPES)
def anim(request):
    """Default-resolution animation of each shape."""
    return make_animation(shape=request.param, seed=3)


def _diag(points):
    return float(np.linalg.norm(points.max(axis=0) - points.min(axis=0)))


# ---------------------------------------------------------------- determinism


@pytest.mark.parametrize("shape", SHAPES)
def test_same_seed_same_animation(shape):
    a = make_animation(n_poses=3, shape=shape, affine=True, noise=1e-3, seed=7)
    b = make_animation(n_poses=3, shape=shape, affine=True, noise=1e-3, seed=7)
    for x, y in zip(a[:3], b[:3]):
        np.testing.assert_array_equal(x, y)
    np.testing.assert_array_equal(a.rig.weights, b.rig.weights)
    np.testing.assert_array_equal(a.rig.transforms, b.rig.transforms)


def test_different_seeds_differ_in_motion_only():
    a = make_animation(n_poses=3, shape="tube", seed=1)
    b = make_animation(n_poses=3, shape="tube", seed=2)
    np.testing.assert_array_equal(a.rest, b.rest)
    np.testing.assert_array_equal(a.faces, b.faces)
    np.testing.assert_array_equal(a.rig.weights, b.rig.weights)
    assert np.abs(a.rig.transforms - b.rig.transforms).max() > 1e-2
    assert np.abs(a.poses - b.poses).max() > 1e-2 * _diag(a.rest)


# ---------------------------------------------------------------- shapes


def test_shapes_and_types(anim):
    n, f = len(anim.rest), len(anim.faces)
    p, h = anim.rig.n_poses, anim.rig.n_handles
    assert isinstance(anim, SyntheticAnimation)
    assert anim.rest.shape == (n, 3) and anim.rest.dtype == float
    assert anim.faces.shape == (f, 3) and np.issubdtype(anim.faces.dtype, np.integer)
    assert anim.poses.shape == (p, n, 3) == (8, n, 3)
    assert anim.rig.weights.shape == (n, h) == (n, 6)
    assert anim.rig.transforms.shape == (p, h, 3, 4)
    assert 2000 <= n <= 4000


def test_resolution_controls_size():
    small, _ = make_mesh("tube", 12)
    big, _ = make_mesh("tube", DEFAULT_RESOLUTION["tube"])
    assert len(small) < len(big) / 4


def test_demo_configuration():
    demo = demo_animation()
    assert demo.rig.n_handles == 6 and demo.rig.n_poses == 8
    assert 2000 <= len(demo.rest) <= 4000
    assert demo.rig.metadata["noise"] == 0.0


def test_summary_names_the_sizes(anim):
    text = anim.summary()
    for key, value in [
        ("N", len(anim.rest)),
        ("F", len(anim.faces)),
        ("P", anim.rig.n_poses),
        ("H", anim.rig.n_handles),
    ]:
        assert f"{key}={value}" in text


# ---------------------------------------------------------------- mesh


def _edges(faces):
    return np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])


@pytest.mark.parametrize("shape,resolution", [(s, None) for s in SHAPES] + [("creature", 8)])
def test_mesh_is_closed_oriented_manifold(shape, resolution):
    verts, faces = make_mesh(shape, resolution)
    directed = _edges(faces)
    # every directed edge once: consistent orientation and no edge in > 2 faces
    assert len(np.unique(directed, axis=0)) == len(directed)
    # every undirected edge in exactly two faces: closed
    _, counts = np.unique(np.sort(directed, axis=1), axis=0, return_counts=True)
    assert (counts == 2).all()
    # vertex links are single fans (no pinched vertices): V - E + F = 2 per
    # component for these genus-0 tubes, and outward orientation
    n = len(verts)
    adj = coo_matrix((np.ones(len(directed)), (directed[:, 0], directed[:, 1])), shape=(n, n))
    n_comp, label = connected_components(adj, directed=False)
    assert n_comp == (1 if shape == "tube" else 7)
    n_edges = len(directed) // 2
    assert n - n_edges + len(faces) == 2 * n_comp
    tri = verts[faces]
    vol = np.einsum("ij,ij->i", tri[:, 0], np.cross(tri[:, 1], tri[:, 2])) / 6.0
    assert (np.bincount(label[faces[:, 0]], vol, n_comp) > 0).all()


@pytest.mark.parametrize("shape", SHAPES)
def test_no_isolated_vertices_or_degenerate_faces(shape):
    verts, faces = make_mesh(shape)
    np.testing.assert_array_equal(np.unique(faces), np.arange(len(verts)))
    tri = verts[faces]
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    assert area.min() > 1e-3 * area.mean()
    assert len(np.unique(np.round(verts, 9), axis=0)) == len(verts)  # no duplicates


# ---------------------------------------------------------------- weights


@pytest.mark.parametrize("shape", SHAPES)
@pytest.mark.parametrize("n_handles", [2, 6, 10])
def test_weights_partition_of_unity_with_corners(shape, n_handles):
    w = make_animation(n_handles=n_handles, n_poses=2, shape=shape).rig.weights
    assert (w >= 0).all()
    np.testing.assert_allclose(w.sum(axis=1), 1.0, rtol=0, atol=1e-12)
    exact = (w == 1.0).sum(axis=0)
    assert (exact >= 10).all(), exact  # every handle owns at least one full ring
    assert ((w > 0) & (w < 1)).any(axis=1).sum() > 0.05 * len(w)  # and blends smoothly


# ---------------------------------------------------------------- motion


def test_rig_reproduces_poses_exactly(anim):
    np.testing.assert_allclose(
        lbs(anim.rest, anim.rig.weights, anim.rig.transforms), anim.poses, rtol=0, atol=1e-12
    )
    np.testing.assert_allclose(anim.rig.reconstruct(anim.rest), anim.poses, rtol=0, atol=1e-12)


def test_motion_is_moderate(anim):
    diag = _diag(anim.rest)
    move = np.linalg.norm(anim.poses - anim.rest[None], axis=2)
    assert move.max() < 0.5 * diag
    assert move.mean() > 0.01 * diag
    lin = anim.rig.transforms[..., :3]
    sv = np.linalg.svd(lin, compute_uv=False)
    assert 0.6 < sv.min() and sv.max() < 1.4
    assert (np.linalg.det(lin) > 0).all()


@pytest.mark.parametrize("n_poses", [1, 8])
def test_handles_in_general_position(n_poses):
    t = make_animation(n_handles=8, n_poses=n_poses, shape="creature").rig.transforms
    x = t.transpose(1, 0, 2, 3).reshape(8, -1)  # (H, 12P)
    sv = np.linalg.svd(x[1:] - x[0], compute_uv=False)
    assert sv.min() > 1e-3 * sv.max()


def test_rigid_mode_gives_rotations():
    t = make_animation(n_poses=4, shape="creature", affine=False, seed=5).rig.transforms
    r = t[..., :3]
    np.testing.assert_allclose(
        np.swapaxes(r, -1, -2) @ r, np.broadcast_to(np.eye(3), r.shape), rtol=0, atol=1e-12
    )
    np.testing.assert_allclose(np.linalg.det(r), 1.0, rtol=0, atol=1e-12)


def test_affine_mode_is_not_rigid():
    r = make_animation(n_poses=4, shape="tube", affine=True).rig.transforms[..., :3]
    err = np.abs(np.swapaxes(r, -1, -2) @ r - np.eye(3)).max(axis=(-2, -1))
    assert err.min() > 1e-3


@pytest.mark.parametrize("noise", [1e-3, 1e-2])
def test_noise_has_requested_magnitude(noise):
    a = make_animation(n_poses=4, shape="tube", noise=noise, seed=11)
    clean = a.rig.reconstruct(a.rest)
    resid = a.poses - clean
    std = noise * _diag(a.rest)
    assert resid.std() == pytest.approx(std, rel=0.03)
    assert abs(resid.mean()) < 0.05 * std
    assert a.rig.metadata["noise_std"] == pytest.approx(std)
    clean_run = make_animation(n_poses=4, shape="tube", noise=0.0, seed=11)
    np.testing.assert_array_equal(clean, clean_run.poses)  # noise leaves the rig alone


# ---------------------------------------------------------------- arguments


@pytest.mark.parametrize(
    "kwargs, words",
    [
        ({"n_handles": 1}, ["n_handles", ">= 2", "1"]),
        ({"n_handles": 2.5}, ["n_handles", "integer", "2.5"]),
        ({"n_handles": True}, ["n_handles", "integer", "True"]),
        ({"n_poses": 0}, ["n_poses", ">= 1", "0"]),
        ({"noise": -0.1}, ["noise", ">= 0", "-0.1"]),
        ({"noise": float("nan")}, ["noise", "finite", "nan"]),
        ({"noise": "loud"}, ["noise", "number", "loud"]),
        ({"shape": "horse"}, ["shape", "creature", "tube", "horse"]),
        ({"resolution": 3}, ["resolution", ">= 6", "3"]),
        ({"seed": -1}, ["seed", ">= 0", "-1"]),
        ({"affine": "yes"}, ["affine", "True or False", "yes"]),
        ({"n_handles": 60, "resolution": 8}, ["n_handles", "at most", "60", "resolution"]),
        ({"n_handles": 14, "n_poses": 1}, ["n_handles", "n_poses", "12"]),
    ],
)
def test_bad_arguments_raise_with_message(kwargs, words):
    with pytest.raises(HsisError) as info:
        make_animation(**kwargs)
    for word in words:
        assert word in str(info.value)


def test_write_animation_rejects_other_objects(tmp_path):
    with pytest.raises(HsisError, match="anim: expected a SyntheticAnimation"):
        write_animation(tmp_path, (1, 2, 3, 4))


# ---------------------------------------------------------------- files


def _read_obj(path):
    lines = path.read_text().split("\n")
    v = np.array([l.split()[1:4] for l in lines if l.startswith("v ")], dtype=float)
    f = [[int(t.split("/")[0]) for t in l.split()[1:4]] for l in lines if l.startswith("f ")]
    return v, np.array(f) - 1


def test_write_animation_files(tmp_path):
    a = make_animation(n_handles=3, n_poses=3, shape="tube", resolution=10, seed=2)
    paths = write_animation(tmp_path / "demo", a)
    assert paths.rest == tmp_path / "demo" / "rest.obj"
    assert paths.rig == tmp_path / "demo" / "rig.npz"
    assert len(paths.poses) == 3
    assert all(p.parent == tmp_path / "demo" / "poses" for p in paths.poses)
    assert [p.name for p in paths.poses] == ["0001.obj", "0002.obj", "0003.obj"]
    v, f = _read_obj(paths.rest)
    np.testing.assert_array_equal(v, a.rest)
    np.testing.assert_array_equal(f, a.faces)
    for path, pose in zip(paths.poses, a.poses):
        v, f = _read_obj(path)
        np.testing.assert_array_equal(v, pose)
        np.testing.assert_array_equal(f, a.faces)
    with np.load(paths.rig, allow_pickle=False) as z:
        np.testing.assert_array_equal(z["weights"], a.rig.weights)
        np.testing.assert_array_equal(z["transforms"], a.rig.transforms)


def test_write_animation_refuses_stale_poses(tmp_path):
    small = make_animation(n_handles=2, n_poses=2, shape="tube", resolution=8)
    large = make_animation(n_handles=2, n_poses=3, shape="tube", resolution=8)
    write_animation(tmp_path, large)
    with pytest.raises(HsisError, match="0003.obj"):
        write_animation(tmp_path, small)
    write_animation(tmp_path, large)  # rewriting the same animation is fine


def test_rig_round_trip(tmp_path):
    a = make_animation(n_handles=3, n_poses=2, shape="creature", resolution=8, affine=False)
    back = load_rig(write_animation(tmp_path, a).rig)
    np.testing.assert_array_equal(back.weights, a.rig.weights)
    np.testing.assert_array_equal(back.transforms, a.rig.transforms)
    assert back.metadata["shape"] == "creature" and back.metadata["affine"] is False
    assert np.array(back.metadata["handle_centres"]).shape == (3, 3)


@pytest.mark.parametrize("shape, affine", [("creature", True), ("tube", False)])
def test_ground_truth_rig_evaluates_to_zero_error(shape, affine):
    from hsis_nlp.metrics import evaluate

    anim = make_animation(n_handles=5, n_poses=4, shape=shape, affine=affine, seed=11)
    res = evaluate(anim.rest, anim.poses, anim.rig)
    assert res["e_rms"] < 1e-9
    assert res["max_distance"] < 1e-9


def test_ground_truth_rig_survives_writing_to_disk(tmp_path):
    from hsis_nlp.mesh import load_animation
    from hsis_nlp.metrics import evaluate
    from hsis_nlp.rig import load_rig

    anim = make_animation(n_handles=4, n_poses=3, shape="tube", resolution=10, seed=2)
    paths = write_animation(tmp_path, anim)
    rest, faces, poses = load_animation(paths.rest, tmp_path / "poses")
    np.testing.assert_array_equal(faces, anim.faces)
    assert evaluate(rest, poses, load_rig(paths.rig))["e_rms"] < 1e-9
