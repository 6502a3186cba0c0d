"""Test helpers for glTF export: synthetic rigs, a reference glTF skinning evaluator,
and the outside programs (the Khronos glTF-Validator under Node, Blender's ``bpy``).

The outside programs are found at (environment variables override):

- ``HSIS_GLTF_VALIDATOR``: the ``gltf-validator`` npm package folder, default
  ``.ci/node/node_modules/gltf-validator`` in the repository
  (``npm install --prefix .ci/node gltf-validator@2.0.0-dev.3.10``);
- ``HSIS_BLENDER_PYTHON``: a Python with PyPI ``bpy``, default
  ``.venv-blender/bin/python`` (``python3 -m venv .venv-blender &&
  .venv-blender/bin/pip install bpy==5.0.1``; bpy pins numpy < 2, so it has
  a venv of its own).

Outside CI a missing tool skips the test with a reason that says how to
install it; in CI (``CI=true``) it fails the test.
"""

import json
import os
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest

from hsis_nlp.export import accessor_array
from hsis_nlp.rig import Rig
from hsis_nlp.synthetic import make_animation

REPO = Path(__file__).resolve().parent.parent
VALIDATOR_VERSION = "2.0.0-dev.3.10"
BPY_VERSION = "5.0.1"
INSTALL_VALIDATOR = f"npm install --prefix .ci/node gltf-validator@{VALIDATOR_VERSION}"
INSTALL_BPY = (f"python3 -m venv .venv-blender && .venv-blender/bin/pip install "
               f"bpy=={BPY_VERSION}")


def in_ci():
    """True when the tests run in CI (``CI=true``): missing tools fail there."""
    return os.environ.get("CI", "").strip().lower() in ("true", "1", "yes")


def missing_tool(what):
    """Skip (or, in CI, fail) a test because an outside program is not installed."""
    if in_ci():
        pytest.fail(f"CI=true but {what}", pytrace=False)
    pytest.skip(what)


def validator_module():
    """(node, package folder) of the glTF-Validator, or skip / fail."""
    node = shutil.which("node")
    if node is None:
        missing_tool("Node.js (`node`) is not on PATH; install Node 20 and npm, then "
                     f"`{INSTALL_VALIDATOR}`")
    folder = Path(os.environ.get("HSIS_GLTF_VALIDATOR",
                                 REPO / ".ci" / "node" / "node_modules" / "gltf-validator"))
    if not (folder / "package.json").is_file():
        missing_tool(f"the Khronos glTF-Validator is not installed at {folder}; install it "
                     f"with `{INSTALL_VALIDATOR}` (or set HSIS_GLTF_VALIDATOR)")
    return node, folder


def validate(paths):
    """Run the glTF-Validator on .glb files; one report dict per file."""
    node, folder = validator_module()
    cmd = [node, str(REPO / "tests" / "gltf_validate.js"), str(folder), *map(str, paths)]
    run = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, f"{cmd} failed ({run.returncode}):\n{run.stderr}"
    reports = [json.loads(line) for line in run.stdout.splitlines() if line.strip()]
    assert len(reports) == len(paths), run.stdout
    return reports


def blender_python():
    """Path of a Python that has ``bpy``, or skip / fail."""
    py = Path(os.environ.get("HSIS_BLENDER_PYTHON", REPO / ".venv-blender" / "bin" / "python"))
    if not py.is_file():
        missing_tool(f"Blender as a Python module (PyPI bpy) is not installed at {py}; install "
                     f"it with `{INSTALL_BPY}` (or set HSIS_BLENDER_PYTHON)")
    return py


def blender_playback(pairs):
    """Import each .glb into Blender and read the skinned mesh at every keyframe.

    Parameters
    ----------
    pairs : list of (path, path)
        (.glb to import, .npz to write) pairs; all run in one Blender process.

    Returns
    -------
    list of dict
        Per file: ``frames`` (K,), ``positions`` (K, n, 3) in Blender's Z-up
        world, ``vertex`` (n,) the ``_HSIS_VERTEX`` attribute, ``fps``.
    """
    py = blender_python()
    cmd = [str(py), str(REPO / "tests" / "blender_playback.py")]
    for glb, out in pairs:
        cmd += [str(glb), str(out)]
    run = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert run.returncode == 0, (
        f"Blender ({py}) failed with exit code {run.returncode}:\n{run.stdout[-3000:]}\n"
        f"{run.stderr[-3000:]}")
    out = []
    for _, npz in pairs:
        with np.load(npz) as z:
            out.append({k: z[k] for k in z.files})
    return out


def blender_to_gltf(points):
    """(..., 3) Blender Z-up coordinates -> glTF Y-up: (x, y, z)_b -> (x, z, -y)."""
    points = np.asarray(points)
    return np.stack([points[..., 0], points[..., 2], -points[..., 1]], axis=-1)


# ---------------------------------------------------------------------------
# synthetic rigs


