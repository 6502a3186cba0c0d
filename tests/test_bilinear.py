"""The batched kernels of the bilinear model: packed Gram terms, the batched SPD solve, ALS."""

import numpy as np
import pytest

from hsis_nlp.backends.alternating import _sweeps
from hsis_nlp.bilinear import (_gram_terms, _handles_from_rows, flat_constants, flat_coordinates,
                               flat_energy, handles_given_coefficients, reconstruct, spd_solve,
                               vertex_matrices)


def _spd_batch(rng, n, k, cond=10.0):
    """(n, k, k) SPD matrices with eigenvalues log-spaced over ``cond``."""
    Q = np.linalg.qr(rng.standard_normal((n, k, k)))[0]
    lam = np.logspace(0, -np.log10(cond), k) * rng.uniform(0.5, 2.0, (n, 1))
    return np.einsum("nij,nj,nkj->nik", Q, lam, Q)


def _problem(rng, N=300, P=3, H=4):
    vb = np.column_stack([rng.standard_normal((N, 3)), np.ones(N)])
    W = rng.standard_normal((12 * P, H))
    Y = rng.standard_normal((N, 3 * P))
    return W, vb, Y


def _dense_flat_coordinates(W, vb, Y, ridge=1e-12):
    """Reference: explicit ``M_i = V_i B``, ``r_i = V_i p - y_i`` and np.linalg.solve."""
    G = vertex_matrices(W, vb)
    M, r = G[:, :, 1:], G[:, :, 0] - Y
    MtM = np.einsum("nrh,nrk->nhk", M, M)
    Mtr = np.einsum("nrh,nr->nh", M, r)
    k = MtM.shape[1]
    tr = np.trace(MtM, axis1=1, axis2=2)[:, None, None]
    z = -np.linalg.solve(MtM + (ridge * tr + 1e-300) * np.eye(k), Mtr[..., None])[..., 0]
    return z, (r ** 2).sum(axis=1) + np.einsum("nh,nh->n", z, Mtr)


@pytest.fixture(params=["compiled", "numpy"])
def schur_path(request, monkeypatch):
    """The batched solves through the C kernel, then through numpy's loop."""
    from hsis_nlp import bilinear

    if request.param == "compiled":
        assert bilinear._compiled_kernels() is not None, "the C kernels did not build"
    else:
        monkeypatch.setattr(bilinear, "_compiled_kernels", lambda: None)
    return request.param


def test_the_compiled_and_numpy_batched_solves_agree():
    from hsis_nlp import bilinear

    rng = np.random.default_rng(5)
    for n in (1, 2, 3, 8, 21):
        N = 37  # not a multiple of the kernel's block of vertices
        G = rng.standard_normal((N, n + 2, n))
        if n > 2:
            G[:9, :, 1] = G[:9, :, 0]  # singular blocks: the pivot floor
        A = np.einsum("nri,nrj->nij", G, G)
        off, rows, cols = bilinear._packed_layout(n)
        Ap = np.ascontiguousarray(A[:, rows, cols].T)
        delta = 1e-12 * np.trace(A, axis1=1, axis2=2) + 1e-300
        a1, a2 = Ap.copy(), Ap.copy()
        x1, s1 = bilinear._packed_schur_solve(a1, n, delta)
        lib = bilinear._compiled_kernels
        try:
            bilinear._compiled_kernels = lambda: None
            x2, s2 = bilinear._packed_schur_solve(a2, n, delta)
        finally:
            bilinear._compiled_kernels = lib
        # on the regular blocks the same to rounding; where the pivot floor holds a singular
        # block up, x is as ill-conditioned as the ridge makes it (the kernel may be built
        # with fused multiply-adds): the same Schur complements there, x only finite
        reg = slice(9, None) if n > 2 else slice(None)
        np.testing.assert_allclose(x1[:, reg], x2[:, reg], rtol=1e-12,
                                   atol=1e-12 * np.abs(x2[:, reg]).max())
        assert np.isfinite(x1).all()
        np.testing.assert_allclose(s1, s2, rtol=1e-12, atol=1e-12 * np.abs(s2).max())
        np.testing.assert_allclose(a1[:, reg], a2[:, reg], rtol=1e-12,
                                   atol=1e-12 * np.abs(a2[:, reg]).max())


