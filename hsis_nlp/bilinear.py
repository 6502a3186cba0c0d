"""Batched kernels of the bilinear LBS model, shared by stages and back-ends.

With handle matrix ``W`` (12P, H) viewed as a tensor ``Wt[r, c, h] = W[4r + c, h]``
(r < 3P pose-row, c < 4 homogeneous column), vertex ``i`` with coefficients
``c_i`` (H,) is reconstructed as

.. math:: (V_i W c_i)[r] = \\sum_{c,h} Wt[r,c,h] \\, \\bar v_i[c] \\, c_i[h]
          = G \\, (\\bar v_i \\otimes c_i),

``G`` (3P, 4H) being ``Wt`` flattened over (c, h). The model is linear in
``W`` for fixed coefficients (one 4H x 4H normal matrix shared by all 3P
rows) and linear in each ``c_i`` for fixed ``W``.
"""

import functools
from typing import NamedTuple

import numpy as np


def vertex_matrices(W, vb):
    """Per-vertex matrices ``G_i = V_i W``.

    Parameters
    ----------
    W : (12P, H) float array
        Handle points (or ``[p, B]``).
    vb : (N, 4) float array
        Homogeneous rest positions.

    Returns
    -------
    (N, 3P, H) float array
    """
    H = W.shape[1]
    R = W.shape[0] // 4
    # (4, R*H) with column r*H + h holding W[4r + c, h]: one BLAS product
    Wc = W.reshape(R, 4, H).transpose(1, 0, 2).reshape(4, R * H)
    return (vb @ Wc).reshape(-1, R, H)


# pairs (c, d), c <= d, of the homogeneous coordinates: the 10 distinct entries of vbar vbar^T
_PAIR_C = np.array([c for c in range(4) for d in range(c, 4)])
_PAIR_D = np.array([d for c in range(4) for d in range(c, 4)])


class FlatConstants(NamedTuple):
    """The parts of :func:`flat_coordinates` that do not depend on the flat.

    Build with :func:`flat_constants`; pass to :func:`flat_coordinates` when
    it is called many times on the same vertices (as the ALS sweeps do).

    Attributes
    ----------
    vbT : (4, N) float array
        ``vb`` transposed (contiguous).
    vvT : (10, N) float array
        ``vbar_ic vbar_id`` for the pairs ``c <= d`` (``_PAIR_C``, ``_PAIR_D``).
    yy : (N,) float array
        ``||y_i||^2``.
    """

    vbT: np.ndarray
    vvT: np.ndarray
    yy: np.ndarray


def flat_constants(vb, Y):
    """Per-vertex constants of the closest-flat kernels.

    Parameters
    ----------
    vb : (N, 4) float array
        Homogeneous rest positions.
    Y : (N, 3P) float array

    Returns
    -------
    FlatConstants
    """
    vbT = np.ascontiguousarray(vb.T, dtype=float)
    return FlatConstants(vbT, vbT[_PAIR_C] * vbT[_PAIR_D], np.einsum("nr,nr->n", Y, Y))


#: the flat back-ends' default ``principal_rtol``: directions of the data may be dropped
#: while the energy they hold is at most this fraction of the start's energy
PRINCIPAL_RTOL = 1e-9
#: a solve on principal coordinates goes on with the full data once the dropped energy is
#: more than this fraction of the energy reached (below, it moves E_RMS by at most half of
#: that, relatively, and the optimality measure by at most that)
PRINCIPAL_ACCEPT = 1e-7


