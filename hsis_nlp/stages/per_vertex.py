"""Stage 1: per-vertex transformations over the one-ring.

For each vertex ``i`` with ring ``R(i) = {i} u N(i)``,

.. math:: x_i = \\arg\\min_x \\sum_{j \\in R(i)} \\| V_j x - y_j \\|^2 ,

which separates into ``3P`` independent 4-unknown least-squares problems that
share one 4x4 normal matrix :math:`G_i = \\sum_{j \\in R(i)} \\bar v_j \\bar v_j^T`.
All vertices are solved at once (batched 4x4 solves, no Python loop).
"""

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from .. import bilinear, threads
from ..bilinear import vertex_blocks


@dataclass
class PerVertexTransforms:
    """Stage-1 result.

    Attributes
    ----------
    x : (N, 12P) float array
        ``x[i, 12p + 4r + c] = T_{i,p}[r, c]``.
    residual : (N,) float array
        RMS residual of the ring fit of each vertex.
    sigma_min : (N,) float array
        Smallest singular value of the ring's centred rest positions (scaled
        by the largest): near 0 means a degenerate (planar or collinear) ring.
    degenerate : (N,) bool array
        Vertices whose ring was enlarged or regularised.
    augmented : (N,) bool array
        Nearly planar rings that got the virtual normal point.
    """

    x: np.ndarray
    residual: np.ndarray
    sigma_min: np.ndarray
    degenerate: np.ndarray
    augmented: np.ndarray = None


def stacked_positions(poses):
    """Stacked deformed positions ``y_i``.

    Parameters
    ----------
    poses : (P, N, 3) float array

    Returns
    -------
    (N, 3P) float array
        ``Y[i, 3p + r] = poses[p, i, r]`` (pose-major, DESIGN.md notation).
    """
    P, N, _ = poses.shape
    return np.ascontiguousarray(np.asarray(poses).transpose(1, 0, 2).reshape(N, 3 * P))


def homogeneous(rest):
    """``vbar_i = [v_i; 1]`` for every vertex: (N, 3) -> (N, 4)."""
    return np.hstack([rest, np.ones((rest.shape[0], 1))])


def _ring_sigma(A, vb):
    """Smallest/largest singular value of each ring's centred rest positions."""
    cnt = np.asarray(A.sum(axis=1)).ravel()
    outer = (vb[:, :, None] * vb[:, None, :]).reshape(len(vb), 16)
    G = (A @ outer).reshape(-1, 4, 4)
    mean = G[:, :3, 3] / cnt[:, None]
    C = G[:, :3, :3] / cnt[:, None, None] - mean[:, :, None] * mean[:, None, :]
    ev = np.linalg.eigvalsh(C)
    ev = np.clip(ev, 0.0, None)
    return G, np.sqrt(ev[:, 0] / np.maximum(ev[:, 2], 1e-300))


def face_incidence(faces, n_vertices):
    """The vertex-face incidence matrix of a triangle mesh.

    Parameters
    ----------
    faces : (F, 3) int array
    n_vertices : int

    Returns
    -------
    (n_vertices, F) scipy CSR matrix
        1 where a vertex is a corner of a face.
    """
    F = faces.shape[0]
    return sp.csr_matrix((np.ones(3 * F), (faces.T.ravel(), np.tile(np.arange(F), 3))),
                         shape=(int(n_vertices), F))


def vertex_normals(positions, faces, incidence=None):
    r"""Area-weighted unit vertex normals.

    .. math:: n_i = \frac{\sum_{f \ni i} (b_f - a_f) \times (c_f - a_f)}
                         {\| \sum_{f \ni i} (b_f - a_f) \times (c_f - a_f) \|}

    Parameters
    ----------
    positions : (..., N, 3) float array
        One or several meshes with the same triangles.
    faces : (F, 3) int array
    incidence : (M, F) sparse matrix, optional
        Rows of :func:`face_incidence` (default: all N): the vertices whose
        normals are wanted. Built once, it serves every pose.

    Returns
    -------
    (..., M, 3) float array
        Zero for vertices in no triangle.
    """
    pos = np.asarray(positions, dtype=float)
    if incidence is None:
        incidence = face_incidence(faces, pos.shape[-2])
    a = pos[..., faces[:, 0], :]
    e1 = pos[..., faces[:, 1], :] - a
    e2 = pos[..., faces[:, 2], :] - a
    # the cross product e1 x e2 (twice the area times the unit normal), component-wise
    fn = np.empty_like(e1)
    for i, j, k in ((0, 1, 2), (1, 2, 0), (2, 0, 1)):
        fn[..., i] = e1[..., j] * e2[..., k] - e1[..., k] * e2[..., j]
    F = faces.shape[0]
    flat = np.moveaxis(fn, -2, 0).reshape(F, -1)
    M = incidence.shape[0]
    vn = np.moveaxis((incidence @ flat).reshape((M,) + fn.shape[:-2] + (3,)), 0, -2)
    norm = np.linalg.norm(vn, axis=-1, keepdims=True)
    return np.divide(vn, norm, out=np.zeros_like(vn), where=norm > 0)