@pytest.mark.parametrize("H", [1, 2, 5, 20])
def test_the_fused_gram_solve_is_the_packed_solve_of_the_augmented_gram(H):
    # the kernel that builds each vertex's matrix where it eliminates it gives what forming
    # _augmented_gram and eliminating it gives (N not a multiple of its block of vertices)
    from hsis_nlp import bilinear

    rng = np.random.default_rng(11)
    W, vb, Y = _problem(rng, N=53, P=4, H=H)
    cst = flat_constants(vb, Y)
    Ap = bilinear._augmented_gram(W, vb, Y, cst)
    x_ref, e_ref = bilinear._packed_schur_solve(Ap[:-1], H, 1e-9 * Ap[-1] + 1e-300)
    assert bilinear._compiled_kernels() is not None, "the C kernels did not build"
    x, e = bilinear._gram_schur_solve(W, vb, Y, cst, 1e-9)
    np.testing.assert_allclose(x, x_ref, rtol=1e-10, atol=1e-12 * np.abs(x_ref).max())
    np.testing.assert_allclose(e, e_ref, rtol=1e-10, atol=1e-12 * np.abs(e_ref).max())
    assert (x[0] == 1).all() and (x[H] == 1).all()


def test_a_nan_pivot_gives_nan_through_both_batched_solves():
    # the C kernel floored a NaN pivot to delta / 2 (finite garbage); numpy's keeps the NaN
    from hsis_nlp import bilinear

    rng = np.random.default_rng(6)
    n, N = 4, 10
    G = rng.standard_normal((N, n + 2, n))
    A = np.einsum("nri,nrj->nij", G, G)
    off, rows, cols = bilinear._packed_layout(n)
    Ap = np.ascontiguousarray(A[:, rows, cols].T)
    Ap[off[1], 3] = np.nan  # vertex 3: its A[1, 1]
    delta = np.full(N, 1e-9)
    assert bilinear._compiled_kernels() is not None, "the C kernels did not build"
    x1, s1 = bilinear._packed_schur_solve(Ap.copy(), n, delta)
    lib = bilinear._compiled_kernels
    try:
        bilinear._compiled_kernels = lambda: None
        x2, s2 = bilinear._packed_schur_solve(Ap.copy(), n, delta)
    finally:
        bilinear._compiled_kernels = lib
    for x, s in ((x1, s1), (x2, s2)):
        assert np.isnan(x[1:n, 3]).all() and np.isnan(s[3])
        assert np.isfinite(np.delete(x, 3, axis=1)).all()
    np.testing.assert_allclose(np.delete(x1, 3, axis=1), np.delete(x2, 3, axis=1), rtol=1e-12)


@pytest.mark.parametrize("k", [1, 2, 3, 9, 20, 40])
def test_spd_solve_matches_numpy(k, schur_path):
    rng = np.random.default_rng(k)
    A = _spd_batch(rng, 50, k, cond=100.0)
    b = rng.standard_normal((50, k))
    x = spd_solve(A, b)
    np.testing.assert_allclose(x, np.linalg.solve(A, b[..., None])[..., 0], rtol=1e-11, atol=1e-11)
    assert x.shape == (50, k) and x.flags.c_contiguous


@pytest.mark.parametrize("k", [1, 5, 12, 30])
def test_spd_solve_ill_conditioned_is_backward_stable(k, schur_path):
    rng = np.random.default_rng(100 + k)
    A = _spd_batch(rng, 40, k, cond=1e12)
    b = rng.standard_normal((40, k))
    x = spd_solve(A, b)
    xr = np.linalg.solve(A, b[..., None])[..., 0]
    # as small a residual as LU's, and the same solution up to cond * eps
    res = np.linalg.norm(np.einsum("nij,nj->ni", A, x) - b, axis=1)
    res_lu = np.linalg.norm(np.einsum("nij,nj->ni", A, xr) - b, axis=1)
    scale = np.linalg.norm(A, axis=(1, 2)) * np.linalg.norm(x, axis=1)
    assert (res / scale).max() < 1e-14 and (res / scale).max() < 100 * max((res_lu / scale).max(),
                                                                         1e-16)
    np.testing.assert_allclose(x, xr, rtol=1e-2 if k > 1 else 1e-14)


