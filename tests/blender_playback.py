"""Play a .glb back in Blender (run by Blender's Python, the PyPI ``bpy``).

Usage: ``python blender_playback.py FILE.glb OUT.npz [FILE.glb OUT.npz ...]``

For each pair, imports the file into an empty scene with Blender's own glTF importer, then, at every keyframe of
the imported animation, reads the evaluated (skinned) mesh in world
coordinates. Writes ``OUT.npz`` with ``frames`` (K,) (Blender frame numbers
of the keys), ``positions`` (K, n, 3) (Blender's Z-up world coordinates) and
``vertex`` (n,) (the ``_HSIS_VERTEX`` attribute of each Blender vertex: its
index in the rig, or -1 where the attribute is missing).
Runs in its own process so that a Blender crash cannot take pytest down.
"""

import sys

import bpy
import numpy as np


def keyframes(action):
    """Sorted frame numbers of every keyframe of an action (layered or legacy API)."""
    curves = []
    if getattr(action, "layers", None):
        for layer in action.layers:
            for strip in layer.strips:
                for bag in strip.channelbags:
                    curves.extend(bag.fcurves)
    elif hasattr(action, "fcurves"):
        curves.extend(action.fcurves)
    frames = set()
    for fc in curves:
        frames.update(kp.co[0] for kp in fc.keyframe_points)
    return sorted(frames)


def main(src, out):
    bpy.ops.wm.read_factory_settings(use_empty=True)
    result = bpy.ops.import_scene.gltf(filepath=src)
    if "FINISHED" not in result:
        raise SystemExit(f"import failed: {result}")
    # the skinned mesh (the importer also makes bone-shape meshes, unskinned)
    meshes = [o for o in bpy.data.objects
              if o.type == "MESH" and any(m.type == "ARMATURE" for m in o.modifiers)]
    armas = [o for o in bpy.data.objects if o.type == "ARMATURE"]
    if len(meshes) != 1 or len(armas) != 1:
        raise SystemExit(f"expected one skinned mesh and one armature, got {len(meshes)} and {len(armas)}")
    mesh, arma = meshes[0], armas[0]
    if arma.animation_data is None or arma.animation_data.action is None:
        raise SystemExit("the armature has no animation")
    frames = keyframes(arma.animation_data.action)
    n = len(mesh.data.vertices)
    attr = mesh.data.attributes.get("_HSIS_VERTEX")
    vertex = np.full(n, -1.0)
    if attr is not None:
        vals = np.empty(n, dtype=np.float32)
        attr.data.foreach_get("value", vals)
        vertex = vals.astype(np.float64)
    scene = bpy.context.scene
    positions = []
    for f in frames:
        whole = int(np.floor(f))
        scene.frame_set(whole, subframe=float(f - whole))
        depsgraph = bpy.context.evaluated_depsgraph_get()
        ev = mesh.evaluated_get(depsgraph)
        m = ev.to_mesh()
        co = np.empty(3 * len(m.vertices), dtype=np.float32)
        m.vertices.foreach_get("co", co)
        co = co.reshape(-1, 3).astype(np.float64)
        world = np.array(ev.matrix_world, dtype=np.float64)
        positions.append(co @ world[:3, :3].T + world[:3, 3])
        ev.to_mesh_clear()
    np.savez(out, frames=np.array(frames, dtype=float), positions=np.array(positions),
             vertex=vertex, fps=scene.render.fps / scene.render.fps_base)


if __name__ == "__main__":
    args = sys.argv[1:]
    if not args or len(args) % 2:
        raise SystemExit("usage: python blender_playback.py FILE.glb OUT.npz [...]")
    for i in range(0, len(args), 2):
        main(args[i], args[i + 1])