def animation(affine=False, n_handles=9, n_poses=4, seed=3):
    """A small synthetic creature (424 vertices) with rigid or affine handles."""
    return make_animation(n_handles=n_handles, n_poses=n_poses, shape="creature",
                          resolution=10, affine=affine, seed=seed)


def spread_weights(anim, k):
    """(N, H) smooth weights with exactly min(k, H) non-zeros per vertex, rows summing to 1."""
    centres = np.asarray(anim.rig.metadata["handle_centres"])
    d2 = ((anim.rest[:, None, :] - centres[None]) ** 2).sum(-1)
    w = np.exp(-3.0 * d2 / d2.mean())
    drop = np.argsort(-w, axis=1)[:, k:]
    np.put_along_axis(w, drop, 0.0, axis=1)
    return w / w.sum(axis=1, keepdims=True)


def rig_with(anim, k, transforms=None):
    """The animation's handles (or ``transforms``) with k-influence weights."""
    T = anim.rig.transforms if transforms is None else transforms
    return Rig(spread_weights(anim, k), T)


def wild_affine(anim, seed=0):
    """(P, H, 3, 4) affine transformations with det > 0, strong shear and singular
    values from about 1e-3 to 50 (like the dense HSIS rigs, reflections removed)."""
    rng = np.random.default_rng(seed)
    P, H = anim.rig.n_poses, anim.rig.n_handles
    A = rng.normal(size=(P, H, 3, 3)) * np.array([0.01, 1.0, 15.0])[:, None]
    A[np.linalg.det(A) < 0] *= -1.0
    t = rng.normal(size=(P, H, 3)) * np.ptp(anim.rest, axis=0).max()
    return np.concatenate([A, t[..., None]], axis=-1)


def half_diagonal(rest):
    return 0.5 * float(np.linalg.norm(rest.max(axis=0) - rest.min(axis=0)))


# ---------------------------------------------------------------------------
# a reference glTF evaluator (the specification's skinning, in numpy)


def _trs_matrix(t, q, s):
    x, y, z, w = q
    R = np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])
    M = np.eye(4)
    M[:3, :3] = R * np.asarray(s, dtype=float)[None, :]
    M[:3, 3] = t
    return M


def gltf_skinned_positions(doc, binary):
    """(K, N, 3) skinned positions at every key time of the first animation.

    Follows the glTF 2.0 specification: a node's local matrix is T R S, its
    world matrix the product down from its scene root, a joint matrix is
    ``world(joint) @ inverseBindMatrix``, and a vertex is the weighted sum of
    its joint matrices applied to it. STEP samplers take the key's value at the
    key's time. Independent of hsis_nlp.export (it reads only the file).
    """
    nodes = doc["nodes"]
    anim = doc["animations"][0]
    times = None
    tracks = {}
    for ch in anim["channels"]:
        smp = anim["samplers"][ch["sampler"]]
        assert smp["interpolation"] == "STEP"
        t = accessor_array(doc, binary, smp["input"]).astype(float)
        times = t if times is None else times
        assert np.array_equal(t, times)
        tracks[(ch["target"]["node"], ch["target"]["path"])] = accessor_array(
            doc, binary, smp["output"]).astype(float)
    parent = {}
    for i, n in enumerate(nodes):
        for c in n.get("children", []):
            parent[c] = i
    prim = doc["meshes"][0]["primitives"][0]
    V = accessor_array(doc, binary, prim["attributes"]["POSITION"]).astype(float)
    skin = doc["skins"][0]
    ibm = accessor_array(doc, binary, skin["inverseBindMatrices"]).astype(float)
    ibm = ibm.reshape(-1, 4, 4).transpose(0, 2, 1)  # column-major
    sets = []
    s = 0
    while f"JOINTS_{s}" in prim["attributes"]:
        sets.append((accessor_array(doc, binary, prim["attributes"][f"JOINTS_{s}"]),
                     accessor_array(doc, binary, prim["attributes"][f"WEIGHTS_{s}"])))
        s += 1
    J = np.concatenate([j for j, _ in sets], axis=1).astype(int)
    Wt = np.concatenate([w for _, w in sets], axis=1).astype(float)
    out = []
    for k in range(len(times)):
        local = []
        for i, n in enumerate(nodes):
            t = tracks.get((i, "translation"), [n.get("translation", [0, 0, 0])] * (k + 1))[k]
            q = tracks.get((i, "rotation"), [n.get("rotation", [0, 0, 0, 1])] * (k + 1))[k]
            sc = tracks.get((i, "scale"), [n.get("scale", [1, 1, 1])] * (k + 1))[k]
            local.append(_trs_matrix(t, q, sc))

        def world(i):
            return local[i] if i not in parent else world(parent[i]) @ local[i]

        joint_mats = np.stack([world(j) @ ibm[h] for h, j in enumerate(skin["joints"])])
        blended = np.einsum("nk,nkrc->nrc", Wt, joint_mats[J])
        out.append(np.einsum("nrc,nc->nr", blended[:, :3], np.hstack([V, np.ones((len(V), 1))])))
    return times, np.array(out)