def test_spd_solve_ridge_semantics_on_singular_matrices(schur_path):
    rng = np.random.default_rng(7)
    k = 6
    V = rng.standard_normal((30, k, 3))
    A = V @ V.transpose(0, 2, 1)  # rank 3
    A[0] = 0.0  # an all-zero matrix: only the absolute 1e-300 keeps it finite
    b = np.einsum("nij,nj->ni", A, rng.standard_normal((30, k)))
    x = spd_solve(A, b, ridge=1e-12)
    assert np.isfinite(x).all()
    np.testing.assert_array_equal(x[0], 0.0)
    tr = np.trace(A, axis1=1, axis2=2)[:, None, None]
    xr = np.linalg.solve(A[1:] + (1e-12 * tr[1:] + 1e-300) * np.eye(k), b[1:, :, None])[..., 0]
    # cond ~ 1 / ridge: the solutions agree to about 1e-16 / ridge, and both solve A x = b
    np.testing.assert_allclose(x[1:], xr, rtol=0, atol=1e-3 * np.abs(xr).max())
    np.testing.assert_allclose(np.einsum("nij,nj->ni", A, x), b, rtol=0, atol=1e-9)


def test_gram_terms_match_explicit_vertex_matrices():
    rng = np.random.default_rng(1)
    W, vb, Y = _problem(rng, H=5)
    G = vertex_matrices(W, vb)
    M, r = G[:, :, 1:], G[:, :, 0] - Y
    MtM, Mtr, rr = _gram_terms(W, vb, Y)
    np.testing.assert_allclose(MtM, np.einsum("nrh,nrk->nhk", M, M), rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(Mtr, np.einsum("nrh,nr->nh", M, r), rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(rr, (r ** 2).sum(axis=1), rtol=1e-12)


@pytest.mark.parametrize("H", [2, 3, 6, 12])
def test_flat_coordinates_match_the_dense_solve(H):
    rng = np.random.default_rng(H)
    W, vb, Y = _problem(rng, P=max(3, H // 2 + 1), H=H)
    z, e = flat_coordinates(W, vb, Y)
    zr, er = _dense_flat_coordinates(W, vb, Y)
    np.testing.assert_allclose(z, zr, rtol=1e-9, atol=1e-10)
    np.testing.assert_allclose(e, er, rtol=1e-9, atol=1e-10)
    rec = reconstruct(W, np.column_stack([np.ones(len(z)), z]), vb)
    np.testing.assert_allclose(e, ((rec - Y) ** 2).sum(axis=1), rtol=1e-9, atol=1e-10)
    # the per-problem constants give the same numbers
    cst = flat_constants(vb, Y)
    z2, e2 = flat_coordinates(W, vb, Y, constants=cst)
    np.testing.assert_array_equal(z2, z)
    np.testing.assert_array_equal(e2, e)
    assert flat_energy(W, vb, Y, cst) == pytest.approx(e.sum(), rel=1e-14)


@pytest.mark.parametrize("block_bytes", [None, 8 * 4 * 5 * 7])
def test_reconstruct_is_each_vertex_matrix_times_its_coefficients(monkeypatch, block_bytes):
    import hsis_nlp.bilinear as bl

    rng = np.random.default_rng(11)
    W, vb, _ = _problem(rng, N=53, P=4, H=5)
    C = rng.standard_normal((53, 5))
    if block_bytes:  # blocks of 7 vertices, the last one short
        monkeypatch.setattr(bl, "BLOCK_BYTES", block_bytes)
        assert [b.stop - b.start for b in bl.vertex_blocks(53, 8 * 4 * 5)][-2:] == [7, 4]
    rec = reconstruct(W, C, vb)
    ref = np.einsum("nrh,nh->nr", vertex_matrices(W, vb), C)
    np.testing.assert_allclose(rec, ref, rtol=1e-13, atol=1e-13)
    # a column-major W is the same flat
    np.testing.assert_allclose(reconstruct(np.asfortranarray(W), C, vb), ref, rtol=1e-13,
                               atol=1e-13)
    with pytest.raises(ValueError, match="do not fit"):
        reconstruct(W[:, :4], C, vb)


def test_handles_from_rows_is_handles_given_coefficients():
    rng = np.random.default_rng(2)
    W, vb, Y = _problem(rng, H=4)
    C = rng.standard_normal((len(vb), 4))
    X = handles_given_coefficients(C, vb, Y)
    np.testing.assert_allclose(X, _handles_from_rows(np.ascontiguousarray(C.T),
                                                     np.ascontiguousarray(vb.T), Y),
                               rtol=1e-13, atol=1e-13)
    # least squares: the residual is orthogonal to every change of W
    K = (vb[:, :, None] * C[:, None, :]).reshape(len(vb), -1)
    Gt = np.linalg.lstsq(K, Y, rcond=None)[0]
    np.testing.assert_allclose(X, np.ascontiguousarray(Gt.T).reshape(-1, 4), rtol=1e-8, atol=1e-9)


def _noisy_flat_start():
    """A 3-handle flat problem (400 vertices, 4 poses) with noise: a perturbed start, the
    generating flat, vb, Y."""
    rng = np.random.default_rng(3)
    Wtrue, vb, Y = _problem(rng, N=400, P=4, H=3)
    C = np.column_stack([np.ones(400), rng.standard_normal((400, 2))])
    Y = reconstruct(Wtrue, C, vb) + 1e-3 * rng.standard_normal(Y.shape)
    return Wtrue + 0.1 * rng.standard_normal(Wtrue.shape), Wtrue, vb, Y


def test_each_als_half_step_lowers_the_energy_without_the_guard():
    # _sweeps keeps a sweep only when it lowers E, so its history cannot rise: what must
    # hold is that each half-step is the exact minimiser it claims to be, unguarded
    W, _, vb, Y = _noisy_flat_start()

    def explicit(W, C):
        return float(((reconstruct(W, C, vb) - Y) ** 2).sum())

    energies = []  # after each half-step, from explicit residuals
    for _ in range(8):
        z, _ = flat_coordinates(W, vb, Y)  # the z-step: closest point of each vertex flat
        C = np.column_stack([np.ones(len(z)), z])
        energies.append(explicit(W, C))
        W = handles_given_coefficients(C, vb, Y)  # the W-step: least squares for fixed C
        energies.append(explicit(W, C))
    assert all(b <= a * (1 + 1e-9) for a, b in zip(energies, energies[1:])), energies
    assert energies[-1] < 0.5 * energies[0]


def test_extrapolated_sweeps_beat_plain_als_in_the_same_sweeps():
    W0, Wtrue, vb, Y = _noisy_flat_start()
    W, E, status, message, it, hist = _sweeps(W0, vb, Y, 30, 0.0, 0.0, np.inf, True)
    _, E_plain, *_ = _sweeps(W0, vb, Y, 30, 0.0, 0.0, np.inf, False)
    assert E == pytest.approx(flat_energy(W, vb, Y), rel=1e-12)
    assert E < E_plain < flat_energy(W0, vb, Y)
    # the noise floor: the generating flat's energy, which the fit must reach
    assert E <= 1.001 * flat_energy(Wtrue, vb, Y)

def test_principal_coordinates_keep_the_flat_energy_up_to_the_dropped_energy():
    from hsis_nlp.bilinear import principal_coordinates

    rng = np.random.default_rng(7)
    N, P, H = 400, 8, 3
    vb = np.column_stack([rng.standard_normal((N, 3)), np.ones(N)])
    # 24 pose rows, correlated: a 9-dimensional motion plus small independent noise
    Y = rng.standard_normal((N, 9)) @ rng.standard_normal((9, 3 * P))
    Y += 1e-4 * rng.standard_normal(Y.shape)
    lam = np.sort(np.linalg.eigvalsh(Y.T @ Y))
    max_tail = 1.5 * lam[:15].sum()  # room for the 15 noise directions, not for a 16th
    pc = principal_coordinates(Y, max_tail)
    assert pc.U.shape == (3 * P, 9) and pc.Y.shape == (N, 9)
    assert np.allclose(pc.U.T @ pc.U, np.eye(9))
    assert pc.tail <= max_tail
    assert pc.tail == pytest.approx(((Y - Y @ pc.U @ pc.U.T) ** 2).sum(), rel=1e-6)
    # any flat in span(U): the full energy is the reduced one plus the dropped energy
    for _ in range(3):
        Wr = rng.standard_normal((4 * 9, H))
        W = pc.lift(Wr)
        assert W.shape == (12 * P, H)
        assert np.allclose(pc.reduce(W), Wr)
        assert flat_energy(W, vb, Y) == pytest.approx(flat_energy(Wr, vb, pc.Y) + pc.tail,
                                                      rel=1e-9)
    # nothing to drop: no reduction
    assert principal_coordinates(Y, 0.0) is None
    assert principal_coordinates(Y, 0.5 * lam[0]) is None
    assert principal_coordinates(rng.standard_normal((N, 3 * P)), 1e-12) is None
