"""Reconstruction-error metrics of a rig on an animation (DESIGN.md section 3).

Notation: rest positions ``v_i`` (N, 3), ground-truth poses ``G`` (P, N, 3),
reconstructed poses ``R`` (P, N, 3), P the number of *deformed* poses (the
rest pose is not one of them).

Normalisation used by :func:`e_rms` and :func:`max_distance` (Kavan et al.
2010, as evaluated by the HSIS authors): with the rest centroid
:math:`c = \\frac1N \\sum_i v_i` and half the rest bounding-box diagonal
:math:`s = \\tfrac12 \\| \\max_i v_i - \\min_i v_i \\|`,

.. math::

    \\hat x_{i,p} = \\frac{x_{i,p} - c}{s}, \\qquad
    \\tilde x_{i,p} = \\hat x_{i,p} - \\frac1N \\sum_j \\hat x_{j,p},

applied to ``G`` and to ``R`` separately (each pose of each is centred on
its own centroid). Then

.. math::

    E_{RMS} = 1000 \\, \\frac{\\| \\tilde G - \\tilde R \\|_F}{\\sqrt{3 P N}} .

The per-pose centring makes the metric blind to a per-pose translation error
of the whole mesh; with affine handles fitted by least squares this changes
nothing, with rigid ones (SSDR) it changes the fourth significant digit.
"""

import math

import numpy as np

from .errors import MeshError, RigError
from .normalised import normalisation
from .rig import Rig

#: scale of E_RMS and max_distance: thousandths of half the rest bbox diagonal
SCALE = 1000.0


def _as_points(name, a):
    a = np.asarray(a, dtype=float)
    if a.ndim != 2 or a.shape[1] != 3:
        raise MeshError(f"{name}: expected an (N, 3) array of positions, got shape {a.shape}")
    if not np.isfinite(a).all():
        raise MeshError(f"{name}: positions contain NaN or Inf")
    return a


def _as_poses(name, a, n_vertices=None):
    a = np.asarray(a, dtype=float)
    if a.ndim == 2 and a.shape[1] == 3:
        a = a[None]
    if a.ndim != 3 or a.shape[2] != 3:
        raise MeshError(f"{name}: expected a (P, N, 3) array of poses, got shape {a.shape}")
    if a.shape[0] == 0:
        raise MeshError(f"{name}: no poses (P = 0); give at least one deformed pose")
    if n_vertices is not None and a.shape[1] != n_vertices:
        raise MeshError(
            f"{name}: poses have {a.shape[1]} vertices but the rest mesh has "
            f"{n_vertices}; every pose must have the rest mesh's vertices in the same order"
        )
    if not np.isfinite(a).all():
        raise MeshError(f"{name}: positions contain NaN or Inf")
    return a


def _check_triplet(rest, gt_poses, rec_poses):
    rest = _as_points("rest", rest)
    gt = _as_poses("gt_poses", gt_poses, rest.shape[0])
    rec = _as_poses("rec_poses", rec_poses, rest.shape[0])
    if gt.shape[0] != rec.shape[0]:
        raise MeshError(
            f"rec_poses: {rec.shape[0]} reconstructed poses but {gt.shape[0]} "
            "ground-truth poses; they must correspond one to one"
        )
    return rest, gt, rec


def normalise(rest, poses):
    """Normalise and centre poses as the E_RMS metric does.

    Parameters
    ----------
    rest : (N, 3) float array
        Rest positions, which fix the centroid ``c`` and the scale ``s``.
    poses : (P, N, 3) float array
        Positions to normalise (ground truth or reconstruction).

    Returns
    -------
    (P, N, 3) float array
        :math:`\\tilde x_{i,p} = \\hat x_{i,p} - \\frac1N\\sum_j \\hat x_{j,p}` with
        :math:`\\hat x_{i,p} = (x_{i,p} - c)/s`, ``c`` the rest centroid and
        ``s`` half the rest bounding-box diagonal.

    Raises
    ------
    MeshError
        Bad shapes, non-finite values, or a rest mesh of zero extent.
    """
    rest = _as_points("rest", rest)
    poses = _as_poses("poses", poses, rest.shape[0])
    c, s = normalisation(rest)
    if not s > 0:
        raise MeshError("rest: all rest vertices coincide (zero bounding box); cannot normalise")
    hat = (poses - c) / s
    return hat - hat.mean(axis=1, keepdims=True)


def _diff(rest, gt_poses, rec_poses):
    rest, gt, rec = _check_triplet(rest, gt_poses, rec_poses)
    return normalise(rest, gt) - normalise(rest, rec)


def e_rms(rest, gt_poses, rec_poses):
    """E_RMS, the root-mean-square coordinate error in normalised units.

    Parameters
    ----------
    rest : (N, 3) float array
        Rest positions (fix the normalisation).
    gt_poses : (P, N, 3) float array
        Ground-truth deformed poses.
    rec_poses : (P, N, 3) float array
        Reconstructed poses, same order.

    Returns
    -------
    float
        :math:`1000 \\, \\|\\tilde G - \\tilde R\\|_F / \\sqrt{3PN}`, see the
        module docstring for the normalisation.
    """
    d = _diff(rest, gt_poses, rec_poses)
    return float(SCALE * np.linalg.norm(d) / math.sqrt(d.size))


