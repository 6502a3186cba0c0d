"""The flat's start by blocked Gram matrices equals the old SVD start."""

import os

import numpy as np
import pytest
import scipy.linalg

from hsis_nlp import principal_directions as pdir
from hsis_nlp.errors import HsisError
from hsis_nlp.mesh import one_ring
from hsis_nlp.normalised import normalise_animation
from hsis_nlp.stages.closest_flat import initial_flat, pca_flat
from hsis_nlp.stages.per_vertex import per_vertex_transforms
from hsis_nlp.synthetic import make_animation


@pytest.fixture(scope="module")
def stage1():
    anim = make_animation(n_handles=6, n_poses=12, resolution=12, noise=1e-3, seed=3)
    rest_n, poses_n = normalise_animation(anim.rest, anim.poses)
    return per_vertex_transforms(rest_n, poses_n, one_ring(anim.faces, len(anim.rest)),
                                 faces=anim.faces)


def _old_start(x, H, w):
    """The SVD start as it was: the full thin SVD of the weighted, centred copy."""
    mean = (x * w[:, None]).sum(axis=0) / w.sum()
    _, _, vt = np.linalg.svd((x - mean) * np.sqrt(w)[:, None], full_matrices=False)
    return mean, vt[: H - 1].T


def _weights(pv):
    from hsis_nlp.stages.closest_flat import CONFIDENCE_FLOOR

    r = pv.residual
    return 1.0 / (r + CONFIDENCE_FLOOR * float(np.median(r)) + 1e-15)


@pytest.mark.parametrize("method", ["auto", "covariance", "gram"])
def test_the_start_is_the_old_svd_start(stage1, method):
    x, H = stage1.x, 6
    before = x.copy()
    w = _weights(stage1)
    mean0, B0 = _old_start(x, H, w)
    W = initial_flat(stage1, H, method=method)
    assert np.array_equal(x, before)  # not modified
    assert W.shape == (x.shape[1], H)
    assert np.abs(W[:, 0] - mean0).max() <= 1e-12 * np.abs(mean0).max()
    assert np.max(scipy.linalg.subspace_angles(W[:, 1:], B0)) < 1e-8
    # the same basis up to each column's sign
    assert np.abs(np.abs(W[:, 1:].T @ B0) - np.eye(H - 1)).max() < 1e-8
    assert np.abs(W[:, 1:].T @ W[:, 1:] - np.eye(H - 1)).max() < 1e-12


def test_both_gram_matrices_and_the_svd_give_one_basis(stage1):
    x, w = stage1.x, _weights(stage1)
    N, D = x.shape
    assert pdir.choose_method(N, D) == ("covariance" if N >= D else "gram")
    res = {m: pdir.principal_directions(x, 7, w, method=m) for m in ("svd", "covariance", "gram")}
    for m in ("covariance", "gram"):
        assert np.abs(res[m][1] - res["svd"][1]).max() < 1e-8, m  # signs fixed alike


@pytest.mark.parametrize("method", ["covariance", "gram"])
def test_the_block_size_does_not_change_the_result(stage1, method):
    x, w = stage1.x, _weights(stage1)
    _, B = pdir.principal_directions(x, 5, w, method=method)
    # blocks of about one row (covariance) or one column (Gram)
    _, B1 = pdir.principal_directions(x, 5, w, method=method, block_bytes=8 * max(x.shape))
    _, B7 = pdir.principal_directions(x, 5, w, method=method, block_bytes=7 * 8 * max(x.shape))
    assert np.abs(B1 - B).max() < 1e-10
    assert np.abs(B7 - B).max() < 1e-10


def _slow_spectrum(seed, N, D):
    """Rows (N, D) with a slowly decaying spectrum and a small gap after the 8th direction,
    off the origin, and row weights (N,)."""
    rng = np.random.default_rng(seed)
    s = np.concatenate([np.linspace(10, 5, 8), [4.95], np.geomspace(4, 1e-3, min(N, D) - 9)])
    U = np.linalg.qr(rng.standard_normal((N, len(s))))[0]
    V = np.linalg.qr(rng.standard_normal((D, len(s))))[0]
    return (U * s) @ V.T + 3.0, rng.uniform(0.5, 2.0, N)


@pytest.mark.parametrize("shape", [(300, 60), (40, 300)])
def test_lanczos_and_the_dense_eigensolver_agree(monkeypatch, shape):
    x, w = _slow_spectrum(1, *shape)
    monkeypatch.setattr(pdir, "LANCZOS_MIN_SIZE", 10 ** 9)
    _, dense = pdir.principal_directions(x, 8, w)
    monkeypatch.setattr(pdir, "LANCZOS_MIN_SIZE", 10)
    _, lanczos = pdir.principal_directions(x, 8, w)
    _, ref = pdir.principal_directions(x, 8, w, method="svd")
    assert np.abs(dense - ref).max() < 1e-8
    assert np.abs(lanczos - ref).max() < 1e-8


