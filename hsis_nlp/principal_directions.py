"""Weighted mean and leading principal directions of many rows, a block at a time.

The weighted PCA of the per-vertex transformations (the start of the closest
flat) needs the weighted mean ``p`` and the ``k`` leading right singular
vectors of the weighted, centred rows

.. math:: X_c = \\Omega^{1/2} (X - \\mathbf 1 p^T), \\qquad
          p = \\frac{\\sum_i \\omega_i x_i}{\\sum_i \\omega_i},

not the whole singular value decomposition of the (N, D) array. They are the
leading eigenvectors of the smaller of the two Gram matrices:

* ``covariance`` (N >= D): :math:`C = X_c^T X_c = \\sum_b X_{c,b}^T X_{c,b}`,
  (D, D), accumulated over blocks of rows (``dsyrk``, upper triangle);
* ``gram`` (N < D): :math:`K = X_c X_c^T = \\sum_c X_c[:, c] X_c[:, c]^T`,
  (N, N), over blocks of columns; then :math:`b_j = X_c^T u_j / \\sqrt{\\lambda_j}`;

then only the ``k`` largest eigenpairs (Lanczos, or LAPACK's ``syevr`` for a
small matrix). No centred copy
of ``X`` is formed: each block is centred and weighted when it is used.
``svd`` is the reference (the full thin SVD of the centred copy).

Where that Gram matrix would cost much (:data:`SUBSPACE_MIN_WORK`), ``auto``
finds the same directions without it, by block subspace iteration with a
Rayleigh-Ritz step on ``b = k + p`` vectors: ``Q <- orth(X_c^T X_c Q)``,
each step two products of ``X_c`` with ``b`` columns (``X_c Q =
sqrt(omega) (X Q - 1 p^T Q)``, ``X_c^T Z = X^T sqrt(omega) Z - p 1^T
sqrt(omega) Z``), until every wanted Ritz pair's residual
``||C v - lambda v||`` is at most ``SUBSPACE_TOL lambda_1``; the smaller
Gram matrix (``covariance`` or ``gram``) when it does not get there in
``SUBSPACE_MAX_ITER`` steps, or when the largest residual has not halved
in ``SUBSPACE_STALL`` steps. Its directions agree with the Gram matrix's to
about ``SUBSPACE_TOL`` over the relative gap after the k-th eigenvalue:
more than rounding, and plenty for the flat's start.

Each direction's sign is fixed (its entry of largest magnitude positive), so
that every method returns the same basis when the leading singular values are
distinct.
"""

import contextlib

import numpy as np
import scipy.linalg
import scipy.sparse.linalg
from scipy.linalg.blas import dsymv, dsyrk

from .bilinear import vertex_blocks
from .errors import HsisError
from .threads import _blas_controllers, blas_threads

#: methods of :func:`principal_directions`
METHODS = ("auto", "covariance", "gram", "subspace", "svd")

#: ``auto`` takes the subspace iteration from this many multiply-adds of the Gram matrix
#: (N D min(N, D)) on, when min(N, D) is at least SUBSPACE_MIN_RATIO blocks (a Gram
#: matrix's cost grows with min(N, D), the iteration's with its block); the block has
#: k + max(SUBSPACE_MIN_EXTRA, k) vectors, its steps stop at a relative residual of
#: SUBSPACE_TOL or after SUBSPACE_MAX_ITER (see TUNING.md)
SUBSPACE_MIN_WORK, SUBSPACE_MIN_RATIO = 1e11, 100
SUBSPACE_MIN_EXTRA, SUBSPACE_TOL, SUBSPACE_MAX_ITER = 20, 1e-12, 60
#: steps in which the largest residual must halve, else the Gram matrix (a residual stuck at
#: its rounding floor, or a spectrum too flat to separate the k-th direction in time)
SUBSPACE_STALL = 8

#: Lanczos instead of a dense eigensolver for a Gram matrix of at least this size
#: and at most 1/LANCZOS_MIN_RATIO of its eigenpairs wanted (see TUNING.md)
LANCZOS_MIN_SIZE = 1000
LANCZOS_MIN_RATIO = 4

#: bytes of the centred block (rows or columns of X) formed at a time
BLOCK_BYTES = 32 * 2 ** 20

#: BLAS threads (at least these, at most one per core, never fewer than the caller's) for a
#: Gram matrix of at least THREADED_MIN_WORK multiply-adds (N D min(N, D)): one large
#: product and its eigenpairs, with no compiled OpenMP loop beside them (see TUNING.md);
#: smaller ones keep the caller's thread count
THREADS, THREADED_MIN_WORK = 2, 1e10


def _blocks(n, per_item_bytes, block_bytes):
    """Slices of ``range(n)`` (rows or columns) within ``block_bytes`` (default :data:`BLOCK_BYTES`)."""
    return vertex_blocks(n, per_item_bytes, block_bytes or BLOCK_BYTES)