def per_pose_e_rms(rest, gt_poses, rec_poses):
    """E_RMS of each pose separately.

    Parameters
    ----------
    rest : (N, 3) float array
        Rest positions.
    gt_poses : (P, N, 3) float array
        Ground-truth deformed poses.
    rec_poses : (P, N, 3) float array
        Reconstructed poses.

    Returns
    -------
    (P,) float array
        :math:`e_p = 1000 \\, \\|\\tilde G_p - \\tilde R_p\\|_F / \\sqrt{3N}`;
        the overall value is :math:`E_{RMS} = \\sqrt{\\frac1P \\sum_p e_p^2}`.
    """
    d = _diff(rest, gt_poses, rec_poses)
    return SCALE * np.linalg.norm(d.reshape(d.shape[0], -1), axis=1) / math.sqrt(3 * d.shape[1])


def vertex_distances(rest, gt_poses, rec_poses):
    """Distance of every vertex in every pose, in the units of E_RMS.

    Parameters
    ----------
    rest : (N, 3) float array
        Rest positions.
    gt_poses : (P, N, 3) float array
        Ground-truth deformed poses.
    rec_poses : (P, N, 3) float array
        Reconstructed poses.

    Returns
    -------
    (P, N) float array
        :math:`1000 \\, \\|\\tilde g_{i,p} - \\tilde r_{i,p}\\|_2` (see the
        module docstring); :func:`max_distance` is its largest entry.
    """
    d = _diff(rest, gt_poses, rec_poses)
    return SCALE * np.linalg.norm(d, axis=2)





def max_distance(rest, gt_poses, rec_poses):
    """Largest vertex distance, in the units of E_RMS.

    Parameters
    ----------
    rest : (N, 3) float array
        Rest positions.
    gt_poses : (P, N, 3) float array
        Ground-truth deformed poses.
    rec_poses : (P, N, 3) float array
        Reconstructed poses.

    Returns
    -------
    float
        :math:`1000 \\max_{p,i} \\|\\tilde g_{i,p} - \\tilde r_{i,p}\\|_2`, i.e.
        thousandths of half the rest bounding-box diagonal, after the same
        normalisation and per-pose centring as :func:`e_rms`. (E_RMS is per
        coordinate, so for a uniform error the distance is
        :math:`\\sqrt3 \\, E_{RMS}`.)
    """
    return float(vertex_distances(rest, gt_poses, rec_poses).max())


def kg_distortion(gt_poses, rec_poses):
    """Karni-Gotsman distortion percentage.

    Parameters
    ----------
    gt_poses : (P, N, 3) float array
        Ground-truth deformed poses.
    rec_poses : (P, N, 3) float array
        Reconstructed poses.

    Returns
    -------
    float
        With :math:`A \\in \\mathbb{R}^{3N \\times P}` whose column ``p`` is
        pose ``p`` of the ground truth flattened vertex-major
        (:math:`A_{3i+r,\\,p} = g_{i,p}[r]`), :math:`A'` the same for the
        reconstruction and :math:`E(A)` the matrix whose every column is the
        mean column :math:`\\frac1P \\sum_p A_{:,p}` (each vertex's mean
        position over the poses),

        .. math:: d_{KG} = 100 \\, \\frac{\\|A - A'\\|_F}{\\|A - E(A)\\|_F} .

        Computed on the positions as given (no per-pose centring), it is
        unchanged by one similarity transform applied to both ``G`` and
        ``R``. ``nan`` when the ground truth does not move
        (:math:`A = E(A)`, e.g. a single pose).

    Notes
    -----
    Karni and Gotsman, "Compression of soft-body animation sequences",
    Computers & Graphics 2004; used as the "distortion percentage" by Kavan
    et al. 2010.
    """
    gt = _as_poses("gt_poses", gt_poses)
    rec = _as_poses("rec_poses", rec_poses, gt.shape[1])
    if gt.shape[0] != rec.shape[0]:
        raise MeshError(
            f"rec_poses: {rec.shape[0]} reconstructed poses but {gt.shape[0]} "
            "ground-truth poses; they must correspond one to one"
        )
    denom = np.linalg.norm(gt - gt.mean(axis=0, keepdims=True))
    num = np.linalg.norm(gt - rec)
    if denom == 0.0:
        return float("nan")
    return float(100.0 * num / denom)