class PrincipalCoordinates(NamedTuple):
    """The deformed positions in the leading directions of their row space.

    Build with :func:`principal_coordinates`. ``U`` (3P, r) has orthonormal
    columns; the closest-flat energy of a lifted flat is the reduced energy
    plus ``tail`` (see :func:`principal_coordinates`).

    Attributes
    ----------
    U : (3P, r) float array
    Y : (N, r) float array
        ``Y U``.
    tail : float
        ``||Y - Y U U^T||_F^2``, the energy no flat in ``span(U)`` can explain.
    """

    U: np.ndarray
    Y: np.ndarray
    tail: float

    def reduce(self, W):
        """``(U^T (x) I_4) W``: the flat (12P, H) in the reduced rows (4r, H)."""
        H = W.shape[1]
        return (self.U.T @ W.reshape(-1, 4 * H)).reshape(-1, H)

    def lift(self, W):
        """``(U (x) I_4) W``: a reduced flat (4r, H) as a flat (12P, H)."""
        H = W.shape[1]
        return (self.U @ W.reshape(-1, 4 * H)).reshape(-1, H)


def principal_coordinates(Y, max_tail, min_rank=1, basis=None):
    r"""The closest-flat data in the fewest leading directions that lose at most ``max_tail``.

    With ``U`` the leading eigenvectors of ``Y^T Y`` (3P, 3P) and ``G = U
    G_r`` (the flat's rows in ``span(U)``), vertex ``i``'s residual splits
    into ``G_r K_i - U^T y_i`` and ``-(I - U U^T) y_i``, the second
    independent of ``z_i``; so the optimal coordinates are the same and

    .. math:: E(U G_r) = E_r(G_r) + \|Y (I - U U^T)\|_F^2 ,

    where ``E_r`` is the energy of the data ``Y U`` (N, r). ``r`` is the
    smallest rank with that tail at most ``max_tail``, and at least
    ``min_rank``; a flat solver can then work on 4r instead of 12P rows. It
    pays when the poses are correlated (a periodic gait, a long sequence);
    the flat back-ends take ``max_tail`` as a small fraction of their
    start's energy (``principal_rtol``) and ``min_rank`` as H, so that the
    reduced flat keeps H independent rows in every homogeneous column (its
    chart needs H - 1 of them).

    Parameters
    ----------
    Y : (N, 3P) float array
    max_tail : float
        Largest energy left unexplained; 0 (or not finite) for no reduction.
    min_rank : int
        Fewest directions kept.
    basis : tuple, optional
        :func:`principal_basis` of ``Y``, when already computed.

    Returns
    -------
    PrincipalCoordinates or None
        None when no direction can be dropped.
    """
    D = Y.shape[1]
    if D <= max(int(min_rank), 1) or not (np.isfinite(max_tail) and max_tail > 0):
        return None
    basis = principal_basis(Y) if basis is None else basis
    r = principal_rank(basis[0], max_tail, min_rank)
    return None if r >= D else principal_coordinates_of_rank(Y, basis, r)


def principal_coordinates_of_rank(Y, basis, r):
    """:class:`PrincipalCoordinates` of ``Y`` (N, 3P) on its ``r`` leading directions, from
    its :func:`principal_basis`."""
    lam, V = basis
    D = lam.shape[0]
    U = np.ascontiguousarray(V[:, D - r:][:, ::-1])
    return PrincipalCoordinates(U, Y @ U, float(np.maximum(lam[:D - r], 0.0).sum()))


def principal_basis(Y):
    """Eigenvalues (ascending, (3P,)) and eigenvectors ((3P, 3P), columns) of ``Y^T Y``."""
    return np.linalg.eigh(Y.T @ Y)


def principal_rank(lam, max_tail, min_rank=1):
    """The rank :func:`principal_coordinates` keeps: the fewest leading directions (at
    least ``min_rank``) whose complement holds at most ``max_tail`` of the eigenvalues
    ``lam`` (ascending); ``len(lam)`` when none can be dropped."""
    D = lam.shape[0]
    if not (np.isfinite(max_tail) and max_tail > 0):
        return D
    tails = np.cumsum(np.maximum(lam, 0.0))  # tails[j]: energy of the j+1 smallest directions
    dropped = min(int(np.searchsorted(tails, max_tail, side="right")), D - max(int(min_rank), 1))
    return D - max(dropped, 0)


