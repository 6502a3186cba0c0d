"""Synthetic linear-blend-skinning animations with a known ground-truth rig.

:func:`make_animation` builds a procedural closed triangle mesh (a bent
``"tube"`` or a branching ``"creature"`` made of capped tubes), places ``H``
handles on its skeleton, gives every vertex smooth weights and animates the
handles with ``P`` affine (or rigid) transformations, so that

.. math:: v'_{i,p} = \\sum_h w_{ih} T_{p,h} [v_i; 1] \\;(+\\ \\text{noise})

holds exactly. The returned :class:`SyntheticAnimation` carries the
ground-truth :class:`~hsis_nlp.rig.Rig`; :func:`write_animation` puts it on
disk as an OBJ sequence plus ``rig.npz`` for the command-line demo.

Properties the inverse-skinning stages rely on, checked by the tests:

- every tube is a closed, consistently (outward) oriented 2-manifold: every
  edge lies in exactly two triangles, every vertex is in some triangle and no
  triangle has zero area (the creature's tubes are separate components that
  overlap where a limb meets the body, they are not welded);
- weights are non-negative, rows sum to one, and every handle owns at least a
  full ring of vertices with weight exactly 1 (the simplex corners that the
  minimum-volume-simplex stage recovers);
- the handle transformations are in general position: the ``H`` points
  :math:`x_h \\in R^{12P}` span an ``(H-1)``-flat.

The mesh depends only on ``shape`` and ``resolution``; ``seed`` drives the
motion and the noise.
"""

from pathlib import Path
from typing import NamedTuple

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import shortest_path

from .errors import HsisError
from .rig import Rig, lbs, save_rig, write_obj_sequence

#: shapes understood by :func:`make_animation`
SHAPES = ("creature", "tube")

#: default ``resolution`` (vertices around the thickest tube) of each shape:
#: 2,663 vertices for the creature, 2,756 for the tube
DEFAULT_RESOLUTION = {"creature": 32, "tube": 34}

#: smallest accepted ``resolution``
MIN_RESOLUTION = 6

# motion magnitudes (radians, or fractions of the rest bounding-box diagonal)
_LOCAL_ANGLE = (np.deg2rad(10.0), np.deg2rad(30.0))  # joint amplitude range
_GLOBAL_ANGLE = np.deg2rad(10.0)  # whole-body rotation, at most
_GLOBAL_SHIFT = 0.05  # whole-body translation std
_STRAIN = 0.08  # affine mode: spectral norm of the scale/shear part, at most

# weights: blend width relative to the tightest handle margin (< 1 keeps plateaus)
_BLEND = 0.6


class SyntheticAnimation(NamedTuple):
    """A synthetic LBS animation and the rig that made it.

    Attributes
    ----------
    rest : (N, 3) float array
        Rest positions :math:`v_i`.
    faces : (F, 3) int array
        Triangles, 0-based, counter-clockwise seen from outside.
    poses : (P, N, 3) float array
        Deformed positions :math:`v'_{i,p}` (with noise, if any was asked for).
    rig : Rig
        Ground truth: ``weights`` (N, H), ``transforms`` (P, H, 3, 4) and
        ``metadata`` (shape, seed, noise, handle centres ...).
    """

    rest: np.ndarray
    faces: np.ndarray
    poses: np.ndarray
    rig: Rig

    def summary(self):
        """Return a one-line plain-text description.

        Returns
        -------
        str
            For example ``"synthetic creature: N=2663 vertices, F=5298
            faces, P=8 poses, H=6 affine handles, noise 0"``.
        """
        meta = self.rig.metadata
        kind = "affine" if meta.get("affine", True) else "rigid"
        return (
            f"synthetic {meta.get('shape', 'mesh')}: N={self.rest.shape[0]} vertices, "
            f"F={self.faces.shape[0]} faces, P={self.poses.shape[0]} poses, "
            f"H={self.rig.n_handles} {kind} handles, noise {meta.get('noise', 0.0):g}"
        )


class AnimationPaths(NamedTuple):
    """Files written by :func:`write_animation`.

    Attributes
    ----------
    rest : pathlib.Path
        ``rest.obj``.
    poses : list of pathlib.Path
        ``poses/0001.obj`` ... in pose order.
    rig : pathlib.Path
        ``rig.npz`` with the ground-truth ``weights`` and ``transforms``.
    """

    rest: Path
    poses: list
    rig: Path


