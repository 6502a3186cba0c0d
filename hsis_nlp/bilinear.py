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


def _gram_terms(W, vb, Y):
    r"""Per-vertex ``M_i^T M_i``, ``M_i^T r_i`` and ``||r_i||^2`` without forming ``V_i W``.

    With ``W = [p, B]`` split over the homogeneous column ``c`` into slices
    ``p_c`` (3P,) and ``B_c`` (3P, H-1), ``M_i = sum_c vbar_ic B_c`` and
    ``r_i = sum_c vbar_ic p_c - y_i``, so

    .. math:: M_i^T M_i = \sum_{c,d} \bar v_{ic} \bar v_{id} B_c^T B_d, \quad
              M_i^T r_i = \sum_{c,d} \bar v_{ic} \bar v_{id} B_c^T p_d
                        - \sum_c \bar v_{ic} B_c^T y_i,

    a few small matrix products instead of N (3P x H) matrices.
    """
    N = vb.shape[0]
    H = W.shape[1]
    k = H - 1
    Wt = W.reshape(-1, 4, H)  # (3P, 4, H)
    Pc = Wt[:, :, 0]  # (3P, 4): column c is p_c
    Bc = Wt[:, :, 1:]  # (3P, 4, k)
    vv = (vb[:, :, None] * vb[:, None, :]).reshape(N, 16)
    BB = np.einsum("rch,rdk->cdhk", Bc, Bc).reshape(16, k * k)
    BP = np.einsum("rch,rd->cdh", Bc, Pc).reshape(16, k)
    PP = (Pc.T @ Pc).reshape(16)
    MtM = (vv @ BB).reshape(N, k, k)
    YB = (Y @ Bc.reshape(-1, 4 * k)).reshape(N, 4, k)  # y_i^T B_c
    Mtr = vv @ BP - np.einsum("nc,nch->nh", vb, YB)
    rr = vv @ PP - 2 * np.einsum("nc,nc->n", vb, Y @ Pc) + (Y ** 2).sum(axis=1)
    return MtM, Mtr, rr


def flat_coordinates(W, vb, Y, ridge=1e-12):
    r"""Closest point of each vertex flat on the flat ``{p + B z}``, ``W = [p, B]``.

    .. math:: z_i = -(M_i^T M_i)^{-1} M_i^T (V_i p - y_i), \quad M_i = V_i B,
    .. math:: e_i = \| V_i (p + B z_i) - y_i \|^2 = \|r_i\|^2 + z_i^T M_i^T r_i

    Parameters
    ----------
    W : (12P, H) float array
        ``[p, B]``.
    vb : (N, 4) float array
    Y : (N, 3P) float array

    Returns
    -------
    z : (N, H-1) float array
    energy : (N,) float array
        ``e_i`` (from Gram matrices: accurate to about 1e-15 of ``||y_i||^2``;
        use :func:`reconstruct` for exact residuals).
    """
    MtM, Mtr, rr = _gram_terms(W, vb, Y)
    k = MtM.shape[1]
    tr = np.trace(MtM, axis1=1, axis2=2)[:, None, None]
    z = -np.linalg.solve(MtM + (ridge * tr + 1e-300) * np.eye(k), Mtr[..., None])[..., 0]
    energy = np.maximum(rr + np.einsum("nh,nh->n", z, Mtr), 0.0)
    return z, energy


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
    N, H = C.shape
    K = (vb[:, :, None] * C[:, None, :]).reshape(N, 4 * H)
    S = K.T @ K
    S[np.diag_indices_from(S)] += ridge * np.trace(S) / (4 * H)
    Gt = np.linalg.solve(S, K.T @ Y)  # (4H, 3P)
    return np.ascontiguousarray(Gt.T).reshape(-1, H)


def reconstruct(W, C, vb):
    """``V_i W c_i`` for every vertex: (N, 3P) float array.

    Parameters
    ----------
    W : (12P, H) float array
    C : (N, H) float array
    vb : (N, 4) float array
    """
    return (vertex_matrices(W, vb) @ C[..., None])[..., 0]


def flat_energy(W, vb, Y):
    """``E(p, B) = sum_i min_z ||V_i (p + B z) - y_i||^2`` (float)."""
    return float(flat_coordinates(W, vb, Y)[1].sum())
