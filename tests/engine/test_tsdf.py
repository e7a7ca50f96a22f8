"""Object-level TSDF baseline on the generator's smoke scene (a table with a mug and a bowl)."""
import numpy as np
import pytest

from kernels.common.atomic_io import write_json
from engine.baselines.tsdf import TSDFConfig, TSDFObjectMapper, gt_object_boxes, reconstruct_sequence
from engine.datasets import open_sequence
from engine.evaluation.config import EvaluationConfig
from engine.evaluation.metrics import point_to_surface_distance
from engine.evaluation.run import evaluate_run, load_mesh


@pytest.fixture(scope="session")
def smoke(tmp_path_factory):
    """(sequence, mapper after fusing every frame): 24 noiseless 320 x 240 frames."""
    from scenes.generator import generate_scene

    root = tmp_path_factory.mktemp("smoke")
    generated = generate_scene("smoke", root, frames=24, seed=0, width=320, height=240, progress=False)
    sequence = open_sequence(generated.sequence_dirs[0])
    return sequence, reconstruct_sequence(sequence, TSDFConfig())


@pytest.fixture(scope="session")
def smoke_metrics(smoke, tmp_path_factory):
    sequence, mapper = smoke
    run = tmp_path_factory.mktemp("tsdf_run")
    (run / "meshes").mkdir()
    for instance_id, mesh in mapper.meshes().items():
        mesh.export(run / "meshes" / f"obj_{instance_id}.ply")
    mapper.background_mesh().export(run / "scene.ply")
    write_json(run / "config.json", {"dataset": {"path": str(sequence.path)}, "method": "tsdf", "seed": 0})
    return evaluate_run(run, sequence.path, EvaluationConfig(object_density_per_m2=5e4, evaluate_scene=False))


def test_every_object_is_reconstructed_accurately_on_seen_parts(smoke_metrics):
    # Exact depth and masks: what remains is the marching-cubes interpolation on 5 mm voxels
    # (0.2-0.8 mm measured). A pose-convention or masking error shifts surfaces by centimetres;
    # depth read half a pixel off (Open3D's own pixel convention) gave 1.7-2.1 mm.
    objects = smoke_metrics["objects"]
    assert set(objects) == {"1", "2", "3"} and all(o["reconstructed"] for o in objects.values())
    for entry in objects.values():
        seen = entry["surface"]["seen"]
        assert seen["acc_cm"] < 0.14, entry["name"]
        assert seen["comp_cm"] < 1.0 and seen["cr_5cm_pct"] > 95.0, entry["name"]
    assert smoke_metrics["object_mean"]["surface"]["seen"]["acc_cm"] < 0.1


def test_frame_times_are_recorded_per_frame(smoke):
    sequence, mapper = smoke
    assert len(mapper.frame_times_s) == len(sequence) == mapper.frames_integrated
    assert all(t > 0 for t in mapper.frame_times_s)


def test_meshes_stay_in_the_known_boxes_and_carry_the_object_colours(smoke):
    sequence, mapper = smoke
    boxes = gt_object_boxes(sequence.objects, margin_m=mapper.config.box_margin_m)
    frames = [sequence[i] for i in range(0, len(sequence), 4)]
    for instance_id, mesh in mapper.meshes().items():
        low, high = boxes[instance_id]
        assert np.all(mesh.vertices >= low - 1e-9) and np.all(mesh.vertices <= high + 1e-9)
        colours = np.asarray(mesh.visual.vertex_colors)[:, :3] / 255.0
        pixels = np.concatenate([f.rgb[f.instance == instance_id] for f in frames])
        fused, seen = colours.mean(axis=0), pixels.mean(axis=0)
        # per-area mean of the mesh vs per-pixel mean of the images weigh shading differently (table
        # legs vs top), so compare hue exactly and brightness loosely; swapped channels or a wrong
        # scale fail both
        np.testing.assert_allclose(fused / fused.sum(), seen / seen.sum(), atol=0.03)
        assert 0.7 < fused.sum() / seen.sum() < 1.3


def test_background_holds_no_object(smoke):
    sequence, mapper = smoke
    background = mapper.background_mesh()
    assert background is not None and len(background.faces) > 100
    for info in sequence.objects[1:]:  # mug and bowl (the table top touches nothing else)
        gt = load_mesh(info.mesh, info.name)
        near = point_to_surface_distance(gt, background.vertices) < 0.01
        assert near.mean() < 0.01, info.name


def test_known_extent_crops_what_lies_outside(smoke):
    sequence, _ = smoke
    table = next(o for o in sequence.objects if o.category == "table")
    low, high = gt_object_boxes([table])[table.instance_id]
    top_half = (np.array([low[0], low[1], (low[2] + high[2]) / 2]), high)
    config = TSDFConfig(integrate_background=False, box_margin_m=0.0)
    mapper = TSDFObjectMapper(config, {table.instance_id: top_half})
    for position in range(0, len(sequence), 3):
        mapper.step(sequence[position])
    mesh = mapper.meshes()[table.instance_id]
    assert mesh.vertices[:, 2].min() >= top_half[0][2] - 1e-9
    assert mapper.background_mesh() is None


def test_config_and_boxes_are_validated():
    with pytest.raises(ValueError, match="object_voxel_m"):
        TSDFConfig(object_voxel_m=0.0)
    with pytest.raises(ValueError, match="instance 4"):
        TSDFObjectMapper(TSDFConfig(), {4: (np.ones(3), np.zeros(3))})


def test_fusion_reads_each_voxel_from_the_pixel_it_projects_nearest_to():
    """A plane tilted 60 degrees from the view axis, depth rendered in the project's pixel
    convention (centres at integers): the fused surface lies on the plane. Read half a pixel off
    (Open3D's own convention), every point moves ~1.4 mm along the normal at 1 m."""
    from engine.datasets.frame import Frame
    from kernels.common.camera import Intrinsics

    intrinsics = Intrinsics(fx=300.0, fy=300.0, cx=159.5, cy=119.5, width=320, height=240)
    normal = np.array([np.sin(np.radians(60.0)), 0.0, -np.cos(np.radians(60.0))])
    point_on_plane = np.array([0.0, 0.0, 1.0])
    mapper = TSDFObjectMapper(TSDFConfig(integrate_background=False))
    u, v = np.meshgrid(np.arange(320.0), np.arange(240.0))
    for shift in (-0.06, -0.03, 0.0, 0.03, 0.06):  # a few camera positions along x (world = camera 0 + shift)
        origin = np.array([shift, 0.0, 0.0])
        rays = np.stack([(u - intrinsics.cx) / intrinsics.fx, (v - intrinsics.cy) / intrinsics.fy, np.ones_like(u)], -1)
        depth = ((point_on_plane - origin) @ normal) / (rays @ normal)  # planar z along each pixel's ray
        instance = np.where((np.abs(rays[..., 0] * depth) < 0.12) & (np.abs(rays[..., 1] * depth) < 0.12), 1, 0)
        pose = np.eye(4)
        pose[:3, 3] = origin
        mapper.step(Frame(index=0, rgb=np.full((240, 320, 3), 0.5, np.float32), depth=depth.astype(np.float32),
                          instance=instance.astype(np.int32), semantic=None, T_wc=pose, intrinsics=intrinsics))
    vertices = np.asarray(mapper.meshes()[1].vertices)
    signed = (vertices - point_on_plane) @ normal
    assert len(vertices) > 500
    assert abs(np.median(signed)) < 3e-4, np.median(signed)