# --------------------------------------------------------------------------
# argument checks


def _check_int(name, value, minimum):
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        raise HsisError(
            f"{name}: expected an integer >= {minimum}, got {value!r} "
            f"({type(value).__name__})"
        )
    if value < minimum:
        raise HsisError(f"{name}: expected an integer >= {minimum}, got {value}")
    return int(value)


def _check_args(n_handles, n_poses, shape, resolution, affine, noise, seed):
    n_handles = _check_int("n_handles", n_handles, 2)
    n_poses = _check_int("n_poses", n_poses, 1)
    if shape not in SHAPES:
        raise HsisError(f"shape: expected one of {list(SHAPES)}, got {shape!r}")
    if resolution is None:
        resolution = DEFAULT_RESOLUTION[shape]
    resolution = _check_int("resolution", resolution, MIN_RESOLUTION)
    if not isinstance(affine, (bool, np.bool_)):
        raise HsisError(f"affine: expected True or False, got {affine!r}")
    try:
        noise = float(noise)
    except (TypeError, ValueError):
        raise HsisError(f"noise: expected a finite number >= 0, got {noise!r}") from None
    if not np.isfinite(noise) or noise < 0:
        raise HsisError(f"noise: expected a finite number >= 0, got {noise!r}")
    seed = _check_int("seed", seed, 0)
    if n_handles - 1 > 12 * n_poses:
        raise HsisError(
            f"n_handles: {n_handles} handles cannot be in general position with "
            f"n_poses={n_poses} (need n_handles - 1 <= 12 * n_poses); "
            f"use at least {-(-(n_handles - 1) // 12)} poses or fewer handles"
        )
    return n_handles, n_poses, shape, resolution, bool(affine), noise, seed


# --------------------------------------------------------------------------
# meshes


