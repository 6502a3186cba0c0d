"""Rigid handles: per pose, each handle a rotation (det +1) and a translation.

For fixed weights ``W`` the handles minimise

.. math:: E(R, t) = \\sum_{i,p} \\Big\\| \\sum_h w_{ih} (R_{ph} v_i + t_{ph}) - v'_{ip} \\Big\\|^2,
          \\qquad R_{ph}^T R_{ph} = I,\\ \\det R_{ph} = 1 .

:func:`rigid_handles` is the closed-form update of SSDR (Le & Deng 2012):
one handle at a time, with the residual of the others fixed,
``r_i = y_i - sum_{k != h} w_ik T_k vbar_i``; the handle's problem
``sum_i || w_ih (R v_i + t) - r_i ||^2`` is a weighted orthogonal
Procrustes problem (weights ``w_ih^2``, targets ``r_i / w_ih``) solved
exactly by the SVD of a 3x3 cross-covariance, for all poses at once. Each
handle step is an exact minimisation, so ``E`` never increases. The
cross-covariances need only the weighted moments of the vertices (the ALS
normal matrix ``S`` and right-hand sides ``A`` of :func:`_weighted_moments`),
formed once per call: a pass over the handles then costs O(H^2 P), not a
pass over the vertices, so several passes per call are cheap.

:func:`rigid_handles_problem` writes the joint problem (all handles, all
poses) as a CasADi NLP with ``R R^T = I`` as equality constraints (and
``det R >= 0``), stage ``"rigid_handles"``, for IPOPT and nlopt.
"""

import ctypes

import casadi as ca
import numpy as np

from ..bilinear import reconstruct
from ..errors import ProblemError
from ..problem import Block, Problem
from . import kernels
from .per_vertex import homogeneous, stacked_positions


def nearest_rotations(C):
    r"""Rotations maximising ``tr(R C)`` (the Procrustes solution, det +1).

    .. math:: C = U \Sigma V^T \;\Rightarrow\; R = V \,\mathrm{diag}(1, 1, \det(V U^T))\, U^T

    computed without an SVD, by Horn's quaternion form (compiled,
    ``kernels.c``): with ``R = R(q)`` for a unit quaternion
    ``q = (w, x, y, z)``, ``tr(R C) = q^T N q`` for the symmetric 4 x 4 matrix

    .. math:: N = \begin{pmatrix}
              c_{xx}+c_{yy}+c_{zz} & c_{yz}-c_{zy} & c_{zx}-c_{xz} & c_{xy}-c_{yx} \\
              \cdot & c_{xx}-c_{yy}-c_{zz} & c_{xy}+c_{yx} & c_{zx}+c_{xz} \\
              \cdot & \cdot & -c_{xx}+c_{yy}-c_{zz} & c_{yz}+c_{zy} \\
              \cdot & \cdot & \cdot & -c_{xx}-c_{yy}+c_{zz} \end{pmatrix},

    so ``q`` is its eigenvector of the largest eigenvalue (cyclic Jacobi to
    round-off, at most 30 sweeps): the same rotation, also for
    rank-deficient ``C``.

    Parameters
    ----------
    C : (..., 3, 3) float array
        Cross-covariances ``sum_i a_i (v_i - v_c)(d_i - d_c)^T``.

    Returns
    -------
    (..., 3, 3) float array
    """
    C = np.asarray(C, dtype=float)
    if C.shape[-2:] != (3, 3):
        raise ValueError(f"nearest_rotations: expected C of shape (..., 3, 3), got {C.shape}")
    Cm = np.ascontiguousarray(C.reshape(-1, 3, 3))
    R = np.empty_like(Cm)
    kernels.load().hsis_max_trace_rotations(_ptr(Cm), _ptr(R), Cm.shape[0])
    return R.reshape(C.shape)


def _ptr(a):
    return ctypes.c_void_p(a.ctypes.data)


def _handle_contribution(Xh, vb_s, P):
    """``T_ph vbar_i`` for the listed vertices: (n, 3P). ``Xh`` (12P,)."""
    return vb_s @ Xh.reshape(3 * P, 4).T