@functools.lru_cache(maxsize=None)
def _packed_layout(n):
    """Column-packed lower triangle of an n x n matrix.

    Column ``j`` (rows ``j..n-1``) is stored in entries ``off[j]:off[j+1]``.

    Returns
    -------
    off : (n+1,) int array
    rows, cols : (n(n+1)/2,) int arrays
        Row and column of each packed entry.
    """
    off = np.zeros(n + 1, dtype=np.intp)
    off[1:] = np.cumsum(np.arange(n, 0, -1))
    cols = np.repeat(np.arange(n), np.arange(n, 0, -1))
    rows = np.arange(off[n]) - off[cols] + cols
    for a in (off, rows, cols):
        a.flags.writeable = False
    return off, rows, cols


def _augmented_gram(W, vb, Y, constants=None):
    r"""Column-packed augmented Gram matrices ``[[M_i^T M_i, M_i^T r_i], [r_i^T M_i, ||r_i||^2]]``.

    With ``W = [p, B]`` split over the homogeneous column ``c`` into ``p_c``
    (3P,) and ``B_c`` (3P, H-1), ``M_i = sum_c vbar_ic B_c`` and ``r_i =
    sum_c vbar_ic p_c - y_i``. The (H x H) matrix of vertex ``i`` is that of
    ``[M_i, r_i]`` (unknowns first, the point last):

    .. math:: [M_i, r_i]^T [M_i, r_i] = \sum_{c \le d} \bar v_{ic} \bar v_{id} \, S_{cd}
              - \mathrm{sym}\Big(\sum_c \bar v_{ic} [B_c, p_c]^T y_i \, e_H^T\Big)
              + \|y_i\|^2 e_H e_H^T,

    with ``S_cc = [B_c, p_c]^T [B_c, p_c]``, ``S_cd = [B_c, p_c]^T [B_d, p_d]``
    plus its transpose for ``c < d`` and ``sym(X) = X + X^T``: one product of
    a (H(H+1)/2, 10) coefficient matrix with the (10, N) distinct entries of
    ``vbar vbar^T`` for the quadratic part and one (4H, 3P) x (3P, N)
    product for the linear part, instead of N (3P x H) matrices.

    Parameters
    ----------
    W : (12P, H) float array
        ``[p, B]``.
    vb : (N, 4) float array
    Y : (N, 3P) float array
    constants : FlatConstants, optional
        :func:`flat_constants` of ``vb``, ``Y`` (computed when omitted).

    Returns
    -------
    (H(H+1)/2 + 1, N) float array
        Column-packed lower triangles (:func:`_packed_layout` of ``H``), then a
        last row holding ``trace(M_i^T M_i)``.
    """
    if constants is None:
        constants = flat_constants(vb, Y)
    coef, lin = _gram_parts(W, Y, constants)
    H = W.shape[1]
    off = _packed_layout(H)[0]
    Ap = coef @ constants.vvT
    Ap[off[1:] - 1] -= lin  # the last row of each column: (H-1, j)
    Ap[off[H] - 1] += constants.yy
    return Ap


def _gram_parts(W, Y, constants):
    """The two parts of :func:`_augmented_gram`: ``coef`` (H(H+1)/2 + 1, 10), whose
    product with ``vvT`` is the quadratic part (and the trace row), and ``lin`` (H, N),
    the linear part to subtract from the last row of each packed column."""
    coef, F = _gram_coef(W)
    return coef, _gram_lin(F, Y, constants.vbT)


def _gram_coef(W):
    """``coef`` of :func:`_gram_parts` (from ``W`` alone) and ``F`` (3P, 4H), the columns
    of ``W`` reordered to ``[B_c, p_c]`` for each homogeneous column ``c``: what
    :func:`_gram_lin` needs."""
    H = W.shape[1]
    k = H - 1
    off, rows, cols = _packed_layout(H)
    T = off[H]
    # columns reordered to [B, p]: F[r, c*H + h]
    Wt = W.reshape(-1, 4, H)
    F = np.concatenate((Wt[:, :, 1:], Wt[:, :, :1]), axis=2).reshape(-1, 4 * H)
    Q = (F.T @ F).reshape(4, H, 4, H)  # Q[c, h, d, g] = [B_c, p_c]^T [B_d, p_d]
    coef = np.empty((T + 1, 10))
    coef[:T] = (Q + Q.transpose(2, 1, 0, 3))[_PAIR_C, rows[:, None], _PAIR_D, cols[:, None]]
    coef[:T, _PAIR_C == _PAIR_D] *= 0.5
    coef[T] = coef[off[:k]].sum(axis=0)  # trace of the M^T M block
    return coef, F


