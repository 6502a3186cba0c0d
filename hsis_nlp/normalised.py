"""Normalised coordinates: the one centre and scale of the stages and of the metrics.

With the rest centroid :math:`c = \\frac1N \\sum_i v_i` and half the rest
bounding-box diagonal :math:`s = \\tfrac12 \\| \\max_i v_i - \\min_i v_i \\|`,
a position ``x`` becomes :math:`\\hat x = (x - c) / s`. Every stage works in
these coordinates; :func:`hsis_nlp.metrics.e_rms` measures in them (after a
per-pose centring); a handle transform found in them maps back to the
input's units with :func:`transforms_to_input_units`.
"""

import numpy as np


def normalisation(rest):
    """Centre and scale of the normalised coordinates.

    Parameters
    ----------
    rest : (N, 3) float array

    Returns
    -------
    centre : (3,) float array
        Rest centroid.
    scale : float
        Half the rest bounding-box diagonal (0 when every vertex coincides:
        the callers refuse that mesh with their own error).
    """
    rest = np.asarray(rest, dtype=float)
    centre = rest.mean(axis=0)
    scale = float(np.linalg.norm(rest.max(axis=0) - rest.min(axis=0)) / 2)
    return centre, scale


def normalise_animation(rest, poses):
    """An animation in normalised coordinates.

    Parameters
    ----------
    rest : (N, 3) float array
    poses : (P, N, 3) float array

    Returns
    -------
    rest_n : (N, 3) float array
    poses_n : (P, N, 3) float array
    """
    rest = np.asarray(rest, dtype=float)
    centre, scale = normalisation(rest)
    return (rest - centre) / scale, (np.asarray(poses, dtype=float) - centre) / scale


def transforms_to_input_units(transforms_n, centre, scale):
    """Handle transforms of normalised coordinates -> transforms of the input's units.

    With ``v_n = (v - c)/s`` and ``y = s y_n + c``: ``T = [A | s t + c - A c]``.

    Parameters
    ----------
    transforms_n : (P, H, 3, 4) float array
    centre : (3,) float array
    scale : float

    Returns
    -------
    (P, H, 3, 4) float array
    """
    A = transforms_n[..., :3]
    t = transforms_n[..., 3]
    t_out = scale * t + centre - np.einsum("phrc,c->phr", A, centre)
    return np.concatenate([A, t_out[..., None]], axis=-1)