def rigid_handles(vb, Y, weights, handles, sweeps=1, order=None, energy=True):
    """SSDR's handle update: weighted Procrustes, one handle at a time.

    Parameters
    ----------
    vb : (N, 4) float array
        Homogeneous rest positions.
    Y : (N, 3P) float array
        Stacked deformed positions.
    weights : (N, H) float array
        Fixed weights (sparse or dense; rows on the simplex).
    handles : (12P, H) float array
        Current handles (their blocks need not be rigid: each handle is
        replaced in turn by its rigid optimum given the others).
    sweeps : int
        Passes over the handles.
    order : sequence of int, optional
        Order of the handles in a pass (default 0..H-1).
    energy : bool
        Compute the energy (a pass over the vertices); else return None for it.

    Returns
    -------
    handles : (12P, H) float array
        Every block ``[R | t]`` with ``R`` a rotation.
    energy : float or None
        ``sum_i || V_i X w_i - y_i ||^2`` after the update.
    """
    N, R3 = Y.shape
    P = R3 // 3
    H = weights.shape[1]
    X = np.array(handles, dtype=float, order="C", copy=True)  # G3 below must be a view
    G3 = X.reshape(R3, 4, H)  # a view: G3[r, c, h] = X[4r + c, h]
    S4, A3 = _weighted_moments(vb, Y, weights)
    order = np.arange(H, dtype=np.int64) if order is None else np.asarray(order, np.int64)
    _procrustes_sweeps(np.ascontiguousarray(S4), np.ascontiguousarray(A3), G3, order,
                       int(sweeps))
    # the energy from the vertices (the moment form tr(G S G^T) - 2 tr(G A) + sum ||y||^2
    # cancels to round-off near a fit)
    if not energy:
        return X, None
    return X, float(((reconstruct(X, np.asarray(weights, float), vb) - Y) ** 2).sum())


def _procrustes_sweeps(S4, A3, G3, order, sweeps):
    """The passes of :func:`rigid_handles` over the handles, in place on ``G3`` (3P, 4, H).

    Handle ``h`` given the others: ``U = A_h - sum_{k != h} S_{hk} G_k^T`` (4, 3P)
    (``U = sum_i w_ih vbar_i r_i^T``, ``r_i`` the residual without handle ``h``),
    centre ``v_c = S_hh[:3, 3] / s``, ``d_c = U[3] / s`` (``s = sum_i w_ih^2``),
    per pose ``C_p = U[:3, p] - v_c U[3, p]^T``, ``R_p`` the rotation maximising
    ``tr(R_p C_p)`` (:func:`nearest_rotations`) and ``t_p = d_{c,p} - R_p v_c``.
    Compiled (``kernels.c``).

    Parameters
    ----------
    S4 : (4, H, 4, H) float array
    A3 : (4, H, 3P) float array
    G3 : (3P, 4, H) float64 array, C-contiguous
        The handles; updated in place.
    order : (n,) int array
        Handles in the order of a pass.
    sweeps : int
    """
    S4 = np.ascontiguousarray(S4, dtype=np.float64)
    A3 = np.ascontiguousarray(A3, dtype=np.float64)
    order = np.ascontiguousarray(order, dtype=np.int64)
    if not (G3.dtype == np.float64 and G3.flags.c_contiguous and G3.flags.writeable):
        raise TypeError("G3: expected a writeable C-contiguous float64 array")
    if G3.ndim != 3 or G3.shape[1] != 4 or G3.shape[0] % 3:
        raise ValueError(f"G3: expected shape (3P, 4, H), got {G3.shape}")
    R3, _, H = G3.shape
    if S4.shape != (4, H, 4, H) or A3.shape != (4, H, R3) or order.ndim != 1:
        raise ValueError(f"rigid handles: expected S4 (4, {H}, 4, {H}), A3 (4, {H}, {R3}) and "
                         f"order (n,), got {S4.shape}, {A3.shape} and {order.shape}")
    if order.size and (order.min() < 0 or order.max() >= H):
        raise ValueError(f"rigid handles: order holds handles outside 0..{H - 1}")
    if kernels.load().hsis_procrustes_sweeps(_ptr(S4), _ptr(A3), _ptr(G3), H, R3, _ptr(order),
                                              order.shape[0], int(sweeps)) < 0:
        raise MemoryError("rigid handles: the kernel could not allocate its work array")


