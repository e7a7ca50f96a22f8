"""A tiny synthetic RGB-D scene rendered exactly with Open3D ray casting, for the evaluation and
TSDF tests, plus the checks that this renderer follows the project's camera conventions.

Helpers here are imported by test_evaluation_run.py and test_tsdf.py.
"""
from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import imageio.v3 as iio
import numpy as np
import trimesh

from engine.datasets import Frame
from engine.evaluation.metrics import point_to_surface_distance
from kernels.common.camera import Intrinsics, look_at, pixel_rays, project


@dataclass
class SceneObject:
    instance_id: int  # 0 = background
    mesh: trimesh.Trimesh  # world frame
    colour: tuple[float, float, float]
    name: str
    category: str


def render(objects: list[SceneObject], intrinsics: Intrinsics, T_wc: np.ndarray, index: int = 0) -> Frame:
    """Exact planar depth, instance ids and flat colours of `objects` seen from `T_wc`."""
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    geometry = {}
    for obj in objects:
        gid = scene.add_triangles(o3d.core.Tensor(obj.mesh.vertices.astype(np.float32)),
                                  o3d.core.Tensor(obj.mesh.faces.astype(np.uint32)))
        geometry[gid] = obj
    v, u = np.mgrid[0:intrinsics.height, 0:intrinsics.width]
    origins, directions = pixel_rays(intrinsics, T_wc, u.ravel(), v.ravel())
    hits = scene.cast_rays(o3d.core.Tensor(np.concatenate([origins, directions], 1).astype(np.float32)))
    t = hits["t_hit"].numpy()
    ids = hits["geometry_ids"].numpy()
    hit = np.isfinite(t)
    depth = np.where(hit, t, 0.0).astype(np.float32).reshape(intrinsics.shape)
    instance = np.zeros(len(t), dtype=np.int32)
    rgb = np.zeros((len(t), 3), dtype=np.float32)
    for gid, obj in geometry.items():
        on = hit & (ids == gid)
        instance[on] = obj.instance_id
        rgb[on] = obj.colour
    semantic = np.where(instance > 0, instance + 10, 1).astype(np.int32)  # class = 10 + id, background class 1
    return Frame(index=index, rgb=rgb.reshape(intrinsics.shape + (3,)), depth=depth,
                 instance=instance.reshape(intrinsics.shape), semantic=semantic.reshape(intrinsics.shape),
                 T_wc=np.asarray(T_wc, dtype=np.float64), intrinsics=intrinsics)


def tabletop_objects() -> list[SceneObject]:
    """A 1.2 m table top (background), a box and a sphere standing on it (z up, metres)."""
    table = trimesh.creation.box(extents=(1.2, 1.2, 0.02))
    table.apply_translation((0.0, 0.0, -0.01))
    box = trimesh.creation.box(extents=(0.20, 0.14, 0.10))
    box.apply_translation((0.12, -0.05, 0.05))
    sphere = trimesh.creation.icosphere(subdivisions=4, radius=0.07)
    sphere.apply_translation((-0.15, 0.10, 0.07))
    return [SceneObject(0, table, (0.6, 0.5, 0.4), "table", "table"),
            SceneObject(1, box, (0.9, 0.2, 0.2), "box_0", "box"),
            SceneObject(2, sphere, (0.2, 0.3, 0.9), "ball_0", "ball")]


def orbit_poses(count: int, radius: float = 0.7, height: float = 0.45, target=(0.0, 0.0, 0.05)) -> list[np.ndarray]:
    angles = np.linspace(0.0, 2.0 * np.pi, count, endpoint=False)
    return [look_at((radius * np.cos(a), radius * np.sin(a), height), target) for a in angles]


SMALL_CAMERA = Intrinsics(fx=160.0, fy=160.0, cx=79.5, cy=59.5, width=160, height=120)


def render_sequence(objects, poses, intrinsics=SMALL_CAMERA) -> list[Frame]:
    return [render(objects, intrinsics, T, index=i) for i, T in enumerate(poses)]


