"""Shared fixtures of the Warp kernel tests: backends present and one generated smoke scene."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import warp as wp

from kernels.warp.runtime import device

SMOKE_SIZE = (320, 240)
SMOKE_FRAMES = 8


def backends() -> list[str]:
    """Warp devices to test on: CPU always, CUDA where present."""
    device("cpu")
    return ["cpu"] + (["gpu"] if wp.is_cuda_available() else [])


def smoke_sequence_dir(tmp_path_factory) -> Path:
    """The smoke preset rendered once per test session (320x240, 8 frames, seed 0)."""
    from scenes.generator import generate_scene

    root = tmp_path_factory.getbasetemp() / "warp_smoke_scene"
    sequence = root / "seq0"
    if not (sequence / "scene.json").exists():
        generate_scene("smoke", root, frames=SMOKE_FRAMES, seed=0, width=SMOKE_SIZE[0], height=SMOKE_SIZE[1],
                       progress=False)
    return sequence


def load_smoke(tmp_path_factory):
    """(frames list, objects list) of the smoke sequence, read with engine.datasets."""
    from engine.datasets import open_sequence

    sequence = open_sequence(smoke_sequence_dir(tmp_path_factory))
    return list(sequence), list(sequence.objects)


def load_mesh(path):
    import trimesh

    return trimesh.load(path, force="mesh", process=False)


def mesh_distance(mesh, points: np.ndarray) -> np.ndarray:
    """Unsigned distance of points [N, 3] to a trimesh mesh (open3d ray-casting scene)."""
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(np.asarray(mesh.vertices, np.float32)),
                        o3d.core.Tensor(np.asarray(mesh.faces, np.uint32)))
    return scene.compute_distance(o3d.core.Tensor(np.asarray(points, np.float32))).numpy()