def _weighted_moments(vb, Y, weights):
    r"""The moments of the rigid handle updates: the ALS normal matrix and right-hand sides.

    With ``K_i = vbar_i \otimes w_i`` (4H,), index ``c H + h``:

    .. math:: S = \sum_i K_i K_i^T, \quad A = \sum_i K_i y_i^T, \quad
              E(X) = \mathrm{tr}(G S G^T) - 2\,\mathrm{tr}(G A) + \sum_i \|y_i\|^2,

    ``G`` (3P, 4H) being ``X`` reshaped. Every handle update of
    :func:`rigid_handles` needs only these: O(H^2 P) per handle instead of a
    pass over the vertices.

    Parameters
    ----------
    vb : (N, 4) float array
    Y : (N, 3P) float array
    weights : (N, H) float array

    Returns
    -------
    S4 : (4, H, 4, H) float array
        ``S[(c, h), (d, k)] = sum_i w_ih w_ik vbar_ic vbar_id``.
    A3 : (4, H, 3P) float array
        ``A[(c, h), r] = sum_i w_ih vbar_ic y_ir``.
    """
    W = np.asarray(weights, float)
    N, H = W.shape
    KT = (np.ascontiguousarray(vb.T)[:, None, :] * np.ascontiguousarray(W.T)[None]).reshape(4 * H, N)
    S4 = (KT @ KT.T).reshape(4, H, 4, H)
    A3 = (KT @ Y).reshape(4, H, -1)
    return S4, A3


def region_rigid_fit(vb, Y, labels, n_handles):
    """Rigid transformation per region and pose (one-hot weights, exact).

    Parameters
    ----------
    vb : (N, 4) float array
    Y : (N, 3P) float array
    labels : (N,) int array
        Region (handle) of each vertex, in ``0..H-1``.
    n_handles : int

    Returns
    -------
    (12P, H) float array
        A region without vertices gets the identity.
    """
    N, R3 = Y.shape
    P = R3 // 3
    H = int(n_handles)
    W = np.zeros((N, H))
    W[np.arange(N), labels] = 1.0
    X0 = np.tile(np.eye(3, 4).reshape(-1), P)[:, None].repeat(H, axis=1)
    X, _ = rigid_handles(vb, Y, W, X0, sweeps=1)
    return X


def rigidity_violation(handles):
    """Largest ``|R^T R - I|`` and smallest ``det R`` over all blocks.

    Parameters
    ----------
    handles : (12P, H) float array

    Returns
    -------
    orth : float
    min_det : float
    """
    H = handles.shape[1]
    T = handles.T.reshape(H, -1, 3, 4)
    R = T[..., :3]
    orth = float(np.abs(np.swapaxes(R, -1, -2) @ R - np.eye(3)).max())
    return orth, float(np.linalg.det(R).min())