def compression_ratio(n_vertices, n_poses, n_handles, k):
    """Compression ratio of a rig against the raw animation.

    Parameters
    ----------
    n_vertices : int
        N.
    n_poses : int
        P (deformed poses).
    n_handles : int
        H.
    k : int
        Weights stored per vertex (``H`` for dense weights, at most ``H``).

    Returns
    -------
    float
        :math:`\\dfrac{3PN}{12PH + Nk}`: the animation's 3PN coordinates over
        the rig's P H 3x4 transformations and N k weights (weight indices
        are not counted).
    """
    vals = {"n_vertices": n_vertices, "n_poses": n_poses, "n_handles": n_handles, "k": k}
    for name, v in vals.items():
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)):
            raise RigError(f"compression_ratio: {name} must be an int, got {v!r}")
        if v < (0 if name == "k" else 1):
            raise RigError(f"compression_ratio: {name} must be positive, got {v}")
    if k > n_handles:
        raise RigError(
            f"compression_ratio: k = {k} weights per vertex exceeds the {n_handles} handles"
        )
    return 3.0 * n_poses * n_vertices / (12.0 * n_poses * n_handles + n_vertices * k)


def evaluate(rest, poses, rig=None, weight_tol=0.0):
    """Every metric of a rig on an animation, as a JSON-ready dict.

    ``evaluate(anim, rig)`` with a loaded animation, or
    ``evaluate(rest, poses, rig)`` with its arrays (the order of
    :func:`~hsis_nlp.mesh.load_animation` less the faces).

    Parameters
    ----------
    rest : (N, 3) float array, or Animation
        Rest positions, or an animation with ``rest`` and ``poses`` (then the
        rig is the second argument).
    poses : (P, N, 3) float array, or Rig
        Ground-truth deformed poses (the rest pose is not one of them).
    rig : Rig
        A rig with N vertices and P poses.
    weight_tol : float
        A weight counts as stored when its magnitude exceeds this (gives k).

    Returns
    -------
    dict
        ``e_rms``, ``max_distance`` (with ``max_distance_pose`` and
        ``max_distance_vertex``, 0-based), ``kg_distortion`` (None when
        undefined), ``compression_ratio``, ``weights_per_vertex`` (k, the
        largest number of stored weights of any vertex), ``per_pose`` (the
        P per-pose E_RMS), ``per_pose_max_distance``, ``n_vertices``,
        ``n_poses``, ``n_handles``. Plain Python floats, ints and lists.

    Raises
    ------
    RigError
        The rig does not fit the animation (N or P differ).
    MeshError
        Bad rest or pose arrays.
    """
    if rig is None and isinstance(poses, Rig) and hasattr(rest, "poses"):
        rest, poses, rig = rest.rest, rest.poses, poses
    if not isinstance(rig, Rig):
        raise RigError(f"evaluate: rig must be a Rig, got {type(rig).__name__}; call "
                       "evaluate(anim, rig) or evaluate(rest, poses, rig)")
    if isinstance(weight_tol, (bool, np.bool_)) or not isinstance(
            weight_tol, (int, float, np.number)) or not 0 <= weight_tol < np.inf:
        raise RigError(f"evaluate: weight_tol must be a finite number >= 0 (a weight above it "
                       f"counts as an influence), got {weight_tol!r}")
    rest = _as_points("rest", rest)
    poses = _as_poses("poses", poses, rest.shape[0])
    N, P = rest.shape[0], poses.shape[0]
    if rig.n_vertices != N:
        raise RigError(
            f"evaluate: the rig has {rig.n_vertices} vertices but the mesh has {N}; "
            "use the rig made for this mesh"
        )
    if rig.n_poses != P:
        hint = ""
        if rig.n_poses == P + 1:
            hint = (
                " (the rig has one frame more than there are poses: if its first frame "
                "is the rest pose, drop it)"
            )
        elif rig.n_poses == P - 1:
            hint = " (is the rest pose among the pose files? poses must be the deformed ones only)"
        raise RigError(
            f"evaluate: the rig has {rig.n_poses} poses but the animation has {P}; "
            f"give the pose files the rig was made from, in the same order{hint}"
        )
    rec = rig.reconstruct(rest)
    d = normalise(rest, poses) - normalise(rest, rec)
    dist = SCALE * np.linalg.norm(d, axis=2)  # (P, N)
    per_pose = SCALE * np.linalg.norm(d.reshape(P, -1), axis=1) / math.sqrt(3 * N)
    p_max, i_max = np.unravel_index(int(np.argmax(dist)), dist.shape)
    k = rig.nonzeros_per_vertex(weight_tol)
    kg = kg_distortion(poses, rec)
    return {
        "e_rms": float(SCALE * np.linalg.norm(d) / math.sqrt(d.size)),
        "max_distance": float(dist[p_max, i_max]),
        "max_distance_pose": int(p_max),
        "max_distance_vertex": int(i_max),
        "kg_distortion": None if math.isnan(kg) else kg,
        "compression_ratio": compression_ratio(N, P, rig.n_handles, k),
        "weights_per_vertex": int(k),
        "per_pose": [float(e) for e in per_pose],
        "per_pose_max_distance": [float(m) for m in dist.max(axis=1)],
        "n_vertices": int(N),
        "n_poses": int(P),
        "n_handles": int(rig.n_handles),
    }