def _resample(points, n):
    """Resample a dense polyline at ``n`` points evenly spaced in arc length.

    Parameters
    ----------
    points : (M, 3) float array
    n : int

    Returns
    -------
    (n, 3) float array
    """
    seg = np.linalg.norm(np.diff(points, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    t = np.linspace(0.0, s[-1], n)
    return np.stack([np.interp(t, s, points[:, k]) for k in range(3)], axis=1)


def _polyline_length(points):
    return float(np.linalg.norm(np.diff(points, axis=0), axis=1).sum())


def _frames(centres):
    """Unit tangents and a rotation-minimising normal/binormal pair.

    Parameters
    ----------
    centres : (R, 3) float array

    Returns
    -------
    tangent, normal, binormal : (R, 3) float arrays
    """
    tan = np.gradient(centres, axis=0)
    tan /= np.linalg.norm(tan, axis=1, keepdims=True)
    normal = np.empty_like(tan)
    helper = np.eye(3)[np.argmin(np.abs(tan[0]))]
    n = np.cross(tan[0], helper)
    for j in range(len(tan)):  # projection transport: R is ~100, cheap
        n = n - (n @ tan[j]) * tan[j]
        n /= np.linalg.norm(n)
        normal[j] = n
    return tan, normal, np.cross(tan, normal)


def _tube(curve, radius, spacing, n_around):
    """A capped tube around a curve.

    The tube has rings of ``n_around`` vertices evenly spaced along the curve
    and a hemispherical cap at each end (a few shrinking rings and an apex).

    Parameters
    ----------
    curve : (M, 3) float array
        Densely sampled centre line.
    radius : callable
        ``radius(u)`` for ``u`` (R,) in [0, 1] (arc-length fraction) returns
        the (R,) tube radii.
    spacing : float
        Target distance between rings.
    n_around : int
        Vertices per ring.

    Returns
    -------
    verts : (V, 3) float array
        Ordered ``[apex0, ring 0, ..., ring R'-1, apex1]``.
    faces : (F, 3) int array
        Outward oriented.
    nodes : (R' + 2, 3) float array
        Skeleton nodes: the centre of each ring and the two apexes, in the
        same order.
    vert_node : (V,) int array
        The node of each vertex.
    """
    n_rings = max(2, int(round(_polyline_length(curve) / spacing)) + 1)
    centres = _resample(curve, n_rings)
    tan, nor, bin_ = _frames(centres)
    radii = radius(np.linspace(0.0, 1.0, n_rings))

    # cap rings: quarter circle of the end radius, angles phi_k in (0, pi/2)
    centre_list = []
    for end, sign in ((0, -1.0), (-1, 1.0)):
        r = radii[end]
        m = max(1, int(round(0.5 * np.pi * r / spacing)) - 1)
        phi = np.arange(1, m + 1) * (0.5 * np.pi / (m + 1))
        c = centres[end] + sign * np.outer(np.sin(phi), tan[end]) * r
        rr = r * np.cos(phi)
        apex = centres[end] + sign * r * tan[end]
        if end == 0:
            c, rr = c[::-1], rr[::-1]  # outermost first
        centre_list.append((c, rr, apex))

    (c0, r0, apex0), (c1, r1, apex1) = centre_list
    ring_c = np.vstack([c0, centres, c1])
    ring_r = np.concatenate([r0, radii, r1])
    ring_n = np.vstack([np.repeat(nor[:1], len(c0), 0), nor, np.repeat(nor[-1:], len(c1), 0)])
    ring_b = np.vstack(
        [np.repeat(bin_[:1], len(c0), 0), bin_, np.repeat(bin_[-1:], len(c1), 0)]
    )
    n_ring = len(ring_c)

    theta = np.arange(n_around) * (2.0 * np.pi / n_around)
    rings = ring_c[:, None, :] + ring_r[:, None, None] * (
        np.cos(theta)[None, :, None] * ring_n[:, None, :]
        + np.sin(theta)[None, :, None] * ring_b[:, None, :]
    )
    verts = np.vstack([apex0, rings.reshape(-1, 3), apex1])

    k = np.arange(n_around)
    k1 = (k + 1) % n_around
    j = np.arange(n_ring - 1)[:, None]
    a = 1 + j * n_around + k
    b = 1 + j * n_around + k1
    c = 1 + (j + 1) * n_around + k1
    d = 1 + (j + 1) * n_around + k
    quads = np.concatenate(
        [np.stack([a, b, c], -1).reshape(-1, 3), np.stack([a, c, d], -1).reshape(-1, 3)]
    )
    last = len(verts) - 1
    end = 1 + (n_ring - 1) * n_around  # first vertex of the last ring
    fan0 = np.stack([np.zeros_like(k), 1 + k1, 1 + k], -1)
    fan1 = np.stack([np.full_like(k, last), end + k, end + k1], -1)
    faces = np.vstack([fan0, quads, fan1])
    if _signed_volume(verts, faces) < 0:
        faces = faces[:, [0, 2, 1]]

    nodes = np.vstack([apex0, ring_c, apex1])
    vert_node = np.concatenate([[0], np.repeat(1 + np.arange(n_ring), n_around), [n_ring + 1]])
    return verts, faces, nodes, vert_node


def _signed_volume(verts, faces):
    t = verts[faces]
    return float(np.einsum("ij,ij->i", t[:, 0], np.cross(t[:, 1], t[:, 2])).sum() / 6.0)


def _curve(fn, n=400):
    return fn(np.linspace(0.0, 1.0, n))


def _branches(shape):
    """Centre lines, radius profiles and parents of a shape's tubes.

    Returns
    -------
    list of (curve (M, 3), radius callable, parent index or None)
    """
    if shape == "tube":

        def bent(u):
            a = 0.6 * np.pi * u  # a 108 degree bend of radius 3, slightly out of plane
            return np.stack([3.0 * np.sin(a), 3.0 * (1 - np.cos(a)), 0.5 * np.sin(np.pi * u)], 1)

        return [(_curve(bent), lambda u: 0.42 * (1.0 + 0.12 * np.sin(3 * np.pi * u)), None)]

    def line(p, q, sag=(0.0, 0.0, 0.0)):
        p, q, sag = (np.asarray(x, float) for x in (p, q, sag))
        return lambda u: p + np.outer(u, q - p) + np.outer(np.sin(np.pi * u), sag)

    body = (
        _curve(line((-1.6, 1.25, 0.0), (1.6, 1.25, 0.0), (0.0, 0.12, 0.0))),
        lambda u: 0.48 * (0.7 + 0.3 * np.sin(np.pi * u)),
        None,
    )
    neck = (
        _curve(line((1.35, 1.35, 0.0), (2.35, 2.2, 0.0), (0.15, -0.15, 0.0))),
        lambda u: 0.24 + 0.06 * u,
        0,
    )
    tail = (
        _curve(line((-1.45, 1.3, 0.0), (-2.9, 1.8, 0.2), (0.0, 0.3, 0.0))),
        lambda u: 0.13 * (1.0 - 0.5 * u),
        0,
    )
    legs = [
        (
            _curve(line((x, 1.05, z), (x + 0.12, 0.0, 1.15 * z), (0.08, 0.0, 0.0))),
            lambda u: 0.15 * (1.0 - 0.3 * u),
            0,
        )
        for x in (1.05, -1.05)
        for z in (0.26, -0.26)
    ]
    return [body, neck, tail] + legs


def _build(shape, resolution):
    """Mesh and skeleton graph of a shape.

    Returns
    -------
    verts : (N, 3) float array
    faces : (F, 3) int array
    nodes : (K, 3) float array
        Skeleton nodes (ring centres and cap apexes of every tube).
    vert_node : (N,) int array
    edges : (E, 2) int array
        Skeleton edges: consecutive nodes of a tube, and each child tube's
        first node to the nearest node of its parent.
    ring_node : (K,) bool array
        True for nodes that are ring centres (not apexes).
    """
    branches = _branches(shape)
    r_max = max(float(np.max(rad(np.linspace(0, 1, 101)))) for _, rad, _ in branches)
    spacing = 2.0 * np.pi * r_max / resolution
    verts, faces, nodes, vert_node, edges, ring_node = [], [], [], [], [], []
    node_start = []
    n_v = n_k = 0
    for curve, rad, parent in branches:
        r_here = float(np.max(rad(np.linspace(0, 1, 101))))
        n_around = max(MIN_RESOLUTION, int(round(2.0 * np.pi * r_here / spacing)))
        v, f, k, vn = _tube(curve, rad, spacing, n_around)
        node_start.append(n_k)
        chain = n_k + np.arange(len(k))
        edges.append(np.stack([chain[:-1], chain[1:]], 1))
        if parent is not None:
            gap = np.linalg.norm(nodes[parent] - k[0], axis=1)
            near = node_start[parent] + int(np.argmin(gap))
            edges.append(np.array([[near, n_k]]))
        verts.append(v)
        faces.append(f + n_v)
        nodes.append(k)
        vert_node.append(vn + n_k)
        flag = np.ones(len(k), bool)
        flag[[0, -1]] = False
        ring_node.append(flag)
        n_v += len(v)
        n_k += len(k)
    return (
        np.vstack(verts),
        np.vstack(faces).astype(np.int64),
        np.vstack(nodes),
        np.concatenate(vert_node),
        np.vstack(edges),
        np.concatenate(ring_node),
    )


def make_mesh(shape="creature", resolution=None):
    """The procedural rest mesh of a shape.

    Parameters
    ----------
    shape : {"creature", "tube"}
        ``"tube"``: one capped tube along a bent, slightly non-planar curve.
        ``"creature"``: a body, a neck, a tail and four legs, each its own
        capped tube (seven closed components overlapping at the joints).
    resolution : int, optional
        Vertices around the thickest tube (at least ``MIN_RESOLUTION``); the
        target edge length :math:`2\\pi r_{max} / \\text{resolution}` is used
        everywhere, so the vertex count grows like ``resolution**2``.
        Default ``DEFAULT_RESOLUTION[shape]``.

    Returns
    -------
    verts : (N, 3) float array
    faces : (F, 3) int array
        Outward-oriented triangles; :math:`F = 2N - 4c` for ``c`` components.
    """
    _, _, shape, resolution, _, _, _ = _check_args(2, 1, shape, resolution, True, 0.0, 0)
    verts, faces, *_ = _build(shape, resolution)
    return verts, faces


# --------------------------------------------------------------------------
# handles and weights


def _place_handles(dist, mass, ring_node, n_handles):
    """Spread handles over the skeleton: farthest-point seeds, then k-medoids.

    Parameters
    ----------
    dist : (K, K) float array
        Shortest-path distances between skeleton nodes.
    mass : (K,) float array
        Skeleton length each node stands for (the k-medoids density).
    ring_node : (K,) bool array
        Nodes allowed to carry a handle.
    n_handles : int

    Returns
    -------
    (H,) int array
        Node index of each handle.
    """
    cand = np.flatnonzero(ring_node)
    d = dist[np.ix_(cand, cand)]
    m = mass[cand]
    chosen = [int(np.argmin(d @ m))]  # the skeleton's medoid
    nearest = d[chosen[0]].copy()
    for _ in range(n_handles - 1):
        nxt = int(np.argmax(nearest))
        chosen.append(nxt)
        nearest = np.minimum(nearest, d[nxt])
    for _ in range(100):  # k-medoids; each cell keeps its own medoid, so no collisions
        cell = np.argmin(d[:, chosen], axis=1)
        new = []
        for h in range(n_handles):
            members = np.flatnonzero(cell == h)
            new.append(int(members[np.argmin(d[np.ix_(members, members)] @ m[members])]))
        if new == chosen:
            break
        chosen = new
    return cand[np.array(chosen)]


def _weights(dist_to_handles, ring_node):
    """Compactly supported blend weights with a plateau of 1 around each handle.

    With :math:`d_{kh}` the skeleton distance from node ``k`` to handle
    ``h``, :math:`\\delta_{kh} = d_{kh} - \\min_g d_{kg}` and a blend width
    ``b``,

    .. math:: w_{kh} = \\frac{\\phi(\\delta_{kh}/b)}{\\sum_g \\phi(\\delta_{kg}/b)},
              \\qquad \\phi(t) = (1-t)^2 (1+2t) \\text{ for } t < 1, \\; 0 \\text{ else}.

    A node whose second-nearest handle is farther than ``b`` beyond its
    nearest has weight exactly 1. ``b`` is ``_BLEND`` times the smallest, over
    handles, of the largest such margin among the handle's ring nodes, so
    every handle owns at least one full ring at weight 1.

    Parameters
    ----------
    dist_to_handles : (K, H) float array
    ring_node : (K,) bool array

    Returns
    -------
    (K, H) float array
        Non-negative, rows summing to one.
    """
    gap = dist_to_handles - dist_to_handles.min(axis=1, keepdims=True)
    srt = np.sort(dist_to_handles, axis=1)
    margin = srt[:, 1] - srt[:, 0]
    owner = np.argmin(dist_to_handles, axis=1)
    n_handles = dist_to_handles.shape[1]
    best = [margin[ring_node & (owner == h)].max() for h in range(n_handles)]
    band = _BLEND * min(best)
    assert band > 0, "handles must sit on distinct skeleton nodes"
    t = gap / band
    phi = np.where(t < 1.0, (1.0 - t) ** 2 * (1.0 + 2.0 * t), 0.0)
    return phi / phi.sum(axis=1, keepdims=True)


# --------------------------------------------------------------------------
# motion


def _unit(v):
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def _rotation(axis, angle):
    """Rodrigues' formula.

    Parameters
    ----------
    axis : (..., 3) float array
        Unit rotation axes.
    angle : (...) float array
        Angles in radians.

    Returns
    -------
    (..., 3, 3) float array
        :math:`R = I + \\sin\\theta\\, K + (1 - \\cos\\theta) K^2`, ``K`` the
        cross-product matrix of the axis.
    """
    x, y, z = np.moveaxis(axis, -1, 0)
    zero = np.zeros_like(x)
    k = np.stack([zero, -z, y, z, zero, -x, -y, x, zero], -1).reshape(axis.shape + (3,))
    s = np.sin(angle)[..., None, None]
    c = np.cos(angle)[..., None, None]
    return np.eye(3) + s * k + (1.0 - c) * (k @ k)


def _random_symmetric(rng, shape):
    """Random symmetric 3x3 matrices of unit spectral norm, (*shape, 3, 3)."""
    a = rng.normal(size=tuple(shape) + (3, 3))
    a = a + np.swapaxes(a, -1, -2)
    return a / np.linalg.norm(a, ord=2, axis=(-2, -1))[..., None, None]


def _handle_tree(dist, nodes, handles):
    """A joint hierarchy over the handles.

    The root is the handle with the least total skeleton distance to the
    others; the parent of every other handle ``h`` is the handle nearest to
    ``h`` among those nearer to the root than ``h``. The joint between a
    handle and its parent is the skeleton node on the path between them that
    is equidistant from both (it lies in their blend region).

    Parameters
    ----------
    dist : (K, K) float array
        Shortest-path distances between skeleton nodes.
    nodes : (K, 3) float array
        Skeleton node positions.
    handles : (H,) int array
        Node of each handle.

    Returns
    -------
    parents : (H,) int array
        Parent handle, -1 for the root.
    joints : (H, 3) float array
        Pivot of each handle's joint rotation (the root's own centre).
    order : (H,) int array
        Handles sorted so that parents come before their children.
    """
    dh = dist[np.ix_(handles, handles)]
    root = int(np.argmin(dh.sum(axis=1)))
    depth = dh[root]
    order = np.argsort(depth, kind="stable")
    parents = np.full(len(handles), -1)
    joints = nodes[handles].copy()
    for h in order[1:]:
        closer = np.flatnonzero(depth < depth[h])
        g = int(closer[np.argmin(dh[h, closer])])
        parents[h] = g
        d_g, d_h = dist[handles[g]], dist[handles[h]]
        off_path = d_g + d_h - dh[g, h]
        joints[h] = nodes[int(np.argmin(off_path + np.abs(d_g - d_h)))]
    return parents, joints, order


def _transforms(rng, joints, parents, order, pivot, diag, n_poses, affine):
    """Handle transformations from forward kinematics over the handle tree.

    Pose ``p`` has the phase :math:`\\tau_p = 2\\pi (p+1)/P`. Handle ``h``
    turns about its joint :math:`j_h` by :math:`\\theta_h \\sin(\\tau_p +
    \\varphi_h)` (:math:`\\theta_h` drawn in ``_LOCAL_ANGLE``) about a
    jittered random axis; in affine mode the joint's linear part is
    :math:`L = R (I + S)` with a symmetric scale / shear :math:`\\|S\\|_2
    \\le` ``_STRAIN``. With :math:`J_{p,h} = [L, j_h - L j_h]`,

    .. math:: T_{p,h} = T_{p,\\mathrm{parent}(h)} J_{p,h}, \\qquad
              T_{p,\\mathrm{root}} = G_p J_{p,\\mathrm{root}},

    where :math:`G_p` is a whole-body rigid motion (rotation of at most
    ``_GLOBAL_ANGLE`` about the rest centroid, translation of std
    ``_GLOBAL_SHIFT`` times the diagonal).

    Parameters
    ----------
    rng : numpy.random.Generator
    joints : (H, 3) float array
        Joint pivots :math:`j_h`.
    parents : (H,) int array
        Parent handle, -1 for the root.
    order : (H,) int array
        Parents before children.
    pivot : (3,) float array
        Rest centroid.
    diag : float
        Rest bounding-box diagonal.
    n_poses : int
    affine : bool

    Returns
    -------
    (P, H, 3, 4) float array
    """
    n_handles = len(joints)
    tau = 2.0 * np.pi * (np.arange(n_poses) + 1.0) / n_poses
    amp = rng.uniform(*_LOCAL_ANGLE, size=n_handles)
    phase = rng.uniform(0.0, 2.0 * np.pi, size=n_handles)
    jitter = 0.3 * rng.normal(size=(n_poses, n_handles, 3))
    axis = _unit(_unit(rng.normal(size=(n_handles, 3)))[None] + jitter)
    lin = _rotation(axis, amp * np.sin(tau[:, None] + phase))  # (P, H, 3, 3)
    if affine:
        shape_h = _random_symmetric(rng, (n_handles,))
        psi = rng.uniform(0.0, 2.0 * np.pi, size=n_handles)
        strain = _STRAIN * (
            0.7 * np.sin(tau[:, None] + psi)[..., None, None] * shape_h
            + 0.3 * _random_symmetric(rng, (n_poses, n_handles))
        )
        lin = lin @ (np.eye(3) + strain)
    joint = np.zeros((n_poses, n_handles, 4, 4))
    joint[..., :3, :3] = lin
    joint[..., :3, 3] = joints[None] - np.einsum("phrc,hc->phr", lin, joints)
    joint[..., 3, 3] = 1.0

    g_axis = _unit(np.array([0.0, 1.0, 0.0]) + 0.4 * rng.normal(size=(n_poses, 3)))
    g_rot = _rotation(g_axis, _GLOBAL_ANGLE * np.sin(tau + rng.uniform(0.0, 2.0 * np.pi)))
    world = np.zeros((n_poses, 4, 4))
    world[:, :3, :3] = g_rot
    world[:, :3, 3] = pivot - g_rot @ pivot + _GLOBAL_SHIFT * diag * rng.normal(size=(n_poses, 3))
    world[:, 3, 3] = 1.0

    out = np.empty((n_poses, n_handles, 4, 4))
    for h in order:
        base = world if parents[h] < 0 else out[:, parents[h]]
        out[:, h] = base @ joint[:, h]
    return out[:, :, :3, :]


# --------------------------------------------------------------------------
# public API


def make_animation(
    n_handles=6,
    n_poses=8,
    shape="creature",
    resolution=None,
    affine=True,
    noise=0.0,
    seed=0,
):
    """A synthetic LBS animation with its ground-truth rig.

    Parameters
    ----------
    n_handles : int
        ``H >= 2`` handles, spread over the skeleton by k-medoids on the
        skeleton graph (at most a third of the skeleton's ring nodes, and
        :math:`H - 1 \\le 12P` so the handles can be in general position).
    n_poses : int
        ``P >= 1`` deformed poses, one turn of a smooth cycle.
    shape : {"creature", "tube"}
        See :func:`make_mesh`.
    resolution : int, optional
        Vertices around the thickest tube; default ``DEFAULT_RESOLUTION[shape]``
        (2,663 creature or 2,756 tube vertices).
    affine : bool
        True: linear parts :math:`R (I + S)` with a small symmetric scale /
        shear ``S``. False: rigid handles, :math:`R \\in SO(3)`.
    noise : float
        Standard deviation of i.i.d. Gaussian noise added to the pose
        positions (not to the rest pose), as a fraction of the rest
        bounding-box diagonal. 0 gives poses the rig reproduces exactly.
    seed : int
        Seed of ``numpy.random.default_rng``; it drives the motion and the
        noise, the mesh and the weights depend only on ``shape`` and
        ``resolution``.

    Returns
    -------
    SyntheticAnimation
        ``(rest (N, 3), faces (F, 3), poses (P, N, 3), rig)`` with
        ``rig.weights`` (N, H), ``rig.transforms`` (P, H, 3, 4) and
        ``rig.metadata`` (shape, resolution, seed, affine, noise,
        ``noise_std`` in model units and ``handle_centres`` (H, 3) as lists).

    Raises
    ------
    HsisError
        An argument of the wrong type or out of range.

    Examples
    --------
    >>> anim = make_animation(n_handles=4, n_poses=3, shape="tube", seed=1)
    >>> rest, faces, poses, rig = anim
    >>> np.allclose(rig.reconstruct(rest), poses)
    True
    """
    n_handles, n_poses, shape, resolution, affine, noise, seed = _check_args(
        n_handles, n_poses, shape, resolution, affine, noise, seed
    )
    rest, faces, nodes, vert_node, edges, ring_node = _build(shape, resolution)
    n_ring_nodes = int(ring_node.sum())
    if n_handles > n_ring_nodes // 3:
        raise HsisError(
            f"n_handles: expected at most {n_ring_nodes // 3} handles for shape={shape!r} "
            f"at resolution={resolution} (a third of its {n_ring_nodes} skeleton rings), "
            f"got {n_handles}; raise resolution or use fewer handles"
        )
    length = np.linalg.norm(nodes[edges[:, 0]] - nodes[edges[:, 1]], axis=1)
    k = len(nodes)
    graph = coo_matrix((length, (edges[:, 0], edges[:, 1])), shape=(k, k)).tocsr()
    dist = shortest_path(graph, method="D", directed=False)
    assert np.isfinite(dist).all(), "the skeleton graph must be connected"
    # each node stands for half of its incident skeleton edges: handles end
    # up evenly spaced along the skeleton
    mass = 0.5 * (np.bincount(edges[:, 0], length, k) + np.bincount(edges[:, 1], length, k))
    handles = _place_handles(dist, mass, ring_node, n_handles)
    weights = _weights(dist[:, handles], ring_node)[vert_node]

    rng = np.random.default_rng(seed)
    centres = nodes[handles]
    parents, joints, order = _handle_tree(dist, nodes, handles)
    diag = float(np.linalg.norm(rest.max(axis=0) - rest.min(axis=0)))
    transforms = _transforms(rng, joints, parents, order, rest.mean(axis=0), diag, n_poses, affine)
    poses = lbs(rest, weights, transforms)
    if noise > 0:
        poses = poses + rng.normal(scale=noise * diag, size=poses.shape)
    metadata = {
        "source": "hsis_nlp.synthetic.make_animation",
        "shape": shape,
        "resolution": resolution,
        "seed": seed,
        "affine": affine,
        "noise": noise,
        "noise_std": noise * diag,
        "bbox_diagonal": diag,
        "handle_centres": centres.tolist(),
        "handle_parents": parents.tolist(),
        "joints": joints.tolist(),
    }
    return SyntheticAnimation(rest, faces, poses, Rig(weights, transforms, metadata))


def demo_animation(seed=0):
    """The demo configuration: a 6-handle creature in 8 affine poses, no noise.

    Parameters
    ----------
    seed : int
        See :func:`make_animation`.

    Returns
    -------
    SyntheticAnimation
        2,663 vertices and 5,298 faces at the default resolution.
    """
    return make_animation(
        n_handles=6, n_poses=8, shape="creature", affine=True, noise=0.0, seed=seed
    )


def write_animation(out_dir, anim):
    """Write an animation as OBJ files and its ground-truth rig as NPZ.

    Layout::

        out_dir/rest.obj
        out_dir/poses/0001.obj ... (one per pose, same faces)
        out_dir/rig.npz           (see hsis_nlp.rig.save_rig)

    Coordinates are written with 17 significant digits, so reading the files
    back gives the arrays exactly.

    Parameters
    ----------
    out_dir : path-like
        Created if missing. Files of the same names are overwritten; other
        OBJ files already in ``out_dir/poses`` are refused (they would be
        read as extra poses).
    anim : SyntheticAnimation
        For example from :func:`make_animation` or :func:`demo_animation`.

    Returns
    -------
    AnimationPaths
        ``(rest, poses, rig)`` paths.

    Raises
    ------
    HsisError
        ``anim`` is not a :class:`SyntheticAnimation`, or ``out_dir/poses``
        holds OBJ files this animation would not overwrite.
    """
    if not isinstance(anim, SyntheticAnimation):
        raise HsisError(
            "anim: expected a SyntheticAnimation (from make_animation or "
            f"demo_animation), got {type(anim).__name__}"
        )
    out = Path(out_dir)
    width = max(4, len(str(len(anim.poses))))  # write_obj_sequence's default names
    ours = {f"{p + 1:0{width}d}.obj" for p in range(len(anim.poses))}
    stale = sorted(f.name for f in (out / "poses").glob("*.obj") if f.name not in ours)
    if stale:
        raise HsisError(
            f"out_dir: {out / 'poses'} already holds {len(stale)} OBJ file(s) that are not "
            f"poses of this {len(anim.poses)}-pose animation (e.g. {stale[0]}); they would "
            "be read as extra poses: choose an empty folder or delete them"
        )
    out.mkdir(parents=True, exist_ok=True)
    # 17 significant digits: the files reproduce the arrays exactly
    (rest_path,) = write_obj_sequence(
        out, anim.rest[None], anim.faces, names=["rest.obj"], precision=17
    )
    pose_paths = write_obj_sequence(out / "poses", anim.poses, anim.faces, precision=17)
    rig_path = save_rig(out / "rig.npz", anim.rig)
    return AnimationPaths(Path(rest_path), [Path(p) for p in pose_paths], Path(rig_path))