def _fixed_signs(V):
    """Flip each column of V (D, k) so that its entry of largest magnitude is positive."""
    if V.size == 0:
        return V
    idx = np.argmax(np.abs(V), axis=0)
    s = np.sign(V[idx, np.arange(V.shape[1])])
    s[s == 0] = 1.0
    return V * s


def _top_eigenvectors(S, k):
    """The k largest eigenpairs of the symmetric S (upper triangle read), largest first.

    Lanczos (ARPACK, to machine precision, a fixed start vector) with products
    by ``dsymv`` when S is large and k small next to it; LAPACK's ``syevr`` for
    the k wanted pairs otherwise, or when Lanczos does not converge.
    """
    n = S.shape[0]
    if n >= LANCZOS_MIN_SIZE and k <= n // LANCZOS_MIN_RATIO:
        op = scipy.sparse.linalg.LinearOperator(
            (n, n), matvec=lambda v: dsymv(1.0, S, np.asarray(v, dtype=float).ravel(), lower=0),
            dtype=float)
        try:
            lam, U = scipy.sparse.linalg.eigsh(op, k=k, which="LA", v0=np.ones(n), tol=0.0)
        except scipy.sparse.linalg.ArpackError:
            pass
        else:
            order = np.argsort(lam)[::-1]
            return lam[order], U[:, order]
    # S is symmetric: S.T is the same matrix, Fortran-ordered when S is C-ordered
    lam, U = scipy.linalg.eigh(S, lower=False, subset_by_index=[n - k, n - 1],
                               driver="evr", overwrite_a=True, check_finite=False)
    return lam[::-1], U[:, ::-1]


def choose_method(n_rows, n_cols, k=1):
    """The method of ``principal_directions(method="auto")``.

    Parameters
    ----------
    n_rows, n_cols : int
        The shape (N, D) of the rows.
    k : int
        Directions wanted.

    Returns
    -------
    str
        ``"covariance"`` when ``n_rows >= n_cols``, else ``"gram"`` (the
        smaller eigenproblem); ``"subspace"`` instead where that Gram matrix
        costs at least :data:`SUBSPACE_MIN_WORK` multiply-adds and
        ``min(n_rows, n_cols)`` is at least :data:`SUBSPACE_MIN_RATIO` times
        the iteration's block of ``k`` wanted and extra vectors.
    """
    n_rows, n_cols, k = int(n_rows), int(n_cols), int(k)
    small = min(n_rows, n_cols)
    if (float(n_rows) * n_cols * small >= SUBSPACE_MIN_WORK
            and small >= SUBSPACE_MIN_RATIO * _block_size(k)):
        return "subspace"
    return "covariance" if n_rows >= n_cols else "gram"


def _block_size(k):
    """Vectors of the subspace iteration's block for ``k`` wanted directions."""
    return k + max(SUBSPACE_MIN_EXTRA, k)


def principal_directions(x, k, weights=None, method="auto", block_bytes=None):
    """Weighted mean and ``k`` leading principal directions of the rows of ``x``.

    Parameters
    ----------
    x : (N, D) float array
        Rows (e.g. per-vertex transformations, D = 12P). Not modified, not copied.
    k : int
        Number of directions, ``0 <= k <= min(N - 1, D)``.
    weights : (N,) float array, optional
        Non-negative row weights :math:`\\omega_i` (not all zero); default equal.
    method : {"auto", "covariance", "gram", "subspace", "svd"}
        ``auto`` is :func:`choose_method`; ``subspace`` the block subspace
        iteration of the module docstring; ``svd`` holds the centred (N, D)
        copy and its SVD (the reference, for tests).
    block_bytes : int, optional
        Size of the centred block formed at a time (default :data:`BLOCK_BYTES`).
        The result does not depend on it beyond rounding.

    Returns
    -------
    mean : (D,) float array
        :math:`p`.
    directions : (D, k) float array
        Orthonormal columns, the leading right singular vectors of :math:`X_c`
        in decreasing order of singular value.
    """
    x = np.asarray(x, dtype=float)
    if x.ndim != 2:
        raise HsisError(f"principal directions: x must be a 2-D array, got shape {x.shape}")
    N, D = x.shape
    k = int(k)
    if not 0 <= k <= min(N - 1, D):
        raise HsisError(f"principal directions: k must lie in [0, min(N-1, D)] = "
                        f"[0, {min(N - 1, D)}], got {k}")
    if method not in METHODS:
        raise HsisError(f"principal directions: method must be one of {', '.join(METHODS)}, "
                        f"got {method!r}")
    w = np.ones(N) if weights is None else np.asarray(weights, dtype=float).reshape(-1)
    if w.shape != (N,) or not np.all(np.isfinite(w)) or (w < 0).any() or w.sum() <= 0:
        raise HsisError(f"principal directions: weights must be {N} finite non-negative "
                        "values, not all zero")
    mean = (w @ x) / w.sum()
    if not np.isfinite(mean).all():  # NaN or Inf in x (a NaN stays NaN at weight 0)
        raise HsisError("principal directions: x holds NaN or Inf values (or values too "
                        "large to sum); pass finite rows")
    sw = np.sqrt(w)
    if k == 0:
        return mean, np.zeros((D, 0))
    if method == "auto":
        method = choose_method(N, D, k)
    if method == "svd":
        _, _, vt = np.linalg.svd((x - mean) * sw[:, None], full_matrices=False)
        return mean, _fixed_signs(vt[:k].T)
    large = float(N) * D * min(N, D) >= THREADED_MIN_WORK
    if large:  # at least THREADS (never fewer than the caller runs)
        n = max([THREADS] + [c.get_num_threads() for c in _blas_controllers()])
    with blas_threads(n) if large else contextlib.nullcontext():
        return mean, _directions(x, mean, sw, k, method, block_bytes)