def write_sequence(scene_dir: Path, frames: list[Frame], objects: list[SceneObject], name: str = "seq0") -> Path:
    """Write frames + GT meshes in the priormap layout (docs/conventions.md); returns the sequence folder."""
    sequence_dir = scene_dir / name
    mesh_dir = scene_dir / "meshes"
    for sub in ("rgb", "depth", "semantic_instance", "semantic_class"):
        (sequence_dir / sub).mkdir(parents=True, exist_ok=True)
    mesh_dir.mkdir(parents=True, exist_ok=True)
    for frame in frames:
        i = frame.index
        iio.imwrite(sequence_dir / "rgb" / f"rgb_{i}.png", np.round(frame.rgb * 255).astype(np.uint8))
        iio.imwrite(sequence_dir / "depth" / f"depth_{i}.png", np.round(frame.depth * 1000).astype(np.uint16))
        iio.imwrite(sequence_dir / "semantic_instance" / f"semantic_instance_{i}.png", frame.instance.astype(np.uint16))
        iio.imwrite(sequence_dir / "semantic_class" / f"semantic_class_{i}.png", frame.semantic.astype(np.uint16))
    (sequence_dir / "traj_w_c.txt").write_text(
        "".join(" ".join(f"{x:.12g}" for x in frame.T_wc.reshape(-1)) + "\n" for frame in frames))
    entries = []
    # as scenes.generator: scene.ply is the whole scene (objects + background)
    trimesh.util.concatenate([obj.mesh for obj in objects]).export(mesh_dir / "scene.ply")
    for obj in objects:
        if obj.instance_id:
            obj.mesh.export(mesh_dir / f"obj_{obj.instance_id}.ply")
            entries.append({"instance_id": obj.instance_id, "class_id": 10 + obj.instance_id, "category": obj.category,
                            "name": obj.name, "mesh": f"../meshes/obj_{obj.instance_id}.ply",
                            "T_world_object": np.eye(4).tolist(), "moved": False})
    K = frames[0].intrinsics
    classes = [{"id": 1, "name": "table"}] + [{"id": 10 + o.instance_id, "name": o.category} for o in objects
                                              if o.instance_id]
    scene_json = {"format": "priormap-sequence", "version": 1, "width": K.width, "height": K.height,
                  "intrinsics": {"fx": K.fx, "fy": K.fy, "cx": K.cx, "cy": K.cy}, "fps": 10.0,
                  "num_frames": len(frames), "depth_scale": 1000.0, "classes": classes, "background_classes": [1],
                  "objects": entries, "scene_mesh": "../meshes/scene.ply"}
    (sequence_dir / "scene.json").write_text(json.dumps(scene_json, indent=1))
    return sequence_dir


# --- the renderer follows the conventions the evaluation relies on --------------------------------

def test_rendered_depth_is_planar_z_and_reprojects_onto_the_surface():
    objects = tabletop_objects()
    T_wc = look_at((0.5, -0.4, 0.6), (0.0, 0.0, 0.0))
    frame = render(objects, SMALL_CAMERA, T_wc)
    v, u = np.nonzero(frame.instance == 1)
    origins, directions = pixel_rays(SMALL_CAMERA, T_wc, u, v)
    points = origins + frame.depth[v, u, None].astype(np.float64) * directions
    box = objects[1].mesh
    distance = point_to_surface_distance(box, points)
    assert len(points) > 100 and distance.max() < 1e-4  # float32 depth at ~0.8 m
    uv, z = project(points, SMALL_CAMERA, T_wc)
    np.testing.assert_allclose(uv, np.stack([u, v], 1), atol=1e-3)
    np.testing.assert_allclose(z, frame.depth[v, u], rtol=1e-5)


def test_written_sequence_reads_back_through_the_dataset_reader(tmp_path):
    from engine.datasets import open_sequence

    objects = tabletop_objects()
    frames = render_sequence(objects, orbit_poses(2))
    sequence = open_sequence(write_sequence(tmp_path, frames, objects))
    assert len(sequence) == 2 and [o.instance_id for o in sequence.objects] == [1, 2]
    back = sequence[1]
    np.testing.assert_array_equal(back.instance, frames[1].instance)
    np.testing.assert_allclose(back.depth, frames[1].depth, atol=0.0006)
    np.testing.assert_allclose(back.T_wc, frames[1].T_wc, atol=1e-9)