def _gram_lin(F, Y, vbT):
    """``lin`` (H, N) of :func:`_gram_parts` from ``F`` (3P, 4H) of :func:`_gram_coef`,
    ``Y`` (N, 3P) and ``vbT`` (4, N): ``sum_c vbar_ic [B_c, p_c]^T y_i``, its last row
    doubled."""
    H = F.shape[1] // 4
    X = F.T @ Y.T  # (4H, N): [B_c, p_c]^T y_i
    lin = X[:H] * vbT[0]
    for c in range(1, 4):
        lin += X[c * H:(c + 1) * H] * vbT[c]
    lin[H - 1] *= 2.0
    return lin


def _gram_schur_solve(W, vb, Y, constants, ridge, coef=None):
    """:func:`_packed_schur_solve` of :func:`_augmented_gram` with ``delta = ridge trace
    + 1e-300``: rows ``[1, x, 1]`` (H+1, N) and the Schur complements (N,).

    The compiled kernel builds each vertex's matrix where it is eliminated, a block of
    vertices at a time, so the (H(H+1)/2, N) array is never written; numpy's path forms
    it and calls :func:`_packed_schur_solve`. ``coef``: the pair ``(coef, F)`` that
    :func:`_gram_coef` returns for ``W``, when already computed (for several parts of the
    vertices; the numpy path does not use it).
    """
    if constants is None:
        constants = flat_constants(vb, Y)
    H = W.shape[1]
    lib = _compiled_kernels()
    if lib is None:
        Ap = _augmented_gram(W, vb, Y, constants)
        return _packed_schur_solve(Ap[:-1], H, ridge * Ap[-1] + 1e-300)
    import ctypes

    coef, F = _gram_coef(W) if coef is None else coef
    lin = _gram_lin(F, Y, constants.vbT)
    N = constants.vbT.shape[1]
    vvT = np.ascontiguousarray(constants.vvT, dtype=np.float64)
    yy = np.ascontiguousarray(constants.yy, dtype=np.float64)
    ones_x_one, e = np.empty((H + 1, N)), np.empty(N)
    if lib.hsis_gram_schur_solve(*(ctypes.c_void_p(a.ctypes.data) for a in (coef, vvT, lin, yy)),
                                 N, H, float(ridge), ctypes.c_void_p(ones_x_one.ctypes.data),
                                 ctypes.c_void_p(e.ctypes.data)) < 0:
        raise MemoryError("closest flat: the kernel could not allocate its work arrays")
    return ones_x_one, e


def _compiled_kernels():
    """The C kernel library (:func:`hsis_nlp.stages.kernels.available`), or None."""
    from .stages import kernels

    return kernels.available()