def _directions(x, mean, sw, k, method, block_bytes):
    """:func:`principal_directions`' directions by ``method`` ("covariance", "gram" or
    "subspace")."""
    N, D = x.shape
    if method == "subspace":
        V = _subspace_directions(x, mean, sw, k)
        if V is not None:
            return _fixed_signs(V)
        # not converged: the smaller Gram matrix after all
        method = "covariance" if N >= D else "gram"
    if method == "gram":
        V = _gram_directions(x, mean, sw, k, block_bytes)
        if V is not None:
            return _fixed_signs(V)
        # fewer than k positive eigenvalues: the covariance route gives the same
        # leading directions and an orthonormal completion
    C = np.zeros((D, D), order="F")
    for b in _blocks(N, 8 * D, block_bytes):
        Xb = (x[b] - mean) * sw[b, None]  # (n, D), C-ordered: Xb.T is (D, n) F-ordered
        C = dsyrk(1.0, Xb.T, beta=1.0, c=C, trans=0, lower=0, overwrite_c=1)
    _, V = _top_eigenvectors(C, k)
    return _fixed_signs(V)


def _gram_directions(x, mean, sw, k, block_bytes):
    """Leading directions via the (N, N) Gram matrix; None if it has < k positive eigenvalues."""
    N, D = x.shape
    K = np.zeros((N, N), order="F")
    cols = _blocks(D, 8 * N, block_bytes)
    for c in cols:
        Xc = (x[:, c] - mean[c]) * sw[:, None]  # (N, m) C-ordered: Xc.T is (m, N) F-ordered
        K = dsyrk(1.0, Xc.T, beta=1.0, c=K, trans=1, lower=0, overwrite_c=1)
    lam, U = _top_eigenvectors(K, k)
    if not lam[-1] > 1e3 * np.finfo(float).eps * max(lam[0], 1e-300) * N:
        return None
    V = np.empty((D, k))
    for c in cols:
        Xc = (x[:, c] - mean[c]) * sw[:, None]
        V[c] = Xc.T @ U
    V /= np.sqrt(lam)
    return V


def _subspace_directions(x, mean, sw, k):
    """The ``k`` leading directions by block subspace iteration (module docstring), or None
    when they do not converge within :data:`SUBSPACE_MAX_ITER` steps, when the residual
    stalls (:data:`SUBSPACE_STALL`) or when the rows do not vary.

    Parameters
    ----------
    x : (N, D) float array
    mean : (D,) float array
    sw : (N,) float array
        Square roots of the weights.
    k : int

    Returns
    -------
    (D, k) float array or None
    """
    N, D = x.shape
    b = min(_block_size(k), D)

    def centred(Q):  # X_c Q (N, b)
        return sw[:, None] * (x @ Q - mean @ Q)

    def centred_t(Z):  # X_c^T Z (D, b)
        Zw = sw[:, None] * Z
        return x.T @ Zw - np.outer(mean, Zw.sum(axis=0))

    # a fixed start: the same directions on every run
    Q, _ = np.linalg.qr(np.random.default_rng(0).standard_normal((D, b)))
    history = []  # the largest relative residual of each step
    for _ in range(SUBSPACE_MAX_ITER):
        Z = centred(Q)
        lam, U = np.linalg.eigh(Z.T @ Z)  # Rayleigh-Ritz on span(Q)
        lam, U = lam[::-1], U[:, ::-1]
        if not lam[0] > 0:  # no variance (or not finite): the Gram matrix's answer
            return None
        Q = Q @ U  # Ritz vectors, largest first
        Y = centred_t(Z @ U)  # C Q
        resid = float(np.linalg.norm(Y[:, :k] - Q[:, :k] * lam[:k], axis=0).max()) / lam[0]
        if resid <= SUBSPACE_TOL:
            return Q[:, :k]
        history.append(resid)
        if len(history) > SUBSPACE_STALL and resid > 0.5 * history[-1 - SUBSPACE_STALL]:
            return None
        Q, _ = np.linalg.qr(Y)
    return None