@pytest.mark.parametrize("shape", [(900, 120), (300, 700)])
def test_the_subspace_iteration_gives_the_leading_directions(monkeypatch, shape):
    N, D = shape
    x, w = _slow_spectrum(4, N, D)
    m_ref, ref = pdir.principal_directions(x, 8, w, method="svd")
    mean, sub = pdir.principal_directions(x, 8, w, method="subspace")
    assert np.abs(sub - ref).max() < 1e-8 and np.abs(mean - m_ref).max() < 1e-12
    assert np.abs(sub.T @ sub - np.eye(8)).max() < 1e-12
    # "auto" takes it where the Gram matrix would cost at least SUBSPACE_MIN_WORK
    assert pdir.choose_method(N, D, 8) == ("covariance" if N >= D else "gram")
    monkeypatch.setattr(pdir, "SUBSPACE_MIN_WORK", 1.0)
    assert pdir.choose_method(N, D, 8) != "subspace"  # min(N, D) < 100 blocks of 28
    monkeypatch.setattr(pdir, "SUBSPACE_MIN_RATIO", 4)
    assert pdir.choose_method(N, D, 8) == "subspace"
    assert np.array_equal(pdir.principal_directions(x, 8, w)[1], sub)
    assert pdir.choose_method(N, D, 40) != "subspace"  # 120 < 4 blocks of 80
    # not converged within the steps allowed: the Gram matrix's directions, exactly
    monkeypatch.setattr(pdir, "SUBSPACE_MAX_ITER", 1)
    _, fallback = pdir.principal_directions(x, 8, w, method="subspace")
    _, gram = pdir.principal_directions(x, 8, w, method="covariance" if N >= D else "gram")
    assert np.array_equal(fallback, gram)


@pytest.mark.parametrize("method", ["gram", "subspace"])
def test_rank_deficient_rows_still_give_orthonormal_directions(method):
    rng = np.random.default_rng(2)
    x = rng.standard_normal((20, 2)) @ rng.standard_normal((2, 50)) + 1.0  # centred rank 2
    mean, B = pdir.principal_directions(x, 4, method=method)  # Gram falls back
    assert np.abs(B.T @ B - np.eye(4)).max() < 1e-10
    _, ref = pdir.principal_directions(x, 2, method="svd")
    assert np.max(scipy.linalg.subspace_angles(B[:, :2], ref)) < 1e-8


def test_rows_without_variance_fall_back_from_the_subspace_iteration():
    x = np.tile(np.arange(30.0), (200, 1))  # every row the same
    mean, B = pdir.principal_directions(x, 3, method="subspace")
    _, gram = pdir.principal_directions(x, 3, method="covariance")
    assert np.array_equal(B, gram) and np.array_equal(mean, np.arange(30.0))


def test_pca_flat_is_mean_and_directions(stage1):
    W = pca_flat(stage1.x, 4)
    mean, B = _old_start(stage1.x, 4, np.ones(len(stage1.x)))
    assert np.allclose(W[:, 0], mean, rtol=0, atol=1e-13)
    assert np.max(scipy.linalg.subspace_angles(W[:, 1:], B)) < 1e-8


@pytest.mark.parametrize("kwargs, words", [
    ({"k": 30}, "k must lie in [0, min(N-1, D)] = [0, 9], got 30"),
    ({"k": 2, "weights": -np.ones(10)}, "weights must be 10 finite non-negative"),
    ({"k": 2, "weights": np.ones(3)}, "weights must be 10"),
    ({"k": 2, "method": "qr"}, "method must be one of auto, covariance, gram, subspace, svd, got 'qr'"),
])
def test_bad_arguments_are_refused_by_name(kwargs, words):
    with pytest.raises(HsisError) as e:
        pdir.principal_directions(np.ones((10, 12)), **kwargs)
    assert words in str(e.value)


@pytest.mark.parametrize("bad", [np.nan, np.inf])
@pytest.mark.parametrize("method", ["covariance", "gram", "subspace", "svd"])
def test_rows_with_nan_or_inf_are_refused_by_every_method(method, bad):
    x = np.random.default_rng(3).standard_normal((10, 12))
    x[4, 7] = bad
    with pytest.raises(HsisError) as e:
        pdir.principal_directions(x, 3, method=method)
    assert "x holds NaN or Inf values" in str(e.value)
    x[4, 7] = 0.0
    mean, V = pdir.principal_directions(x, 3, method=method)
    assert np.isfinite(V).all() and np.allclose(V.T @ V, np.eye(3))


@pytest.mark.parametrize("method", ["covariance", "gram"])
def test_a_large_gram_matrix_on_two_blas_threads_gives_the_same_directions(stage1, method,
                                                                           monkeypatch):
    from threadpoolctl import threadpool_info

    from hsis_nlp.threads import limited_threads

    x, w = stage1.x, _weights(stage1)
    with limited_threads(1):
        mean1, V1 = pdir.principal_directions(x, 5, weights=w, method=method)
        monkeypatch.setattr(pdir, "THREADED_MIN_WORK", 0)  # every size counts as large
        seen = []
        real = pdir._directions

        def spy(*args):
            seen.append(max(i["num_threads"] for i in threadpool_info()
                            if i["user_api"] == "blas"))
            return real(*args)

        monkeypatch.setattr(pdir, "_directions", spy)
        mean2, V2 = pdir.principal_directions(x, 5, weights=w, method=method)
        after = max(i["num_threads"] for i in threadpool_info() if i["user_api"] == "blas")
    assert seen == [min(pdir.THREADS, len(os.sched_getaffinity(0)))]
    assert after == 1  # the caller's count restored
    # a caller with more threads than THREADS keeps them (never lowered)
    monkeypatch.setattr(pdir, "THREADS", 1)
    with limited_threads(2):
        seen.clear()
        pdir.principal_directions(x, 5, weights=w, method=method)
    assert seen == [min(2, len(os.sched_getaffinity(0)))]
    assert np.array_equal(mean1, mean2)
    np.testing.assert_allclose(V2, V1, atol=1e-10)