def _packed_schur_solve(Ap, n, delta):
    r"""In-place batched Cholesky elimination of the first ``n-1`` pivots of packed SPD matrices.

    Each column of ``Ap`` holds the column-packed lower triangle of
    ``[[A, b], [b^T, c]]`` (``A`` (n-1) x (n-1)); ``A + delta I`` is
    factored as ``L L^T`` with one vector operation over the batch per
    matrix column pair, then

    .. math:: x = -(A + \delta I)^{-1} b, \qquad s = c - b^T (A + \delta I)^{-1} b

    (``s`` is the Schur complement left in the last entry). In exact
    arithmetic every pivot of ``A + delta I`` is at least ``delta`` when ``A``
    is positive semi-definite; pivots below ``delta / 2`` (round-off of a
    singular ``A``) are raised to ``delta / 2``, so the factorisation never
    fails. The compiled kernel (``stages/kernels.c``) does the same per
    vertex when it can be had; numpy's batched loop otherwise.

    Parameters
    ----------
    Ap : (n(n+1)/2, N) float array
        Packed matrices (:func:`_packed_layout` of ``n``); overwritten with
        the factor.
    n : int
        Size of the augmented matrices (>= 1).
    delta : (N,) float array
        Positive ridge added to the diagonal of each ``A``.

    Returns
    -------
    ones_x_one : (n+1, N) float array
        Ones in rows 0 and ``n``, ``x`` in rows ``1..n-1`` (so that rows
        ``0..n-1`` are the coefficients ``[1, z]`` of a flat and rows
        ``1..n`` serve the back substitution).
    s : (N,) float array
        View of the Schur complements in ``Ap``.
    """
    off = _packed_layout(n)[0]
    N = Ap.shape[1]
    lib = _compiled_kernels()
    if (lib is not None and Ap.dtype == np.float64 and Ap.flags.c_contiguous
            and Ap.flags.writeable):
        import ctypes

        delta = np.ascontiguousarray(np.broadcast_to(delta, (N,)), dtype=np.float64)
        ones_x_one = np.empty((n + 1, N))
        if lib.hsis_packed_schur_solve(ctypes.c_void_p(Ap.ctypes.data), N, n,
                                       ctypes.c_void_p(delta.ctypes.data),
                                       ctypes.c_void_p(ones_x_one.ctypes.data)) < 0:
            raise MemoryError("closest flat: the kernel could not allocate its work arrays")
        return ones_x_one, Ap[off[n] - 1]
    floor = 0.5 * delta
    tmp = np.empty((max(n - 1, 1), N))
    for j in range(n - 1):
        col = Ap[off[j]:off[j + 1]]
        d = col[0]
        d += delta
        np.maximum(d, floor, out=d)
        np.sqrt(d, out=d)
        col[1:] *= 1.0 / d
        for m in range(j + 1, n):  # trailing update, one packed column at a time
            t = np.multiply(col[m - j], col[m - j:], out=tmp[:n - m])
            np.subtract(Ap[off[m]:off[m + 1]], t, out=Ap[off[m]:off[m + 1]])
    # L^T x = -w, w = L^{-1} b being the last row of the factor: with xs[n-1] = 1,
    # x_j = -(L[j+1:, j] . xs[j+1:]) / L[j, j]
    ones_x_one = np.empty((n + 1, N))
    ones_x_one[0] = ones_x_one[n] = 1.0
    xs = ones_x_one[1:]
    for j in range(n - 2, -1, -1):
        col = Ap[off[j]:off[j + 1]]
        np.einsum("in,in->n", col[1:], xs[j + 1:], out=xs[j])
        np.divide(xs[j], col[0], out=xs[j])
        np.negative(xs[j], out=xs[j])
    return ones_x_one, Ap[off[n] - 1]


def spd_solve(A, b, ridge=0.0):
    """Batched solve of symmetric positive (semi-)definite systems by Cholesky.

    ``x_i = (A_i + (ridge trace(A_i) + 1e-300) I)^{-1} b_i`` by
    :func:`_packed_schur_solve`, only the lower triangles of the ``A_i``
    being read. The flat kernels build the packed matrices directly; this
    dense entry point (packing costs as much as the solve) is for other
    callers and tests.

    Parameters
    ----------
    A : (N, k, k) float array
    b : (N, k) float array
    ridge : float

    Returns
    -------
    (N, k) float array
    """
    N, k = b.shape
    off, rows, cols = _packed_layout(k + 1)
    Ap = np.zeros((off[k + 1], N))
    inner = rows < k
    Ap[inner] = A[:, rows[inner], cols[inner]].T
    Ap[off[1:k + 1] - 1] = -b.T
    delta = ridge * np.trace(A, axis1=1, axis2=2) + 1e-300
    return _packed_schur_solve(Ap, k + 1, delta)[0][1:k + 1].T.copy()


