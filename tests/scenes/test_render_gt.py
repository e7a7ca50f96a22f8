"""Rendered depth and masks agree with the exported GT meshes (ray casting, back-projection)."""
import numpy as np
import open3d as o3d
import pytest
import trimesh

from tests.scenes.conftest import load_sequence, pixel_rays


def room_quads(room: dict) -> trimesh.Trimesh:
    """Floor and four walls of a scene.json 'room', built independently of the generator."""
    sx, sy = np.array(room["size"]) / 2
    h = room["wall_height"]
    quads = [
        [[-sx, -sy, 0], [sx, -sy, 0], [sx, sy, 0], [-sx, sy, 0]],
        [[sx, -sy, 0], [sx, sy, 0], [sx, sy, h], [sx, -sy, h]],
        [[-sx, -sy, 0], [-sx, sy, 0], [-sx, sy, h], [-sx, -sy, h]],
        [[-sx, sy, 0], [sx, sy, 0], [sx, sy, h], [-sx, sy, h]],
        [[-sx, -sy, 0], [sx, -sy, 0], [sx, -sy, h], [-sx, -sy, h]],
    ]
    vertices = np.array(quads, dtype=np.float64).reshape(-1, 3)
    faces = np.array([[4 * q, 4 * q + 1, 4 * q + 2] for q in range(5)] + [[4 * q, 4 * q + 2, 4 * q + 3] for q in range(5)])
    return trimesh.Trimesh(vertices, faces, process=False)


def raycasting_scene(sequence_dir, manifest):
    scene = o3d.t.geometry.RaycastingScene()
    geometry_to_instance = {}
    for obj in manifest["objects"]:
        mesh = trimesh.load(sequence_dir / obj["mesh"], process=False)
        gid = scene.add_triangles(o3d.core.Tensor(mesh.vertices.astype(np.float32)),
                                  o3d.core.Tensor(mesh.faces.astype(np.uint32)))
        geometry_to_instance[gid] = obj["instance_id"]
    room = room_quads(manifest["room"])
    gid = scene.add_triangles(o3d.core.Tensor(room.vertices.astype(np.float32)), o3d.core.Tensor(room.faces.astype(np.uint32)))
    geometry_to_instance[gid] = 0
    return scene, geometry_to_instance


def cast(scene, geometry_to_instance, manifest, T_wc):
    rays_cam = pixel_rays(manifest)
    directions = rays_cam @ T_wc[:3, :3].T
    origins = np.broadcast_to(T_wc[:3, 3], directions.shape)
    result = scene.cast_rays(o3d.core.Tensor(np.concatenate([origins, directions], -1).astype(np.float32)))
    t_hit = result["t_hit"].numpy().astype(np.float64)  # ray direction has camera z = 1: t is planar depth
    ids = result["geometry_ids"].numpy()
    lookup = np.vectorize(lambda g: geometry_to_instance.get(int(g), -1))
    return t_hit, lookup(ids)


@pytest.mark.parametrize("which", [0, 1])
def test_instance_masks_and_depth_match_ray_cast_of_gt_meshes(smoke_scene, which):
    sequence_dir = smoke_scene.sequence_dirs[which]  # seq0 and seq1_rearranged (its own GT meshes)
    seq = load_sequence(sequence_dir)
    scene, mapping = raycasting_scene(sequence_dir, seq["manifest"])
    agree, total, depth_errors = 0, 0, []
    for i, T_wc in enumerate(seq["poses"]):
        t_hit, instance = cast(scene, mapping, seq["manifest"], T_wc)
        instance = np.where(np.isfinite(t_hit), instance, 0)
        agree += int((instance == seq["instance"][i]).sum())
        total += instance.size
        both = np.isfinite(t_hit) & (seq["depth"][i] > 0)
        depth_errors.append(np.abs(t_hit[both] - seq["depth"][i][both]))
        assert np.all(seq["depth"][i][~np.isfinite(t_hit)] == 0), "depth where no GT surface exists"
    assert agree / total > 0.995
    errors = np.concatenate(depth_errors)
    assert np.median(errors) < 0.0006  # millimetre quantisation of the PNG: <= 0.5 mm plus rasterisation
    assert np.mean(errors < 0.002) > 0.99
    assert len(np.unique(seq["instance"])) > 1, "no object visible: the test would be vacuous"


def test_back_projected_object_depth_lands_on_its_gt_mesh(smoke_scene):
    sequence_dir = smoke_scene.sequence_dirs[0]
    seq = load_sequence(sequence_dir)
    rays = pixel_rays(seq["manifest"])
    checked = 0
    for obj in seq["manifest"]["objects"]:
        mesh = trimesh.load(sequence_dir / obj["mesh"], process=False)
        scene = o3d.t.geometry.RaycastingScene()
        scene.add_triangles(o3d.core.Tensor(mesh.vertices.astype(np.float32)), o3d.core.Tensor(mesh.faces.astype(np.uint32)))
        points = []
        for i, T_wc in enumerate(seq["poses"]):
            mask = (seq["instance"][i] == obj["instance_id"]) & (seq["depth"][i] > 0)
            camera_points = rays[mask] * seq["depth"][i][mask][:, None]
            points.append(camera_points @ T_wc[:3, :3].T + T_wc[:3, 3])
        points = np.concatenate(points)
        if len(points) < 20:
            continue
        distance = scene.compute_distance(o3d.core.Tensor(points.astype(np.float32))).numpy()
        assert np.median(distance) < 0.001, obj["name"]
        assert np.percentile(distance, 99) < 0.005, obj["name"]
        checked += 1
    assert checked >= 2


def test_class_image_is_the_class_of_each_instance_and_background_classes(smoke_scene):
    seq = load_sequence(smoke_scene.sequence_dirs[0])
    manifest = seq["manifest"]
    class_of = {o["instance_id"]: o["class_id"] for o in manifest["objects"]}
    names = {c["id"]: c["name"] for c in manifest["classes"]}
    for obj in manifest["objects"]:
        assert names[obj["class_id"]] == obj["category"]
        on = seq["instance"] == obj["instance_id"]
        assert np.all(seq["semantic"][on] == class_of[obj["instance_id"]])
    background = seq["semantic"][seq["instance"] == 0]
    assert set(np.unique(background)) <= set(manifest["background_classes"])
    floor_id = next(c["id"] for c in manifest["classes"] if c["name"] == "floor")
    assert np.any(background == floor_id)
