"""`scene.glb`: a run's meshes as one glTF binary scene, for Blender, web viewers and other tools.

One node per object, `obj_<id>_<class>` (`obj_<id>_unknown` where the dataset names no class),
plus `background`, vertex colours kept (glTF COLOR_0). The world is z-up (docs/conventions.md) and glTF is
y-up, so every node hangs under one node `world_z_up` that rotates z-up into y-up: the vertices
stay in world coordinates, and a glTF viewer shows the floor as the floor.
"""
from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import trimesh

from kernels.common.atomic_io import write_with
from engine.evaluation.run import load_mesh, reconstructed_object_paths

SCENE_GLB = "scene.glb"
Z_UP_NODE = "world_z_up"
Z_UP_TO_Y_UP = trimesh.transformations.rotation_matrix(-np.pi / 2, [1.0, 0.0, 0.0])
"""x_gltf = R x_world: (x, y, z) -> (x, z, -y)."""


def node_name(instance_id: int, class_name: str | None) -> str:
    """obj_<id>_<class>, the class reduced to [A-Za-z0-9_] so every tool keeps the name intact."""
    slug = re.sub(r"[^A-Za-z0-9]+", "_", class_name or "").strip("_") or "unknown"
    return f"obj_{int(instance_id)}_{slug}"


def write_scene_glb(run_dir: str | Path, class_names: dict[int, str]) -> Path | None:
    """Write RUN/scene.glb from RUN/meshes/obj_<id>.ply and RUN/background.ply (atomically).

    class_names: instance id -> class name. Returns the path, or None when the run has no mesh.
    """
    run_dir = Path(run_dir)
    scene = trimesh.Scene()
    scene.graph.update(frame_from=scene.graph.base_frame, frame_to=Z_UP_NODE, matrix=Z_UP_TO_Y_UP)
    for instance_id, path in sorted(reconstructed_object_paths(run_dir).items()):
        name = node_name(instance_id, class_names.get(instance_id))
        scene.add_geometry(load_mesh(path, f"object {instance_id}"), node_name=name, geom_name=name,
                           parent_node_name=Z_UP_NODE)
    if (run_dir / "background.ply").is_file():
        scene.add_geometry(load_mesh(run_dir / "background.ply", "background"), node_name="background",
                           geom_name="background", parent_node_name=Z_UP_NODE)
    if not scene.geometry:
        return None
    target = run_dir / SCENE_GLB
    write_with(target, lambda tmp: scene.export(tmp, file_type="glb"))
    return target