def _gram_terms(W, vb, Y, constants=None):
    r"""Per-vertex ``M_i^T M_i`` (N, H-1, H-1), ``M_i^T r_i`` (N, H-1) and ``||r_i||^2`` (N,).

    Dense form of :func:`_augmented_gram` (the notation is there), without
    forming ``V_i W``; for inspection and tests, the kernels use the
    packed form.
    """
    H = W.shape[1]
    off, rows, cols = _packed_layout(H)
    Ap = _augmented_gram(W, vb, Y, constants)[:off[H]]
    G = np.empty((vb.shape[0], H, H))
    G[:, rows, cols] = Ap.T
    G[:, cols, rows] = Ap.T
    return G[:, :-1, :-1], G[:, -1, :-1], G[:, -1, -1].copy()


def orthonormal_gauge(W):
    r"""The same flat with an orthonormal basis: ``[p', Q]`` with ``B = Q R``, ``p' = p - Q c``.

    ``p + B z = p' + Q z'`` for ``z' = R z + c``, ``c = Q^T p``. The Gram
    matrices of the flat kernels square the conditioning of ``B``, and their
    energies (a Schur complement) lose about ``cond(B)^2`` in relative
    precision (a measured case is in TUNING.md).

    Parameters
    ----------
    W : (12P, H) float array
        ``[p, B]``.

    Returns
    -------
    Wq : (12P, H) float array
        ``[p', Q]``.
    R : (H-1, H-1) float array
        Upper triangular.
    c : (H-1,) float array
    """
    Q, R = np.linalg.qr(W[:, 1:])
    c = Q.T @ W[:, 0]
    return np.column_stack([W[:, 0] - Q @ c, Q]), R, c


def _flat_solve(W, vb, Y, ridge=1e-12, constants=None):
    """:func:`flat_coordinates` as rows ``[1, z, 1]`` (H+1, N) and the energies (N,).

    Solved in the orthonormal gauge of :func:`orthonormal_gauge` (then ``z =
    R^{-1} (z' - c)``), so that the result does not depend on how well the
    caller's basis is conditioned; a rank-deficient ``B`` is used as given.
    """
    (rows,), (energy,) = _in_orthonormal_gauge(
        W, lambda Wg: tuple([a] for a in _gram_schur_solve(Wg, vb, Y, constants, ridge)))
    return rows, energy


def _in_orthonormal_gauge(W, solve):
    """``solve(W')`` (lists of rows ``[1, z', 1]`` (H+1, N_j) and of energies (N_j,)) at
    the orthonormal gauge ``W'`` of ``W`` (:func:`orthonormal_gauge`), the rows brought
    back to ``W``'s gauge in place (``z = R^{-1} (z' - c)``) and the energies clipped
    at 0; a rank-deficient ``B`` is solved as given."""
    H = W.shape[1]
    Wq, R, c = orthonormal_gauge(W)
    d = np.abs(np.diag(R))
    gauge = H > 1 and d.min() > 1e-12 * max(d.max(), 1e-300)
    rows, energies = solve(Wq if gauge else W)
    if gauge:
        # R^{-1} as a matrix product: the triangular solves' call overhead is larger
        # (called hundreds of times per flat stage; TUNING.md)
        Rinv = np.linalg.inv(R)
        for r in rows:
            zq = r[1:H]
            zq -= c[:, None]
            r[1:H] = Rinv @ zq
    return rows, [np.maximum(e, 0.0) for e in energies]