def rigid_handles_problem(rest, poses, weights, handles):
    """The rigid handle problem for fixed weights as a CasADi NLP.

    .. math:: \\min_X \\sum_i \\| V_i X w_i - y_i \\|^2 = \\mathrm{tr}(G^T M G) - 2\\,
              \\mathrm{tr}(G^T B) + \\|Y\\|^2, \\quad
              R_{ph} R_{ph}^T = I,\\ \\det R_{ph} \\ge 0,

    with ``K_i = vbar_i kron w_i``, ``M = sum_i K_i K_i^T`` (4H x 4H),
    ``B = sum_i K_i y_i^T`` (4H x 3P) and ``G[cH + h, r] = X[4r + c, h]``.

    Parameters
    ----------
    rest : (N, 3) float array
    poses : (P, N, 3) float array
    weights : (N, H) float array
        Fixed weights.
    handles : (12P, H) float array
        Initial point (rigid blocks, e.g. :func:`region_rigid_fit`).

    Returns
    -------
    Problem
        stage ``"rigid_handles"``; x = ``vec(X)`` column-major (handle-major:
        ``x[12P h + 12p + 4r + c] = T_ph[r, c]``); ``6PH`` equalities (upper
        triangle of ``R R^T - I``) and ``PH`` inequalities ``det R >= 0``;
        metrics give ``e_rms`` and the constraint residuals.
    """
    rest = np.asarray(rest, float)
    poses = np.asarray(poses, float)
    weights = np.asarray(weights, float)
    handles = np.asarray(handles, float)
    if poses.ndim != 3 or rest.ndim != 2 or poses.shape[1:] != rest.shape:
        raise ProblemError(f"rigid_handles: rest (N, 3) and poses (P, N, 3) expected, got "
                           f"{rest.shape} and {poses.shape}")
    P, N, _ = poses.shape
    if weights.ndim != 2 or weights.shape[0] != N:
        raise ProblemError(f"rigid_handles: weights must be (N, H) = ({N}, H), got "
                           f"{weights.shape}")
    H = weights.shape[1]
    if handles.shape != (12 * P, H):
        raise ProblemError(f"rigid_handles: handles must be (12P, H) = ({12 * P}, {H}), got "
                           f"{handles.shape}")
    vb = homogeneous(rest)
    Y = stacked_positions(poses)
    KT = (vb.T[:, None, :] * weights.T[None]).reshape(4 * H, N)
    M = KT @ KT.T
    B = KT @ Y  # (4H, 3P)
    c = float((Y ** 2).sum())
    n = 12 * P * H
    x = ca.SX.sym("x", n)
    # G (4H, 3P), column-major vec: Gvec[r*4H + c*H + h] = x[12P h + 4r + c]
    r_, c_, h_ = np.meshgrid(np.arange(3 * P), np.arange(4), np.arange(H), indexing="ij")
    perm = (12 * P * h_ + 4 * r_ + c_).reshape(-1)
    G = ca.reshape(x[perm.tolist()], 4 * H, 3 * P)
    f = ca.sum1(ca.sum2(G * ca.mtimes(ca.DM(M), G))) - 2 * ca.sum1(ca.sum2(G * ca.DM(B))) + c
    eqs, dets = [], []
    iu = np.triu_indices(3)
    for h in range(H):
        for p in range(P):
            o = 12 * P * h + 12 * p
            R = ca.reshape(x[o:o + 12], 4, 3).T[:, :3]
            E = ca.mtimes(R, R.T) - ca.DM.eye(3)
            eqs += [E[int(a), int(b)] for a, b in zip(*iu)]
            dets.append(ca.det(R))
    g = ca.vertcat(*eqs, *dets)
    m_eq = 6 * P * H

    def metrics(xv):
        from .closest_flat import _e_rms_normalised

        X = np.asarray(xv).reshape(H, 12 * P).T
        rec = (np.einsum("nc,rch,nh->nr", vb, X.reshape(3 * P, 4, H), weights)
               .reshape(N, P, 3).transpose(1, 0, 2))
        orth, mind = rigidity_violation(X)
        return {"e_rms": _e_rms_normalised(poses, rec), "orthogonality": orth, "min_det": mind}

    return Problem(
        stage="rigid_handles",
        x=x,
        f=f,
        g=g,
        lbx=None,
        ubx=None,
        lbg=np.zeros(m_eq + P * H),
        ubg=np.concatenate([np.zeros(m_eq), np.full(P * H, np.inf)]),
        x0=handles.T.reshape(-1),
        blocks={"handles": Block(0, n, (12 * P, H))},
        inputs={"rest": rest, "poses": poses, "weights": weights, "handles": handles},
        options={},
        metrics=metrics,
        name=f"N={N},P={P},H={H}",
    )