def _blocks_side_by_side(n, per_item_bytes):
    """Blocks of ``range(n)`` (:func:`~hsis_nlp.bilinear.vertex_blocks`) and the threads
    to run them on: with several blocks, blocks smaller by the thread count, so that the
    blocks in flight hold what one block held (one thread when an item alone is more)."""
    blocks = vertex_blocks(n, per_item_bytes)
    n_threads = threads.pool_threads(len(blocks))
    budget = bilinear.BLOCK_BYTES // max(n_threads, 1)
    if n_threads > 1 and per_item_bytes > budget:
        n_threads = 1
    if n_threads > 1:
        blocks = vertex_blocks(n, per_item_bytes, max(budget, 1))
    return blocks, n_threads


def per_vertex_transforms(rest, poses, adjacency, faces=None, degenerate_tol=1e-3,
                          planar_tol=0.1, ridge=1e-13):
    """Best affine transformation per vertex and pose over its one-ring.

    Parameters
    ----------
    rest : (N, 3) float array
        Rest positions (normalised coordinates advised).
    poses : (P, N, 3) float array
        Deformed positions.
    adjacency : (N, N) scipy sparse matrix
        One-ring adjacency (symmetric, no diagonal).
    degenerate_tol : float
        A ring whose relative smallest singular value is below this is
        degenerate; its ring is enlarged to the two-ring and, if still
        degenerate, regularised.
    faces : (F, 3) int array, optional
        Triangles. When given, every nearly planar ring (relative smallest
        singular value below ``planar_tol``; a planar ring does not determine
        how the normal direction moves) gets one virtual point
        ``v_i + l n_i -> v'_{i,p} + l n'_{i,p}``, with ``n`` the rest and
        ``n'`` the deformed vertex normal and ``l`` the ring's RMS radius,
        as in deformation transfer (Sumner and Popovic 2004).
    planar_tol : float
    ridge : float
        Relative Tikhonov term added to every 4x4 normal matrix.

    Returns
    -------
    PerVertexTransforms
    """
    rest = np.asarray(rest, dtype=float)
    poses = np.asarray(poses, dtype=float)
    P, N, _ = poses.shape
    vb = homogeneous(rest)
    Y = stacked_positions(poses)
    A = (sp.csr_matrix(adjacency, dtype=float) + sp.identity(N, format="csr")).tocsr()
    A.data[:] = 1.0
    G, sigma = _ring_sigma(A, vb)
    degenerate = sigma < degenerate_tol
    if degenerate.any():
        # enlarge the ring of the degenerate vertices to their two-ring
        A2 = (A @ A).tocsr()
        A2.data[:] = 1.0
        rows = np.where(degenerate)[0]
        D = sp.diags(degenerate.astype(float))
        A = (A - D @ A + D @ A2).tocsr()
        A.eliminate_zeros()
        A.data[:] = 1.0
        G, sigma2 = _ring_sigma(A, vb)
        sigma = np.where(degenerate, sigma2, sigma)
    # ring sums R_i = sum_j vbar_j y_j^T (N, 4, 3P), one homogeneous coordinate at a time:
    # no second (N, 4, 3P) array for the products
    R = np.empty((N, 4, 3 * P))
    for c in range(4):
        R[:, c, :] = A @ (vb[:, c:c + 1] * Y if c < 3 else Y)  # vbar_i3 = 1
    augmented = np.zeros(N, bool)
    if faces is not None:
        planar = np.where(sigma < planar_tol)[0]
        if planar.size:
            cnt = np.asarray(A.sum(axis=1)).ravel()[planar]
            mean = G[planar, :3, 3] / cnt[:, None]
            rad = np.sqrt(np.maximum(np.trace(G[planar, :3, :3], axis1=1, axis2=2) / cnt
                                     - (mean ** 2).sum(axis=1), 1e-300))
            incidence = face_incidence(faces, N)[planar]  # once for every pose
            n0 = vertex_normals(rest, faces, incidence)
            # (k, P, 3), as the stacked positions, a few poses at a time: the face arrays
            # of all poses at once were the peak of the stage (several (P, F, 3) arrays)
            n1 = np.empty((planar.size, P, 3))

            def normals_block(b):
                n1[:, b] = vertex_normals(poses[b], faces, incidence).transpose(1, 0, 2)

            # side by side, smaller blocks: as the solves below (four (F, 3) arrays a
            # pose in vertex_normals, and the gathers)
            blocks, n_threads = _blocks_side_by_side(P, 8 * 3 * 6 * faces.shape[0])
            threads.side_by_side(normals_block, [(b,) for b in blocks], n_threads)
            vq = homogeneous(rest[planar] + rad[:, None] * n0)
            yq = Y[planar]  # (k, 3P): the planar vertices' y_i, plus l n'_i
            yq += rad[:, None] * n1.reshape(planar.size, 3 * P)
            del n1
            G[planar] += vq[:, :, None] * vq[:, None, :]
            Rq = R[planar]  # gathered and scattered once
            for c in range(4):  # one (k, 3P) product at a time, not (k, 4, 3P) twice
                Rq[:, c, :] += vq[:, c:c + 1] * yq
            R[planar] = Rq
            del Rq
            augmented[planar] = np.linalg.norm(n0, axis=1) > 0
    # solve in ring-centred coordinates u = S vbar, S = [[I, -m], [0, 1]] (m the
    # ring mean): G_c = S G S^T is well conditioned, and T^T = S^T T_c^T
    m = G[:, :3, 3] / G[:, 3, 3][:, None]
    S = np.tile(np.eye(4), (N, 1, 1))
    S[:, :3, 3] = -m
    Gc = S @ G @ S.transpose(0, 2, 1)
    scale = np.trace(Gc, axis1=1, axis2=2)[:, None, None]
    reg = ridge * scale * np.eye(4)
    still = (sigma < degenerate_tol) & ~augmented
    if still.any():
        # a ring that is still degenerate: a stronger ridge on the linear part
        # gives the minimum-norm fit instead of an arbitrary one
        lin = np.diag([1.0, 1.0, 1.0, 0.0])
        reg = reg + (still * 1e-3)[:, None, None] * scale * lin
    # ring residual: sum_j ||Y_j - T^T vb_j||^2 = sum ||Y_j||^2 - 2 tr(T^T R) + tr(T^T G T)
    yy = A @ (Y ** 2).sum(axis=1)
    if augmented.any():
        yy[planar] += (yq ** 2).sum(axis=1)
    x = np.empty((N, 12 * P))
    res = np.empty(N)

    def solve_block(b):
        Sb = S[b]
        T = Sb.transpose(0, 2, 1) @ np.linalg.solve(Gc[b] + reg[b], Sb @ R[b])  # (n, 4, 3P)
        x[b] = T.transpose(0, 2, 1).reshape(-1, 12 * P)
        res[b] = (yy[b] - 2 * np.einsum("nck,nck->n", T, R[b])
                  + np.einsum("nck,ncd,ndk->n", T, G[b], T))

    # a block of vertices at a time (the same per-vertex products): only R and x are
    # (N, 12P) arrays; several blocks side by side on the package's threads, each of them
    # smaller by as much (the same peak; each vertex's values do not depend on its block)
    blocks, n_threads = _blocks_side_by_side(N, 8 * 4 * 12 * P)
    threads.side_by_side(solve_block, [(b,) for b in blocks], n_threads)
    del R
    cnt = np.asarray(A.sum(axis=1)).ravel()
    residual = np.sqrt(np.maximum(res, 0.0) / (cnt * 3 * P))
    return PerVertexTransforms(x, residual, sigma, degenerate, augmented)