def flat_coordinates(W, vb, Y, ridge=1e-12, constants=None):
    r"""Closest point of each vertex flat on the flat ``{p + B z}``, ``W = [p, B]``.

    .. math:: z_i = -(M_i^T M_i + \delta_i I)^{-1} M_i^T (V_i p - y_i), \quad M_i = V_i B,
    .. math:: e_i = \| V_i (p + B z_i) - y_i \|^2 = \|r_i\|^2 + z_i^T M_i^T r_i

    with ``delta_i = ridge trace(M_i^T M_i) + 1e-300``, by a batched Cholesky
    elimination of the augmented Gram matrices of ``[M_i, r_i]``
    (:func:`_augmented_gram`), ``e_i`` being its Schur complement.

    Parameters
    ----------
    W : (12P, H) float array
        ``[p, B]``.
    vb : (N, 4) float array
    Y : (N, 3P) float array
    ridge : float
        Relative ridge on each ``M_i^T M_i``.
    constants : FlatConstants, optional
        :func:`flat_constants` of ``vb``, ``Y``, when calling this often on
        the same vertices.

    Returns
    -------
    z : (N, H-1) float array
    energy : (N,) float array
        ``e_i`` (from Gram matrices: accurate to about 1e-15 of ``||y_i||^2``;
        use :func:`reconstruct` for exact residuals).
    """
    H = W.shape[1]
    ones_z_one, energy = _flat_solve(W, vb, Y, ridge, constants)
    return np.ascontiguousarray(ones_z_one[1:H].T), energy


def _handles_from_rows(CT, vbT, Y, ridge=1e-12):
    """:func:`handles_given_coefficients` from ``C^T`` (H, N) and ``vb^T`` (4, N)."""
    return _handles_from_normal(*_normal_terms(_kron_rows(vbT, CT), Y), ridge)


def _kron_rows(vbT, CT):
    """``K`` (4H, N) whose column ``i`` is ``K_i = vbar_i (x) c_i``, from ``vb^T`` (4, N)
    and ``C^T`` (H, N)."""
    return (vbT[:, None, :] * CT[None]).reshape(4 * CT.shape[0], CT.shape[1])


def _normal_terms(K, Y):
    """The ALS normal matrix ``S = K K^T`` (4H, 4H) and ``K Y`` (4H, 3P) of ``K`` (4H, N)
    (:func:`_kron_rows`) and ``Y`` (N, 3P)."""
    return K @ K.T, K @ Y


def _handles_from_normal(S, KY, ridge=1e-12):
    """The flat ``W`` (12P, H) whose ``G^T = S^{-1} K Y`` for the ALS normal matrix ``S``
    (4H, 4H), ridged in place by ``ridge`` times its mean diagonal, and ``K Y`` (4H, 3P)."""
    n = S.shape[0]
    S.flat[::n + 1] += ridge * np.trace(S) / n
    Gt = np.linalg.solve(S, KY)  # (4H, 3P)
    return np.ascontiguousarray(Gt.T).reshape(-1, n // 4)


def handles_given_coefficients(C, vb, Y, ridge=1e-12):
    """Least-squares ``W`` for fixed per-vertex coefficients.

    .. math:: \\min_W \\sum_i \\| V_i W c_i - y_i \\|^2, \\quad
              K_i = \\bar v_i \\otimes c_i, \\quad
              G^T = (\\textstyle\\sum_i K_i K_i^T)^{-1} \\sum_i K_i y_i^T

    Parameters
    ----------
    C : (N, H) float array
        Coefficients ``c_i`` (weights, or ``[1, z_i]`` for a flat).
    vb : (N, 4) float array
    Y : (N, 3P) float array

    Returns
    -------
    (12P, H) float array
    """
    return _handles_from_rows(np.ascontiguousarray(C.T, dtype=float),
                              np.ascontiguousarray(vb.T, dtype=float), Y, ridge)


#: bytes of the (n, 3P, H) per-vertex matrices that the kernels below form at a time
BLOCK_BYTES = 32 * 2 ** 20


def vertex_blocks(N, per_vertex_bytes, block_bytes=None):
    """Slices of ``range(N)`` whose per-vertex arrays stay within ``block_bytes``.

    Parameters
    ----------
    N : int
    per_vertex_bytes : int
        Bytes one vertex needs.
    block_bytes : int, optional
        Default :data:`BLOCK_BYTES`.

    Returns
    -------
    list of slice
    """
    n = max(1, int((block_bytes or BLOCK_BYTES) // max(int(per_vertex_bytes), 1)))
    return [slice(a, min(a + n, N)) for a in range(0, N, n)] or [slice(0, 0)]


def reconstruct(W, C, vb):
    """``V_i W c_i`` for every vertex: (N, 3P) float array.

    .. math:: V_i W c_i = G (\\bar v_i \\otimes c_i), \\qquad
              G_{r,\\,cH+h} = W_{4r+c,\\,h}

    one product with the rows ``K_i = vbar_i (x) c_i`` (:func:`_kron_rows`), a
    block of vertices at a time (:func:`vertex_blocks`); no per-vertex (3P, H)
    matrix :func:`vertex_matrices` would form is held.

    Parameters
    ----------
    W : (12P, H) float array
    C : (N, H) float array
    vb : (N, 4) float array
    """
    N, H = C.shape
    if W.shape[1] != H or W.shape[0] % 4 or vb.shape != (N, 4):
        raise ValueError(f"reconstruct: W {W.shape}, C {C.shape} and vb {vb.shape} do not "
                         "fit (12P, H), (N, H) and (N, 4)")
    G = W.reshape(-1, 4 * H)  # (3P, 4H): G[r, c H + h] = W[4 r + c, h]
    out = np.empty((N, G.shape[0]))
    for b in vertex_blocks(N, 8 * 4 * H):
        np.matmul(_kron_rows(vb[b].T, C[b].T).T, G.T, out=out[b])
    return out


def lbs_grams(X, vb, Y):
    r"""Per-vertex normal equations of the weights: ``Q_i = G_i^T G_i``, ``q_i = G_i^T y_i``.

    ``G_i = V_i X`` is never formed: with ``W = [0, X]`` the augmented Gram
    matrix of :func:`_augmented_gram` is ``[[Q_i, -q_i], [-q_i^T, ||y_i||^2]]``
    (O(N H^2) memory instead of O(N P H)). ``Q`` and ``q`` are views of
    batch-last arrays (``np.moveaxis(Q, 0, -1)`` is the contiguous (H, H, N)
    storage, ``q.T`` the (H, N) one), the layout of the batched weight solvers.

    Parameters
    ----------
    X : (12P, H) float array
        Handle points.
    vb : (N, 4) float array
    Y : (N, 3P) float array

    Returns
    -------
    Q : (N, H, H) float array
    q : (N, H) float array
    yy : (N,) float array
    """
    H = X.shape[1]
    W = np.column_stack([np.zeros(X.shape[0]), X])
    Ap = _augmented_gram(W, vb, Y)
    full, last, corner = _gram_rows(H)
    QT = Ap[full].reshape(H, H, -1)
    qT = Ap[last]
    np.negative(qT, out=qT)
    return np.moveaxis(QT, -1, 0), qT.T, Ap[corner].copy()


@functools.lru_cache(maxsize=None)
def _gram_rows(H):
    """Rows of the packed augmented Gram (:func:`_packed_layout` of ``H + 1``) holding
    ``Q`` (all H x H entries, row-major), ``-q`` and ``||y||^2``."""
    off, rows, cols = _packed_layout(H + 1)
    at = np.empty((H + 1, H + 1), dtype=np.intp)
    at[rows, cols] = np.arange(off[H + 1])
    at[cols, rows] = np.arange(off[H + 1])
    full, last = at[:H, :H].ravel(), at[H, :H].copy()
    for a in (full, last):
        a.flags.writeable = False
    return full, last, int(at[H, H])


def flat_energy(W, vb, Y, constants=None, ridge=1e-12):
    """``E(p, B) = sum_i min_z ||V_i (p + B z) - y_i||^2`` (float).

    ``constants`` and ``ridge`` as in :func:`flat_coordinates`.
    """
    return float(_flat_solve(W, vb, Y, ridge, constants)[1].sum())
