"""End-to-end mapper tests on the generated smoke scene (3 objects), CPU, reduced settings."""
import json

import numpy as np
import pytest
import trimesh

from engine.config import load_config
from engine.datasets import DatasetError, open_sequence
from engine.run import reconstruct

pytestmark = pytest.mark.slow  # end to end: whole runs, library builds or CLI processes

# Small but real: every setting not named here is the paper's. Background grid = object grid
# so both share one compiled kernel set.
SMALL = {
    "sampling": {"rays_per_object": 768, "keyframes_per_step": 4},
    "keyframes": {"object_interval": 5, "background_interval": 10},
    "optim": {"steps_per_frame": 4, "grid_lr": 0.02, "mlp_lr": 0.002},
    "background": {"rays": 512, "grid_base_resolution": 16, "grid_levels": 3},
    "meshing": {"voxel_size_m": 0.005},
    "checkpoint": {"every_n_frames": 10},
}
FRAMES = 20
SMALL_SPEC_RESOLUTIONS = load_config(SMALL).model.spec(14).resolutions


@pytest.fixture(scope="module")
def full_run(smoke_scene, tmp_path_factory):
    out = tmp_path_factory.mktemp("mapper") / "run"
    result = reconstruct(smoke_scene / "seq0", out, config=load_config(SMALL), frames=FRAMES, progress=False)
    return out, result


def test_every_object_gets_an_accurate_mesh(full_run, smoke_scene):
    from engine.evaluation.config import EvaluationConfig
    from engine.evaluation.run import evaluate_run

    out, result = full_run
    sequence = open_sequence(smoke_scene / "seq0")
    for info in sequence.objects:
        assert (out / "meshes" / f"obj_{info.instance_id}.ply").exists(), f"no mesh for object {info.instance_id}"
    assert (out / "scene.ply").exists()
    metrics = evaluate_run(out, smoke_scene, EvaluationConfig(frame_stride=3, evaluate_scene=False))
    finest = max(SMALL_SPEC_RESOLUTIONS) - 1
    for info in sequence.objects:
        seen = metrics["objects"][str(info.instance_id)]["surface"]["seen"]
        # A model cannot place a surface more finely than about one cell of its finest grid
        # level: the grid spans the object's box (longest side + 10 % margin). Bound: 1.5 cells,
        # at least 1 cm. Small objects (mug, bowl: cells of ~4 mm) must be within 1 cm; the
        # table (cells of ~2.6 cm) within ~4 cm. A pose or transform convention error is off by
        # far more, and leaves completion near zero.
        # Measured (20 frames, seen parts): table 0.26 cm and 86.5 % within 5 cm, mug 0.30 cm,
        # bowl 0.33 cm, both 100 %; after 30 frames the table reached 92.0 %.
        extent = trimesh.load(info.mesh, force="mesh").extents.max()
        bound_cm = max(1.0, 1.5 * 100 * 1.1 * extent / finest)
        assert seen["acc_cm"] < bound_cm, (info.instance_id, bound_cm, seen)
        assert seen["cr_5cm_pct"] > 80.0, (info.instance_id, seen)


def test_run_folder_contents(full_run):
    out, result = full_run
    config = json.loads((out / "config.json").read_text())
    assert config["mapper"]["sampling"]["rays_per_object"] == 768 and config["method"] == "ours"
    timings = json.loads((out / "timings.json").read_text())
    assert len(timings["per_frame"]) == FRAMES
    assert {"data", "warp", "optimisation"} <= set(timings["per_frame"][-1])
    losses = [json.loads(line) for line in (out / "losses.jsonl").read_text().splitlines()]
    assert len(losses) == FRAMES
    first = next(row for row in losses if row["losses"])
    last = losses[-1]
    for key in first["losses"]:
        assert last["losses"][key][3] < first["losses"][key][3], "the total loss of every model falls"


def test_objects_json_lists_every_object_with_its_mesh(full_run, smoke_scene):
    out, result = full_run
    report = json.loads((out / "objects.json").read_text())
    gt_ids = {info.instance_id for info in open_sequence(smoke_scene / "seq0").objects}
    assert {row["instance_id"] for row in report["objects"]} == gt_ids
    for row in report["objects"]:
        assert row["status"] == "mesh" and row["faces"] == len(result.meshes[row["instance_id"]].faces)
        # steps of the frames, then up to optim.finish_min_steps when the stream ends
        finish_steps = load_config(SMALL).optim.finish_min_steps
        assert finish_steps <= row["trained_steps"] <= max(FRAMES * SMALL["optim"]["steps_per_frame"], finish_steps)
        assert row["sighting"]["frames_over_threshold"] > 0
    assert report["without_mesh"] == [] and report["frames"] == FRAMES


def test_each_mesh_is_cut_at_the_surface_its_object_rests_on(full_run, smoke_scene):
    """meshing.cut_at_support: the support height each object's keyframes show is its GT mesh's
    lowest point (the generator lets every object come to rest on its support), and its mesh
    reaches no lower."""
    out, result = full_run
    report = {row["instance_id"]: row for row in json.loads((out / "objects.json").read_text())["objects"]}
    scene = json.loads((smoke_scene / "seq0" / "scene.json").read_text())
    on_objects = 0
    for info, listed in zip(open_sequence(smoke_scene / "seq0").objects, scene["objects"]):
        height = report[info.instance_id]["support_height_m"]
        if listed["support"] != "floor":
            on_objects += 1
            assert height is not None, f"{info.name} stands on {listed['support']}: no support found"
        if height is not None:
            lowest = trimesh.load(info.mesh, force="mesh").bounds[0][2]
            assert abs(height - lowest) < 0.002, (info.name, height, lowest)
            assert np.asarray(result.meshes[info.instance_id].vertices)[:, 2].min() > height - 1e-4
    assert on_objects >= 2


def test_mirror_planes_pass_through_each_objects_axis(full_run, smoke_scene):
    """meshing.mirror_symmetry: the smoke scene's objects (a table, a mug, a bowl) are mirror-
    symmetric about vertical planes through their GT origin; every plane found passes within 1 cm
    of it, and the table's completes lattice nodes its keyframes do not observe."""
    out, _ = full_run
    report = {row["instance_id"]: row for row in json.loads((out / "objects.json").read_text())["objects"]}
    scene = json.loads((smoke_scene / "seq0" / "scene.json").read_text())
    found = 0
    for listed in scene["objects"]:
        row = report[listed["instance_id"]]
        origin = np.asarray(listed["T_world_object"], np.float64)[:3, 3]
        for plane in row["mirror_planes"]:
            found += 1
            assert abs(np.dot(plane["normal"], origin) - plane["offset_m"]) < 0.01, (listed["name"], plane)
            assert plane["contradiction"] <= plane["contradiction_floor"] + load_config(SMALL).meshing.mirror_max_contradiction
    table = report[next(listed["instance_id"] for listed in scene["objects"] if listed["category"] == "table")]
    assert table["mirror_planes"] and table["nodes_mirrored"] > 0, "the table's symmetry completes it"
    assert found >= 2


def test_meshes_are_clipped_to_the_region_clip_region_names(full_run, smoke_scene):
    """The run's final state re-meshed with each meshing.clip_region: 'box' keeps every vertex in
    the object's box, 'observed' in the box grown over the object's seen voxels, 'cube' (the
    paper) leaves parts outside the box."""
    import dataclasses

    from engine import checkpoint
    from engine.backend import select
    from engine.mapper import Mapper
    from engine.meshing import lattice_side
    from engine.objects import box_in_cube, cube_transform

    out, _ = full_run
    config = load_config(SMALL)
    sequence = open_sequence(smoke_scene / "seq0")
    mapper = Mapper(config, sequence.intrinsics, sequence.intrinsics.height, sequence.intrinsics.width,
                    warp_device=select(config.backend).warp_device)
    arrays, header = checkpoint.load(out / "checkpoint.npz")
    mapper.load_state_dict(arrays, header["mapper"])
    meshes = {}
    for region in ("cube", "box", "observed"):
        # the cut itself: vertices moved onto the depth afterwards may leave it by up to refine_max_shift_m
        mapper.config = dataclasses.replace(config, meshing=dataclasses.replace(config.meshing, clip_region=region,
                                                                                 refine_to_depth=False))
        meshes[region] = mapper.meshes()
    outside_box = 0
    for instance_id, record in mapper.records.items():
        world_to_cube = record.world_to_cube()

        def in_cube(mesh):
            return np.asarray(mesh.vertices) @ world_to_cube[:, :3].T + world_to_cube[:, 3]

        box = box_in_cube(cube_transform(record.lower, record.upper), record.lower, record.upper)
        observed = mapper._mesh_region(record)  # the mapper's config says 'observed' now
        assert np.all(observed[:3] <= box[:3] + 1e-12) and np.all(observed[3:] >= box[3:] - 1e-12)
        # The cut lies on the first lattice plane on or outside each face: within one spacing.
        spacing = 1.0 / (lattice_side(world_to_cube, config.meshing.voxel_size_m, config.meshing.max_lattice_side) - 1)
        for region, bounds in (("box", box), ("observed", observed)):
            points = in_cube(meshes[region][instance_id])
            assert np.all(points >= bounds[:3] - spacing - 1e-9), (region, instance_id)
            assert np.all(points <= bounds[3:] + spacing + 1e-9), (region, instance_id)
        points = in_cube(meshes["cube"][instance_id])
        outside_box += int(np.any((points < box[:3] - 2 * spacing) | (points > box[3:] + 2 * spacing)))
    assert outside_box >= 1, "the paper's extraction meshes parts outside the box"


def test_resumed_run_matches_uninterrupted_run(full_run, smoke_scene, tmp_path, monkeypatch):
    from engine import mapper as mapper_module

    out, _ = full_run
    interrupted = tmp_path / "run"
    original_step = mapper_module.Mapper.step

    def dying_step(self, frame):
        if self.frames_seen == 15:  # 5 frames past the checkpoint at frame 10, redone on resume
            raise KeyboardInterrupt("simulated kill")
        return original_step(self, frame)

    monkeypatch.setattr(mapper_module.Mapper, "step", dying_step)
    with pytest.raises(KeyboardInterrupt):
        reconstruct(smoke_scene / "seq0", interrupted, config=load_config(SMALL), frames=FRAMES, progress=False)
    monkeypatch.setattr(mapper_module.Mapper, "step", original_step)
    assert (interrupted / "checkpoint.npz").exists()
    reconstruct(smoke_scene / "seq0", interrupted, config=load_config(SMALL), frames=FRAMES, resume=True,
                progress=False)
    from engine import checkpoint
    want, _ = checkpoint.load(out / "checkpoint.npz")
    got, _ = checkpoint.load(interrupted / "checkpoint.npz")
    # Float atomics (gradient scatters, reduction tiles) make CPU runs reproducible only up to
    # summation order. Adam turns the sign noise of near-zero gradients into full steps, so some
    # rarely-seen grid vertices drift by several learning rates: between runs we measured a max of
    # 0.07-0.32 and a mean of 6e-6-2e-4. A resume that loses state moves every parameter: resetting
    # the draws' step counter on resume gave a mean of 2.8e-2. The bound sits between the two.
    classes = sorted(key for key in want if key.startswith("objects"))  # every size class's models
    assert classes == sorted(key for key in got if key.startswith("objects"))
    for key in classes:
        for group in ("grid_shape", "mlp_geometry", "grid_color", "mlp_color"):
            a, b = want[key][group], got[key][group]
            difference = np.abs(a.astype(np.float64) - b)
            assert difference.mean() < 2e-3, (key, group, difference.max(), difference.mean())
        np.testing.assert_array_equal(want[key]["steps"], got[key]["steps"])
    losses_a = [json.loads(line) for line in (out / "losses.jsonl").read_text().splitlines()]
    losses_b = [json.loads(line) for line in (interrupted / "losses.jsonl").read_text().splitlines()]
    assert len(losses_a) == len(losses_b) == FRAMES
    for row_a, row_b in zip(losses_a, losses_b):
        assert row_a["created"] == row_b["created"] and row_a["grew"] == row_b["grew"]
    for key, value in losses_a[-1]["losses"].items():
        assert abs(losses_b[-1]["losses"][key][3] - value[3]) < 0.1 * value[3], key
    # The mask sightings and training step counts behind objects.json survive the resume.
    facts = lambda run: [(row["sighting"], row["trained_steps"], row["created_frame"])  # noqa: E731
                         for row in json.loads((run / "objects.json").read_text())["objects"]]
    assert facts(out) == facts(interrupted)


# Finest cells of 5 mm: the mug (13.7 cm) starts in the smallest class, the bowl (18 cm) in the
# middle one and the table in the largest; the mug is grown into the middle class at frame 6.
# Checkpoints every 4 frames: the one the resume starts from (frame 8) holds the changed layout.
# The meshes are not under test: a 2 cm lattice.
CLASS_CHANGE = dict(SMALL, model={"finest_cell_m": 0.005}, checkpoint={"every_n_frames": 4},
                    meshing={"voxel_size_m": 0.02})


@pytest.mark.xdist_group("mapper-size-class-resume")  # long: a group of its own
def test_resume_across_a_size_class_change(smoke_scene, tmp_path, monkeypatch):
    from engine import checkpoint
    from engine import mapper as mapper_module

    original_step = mapper_module.Mapper.step
    kill_at = None

    def step(self, frame):
        if self.frames_seen == kill_at:
            raise KeyboardInterrupt("simulated kill")
        if self.frames_seen == 6:
            mug = self.records[2]
            extent = mug.upper - mug.lower
            self._grow([mug], [(mug.lower - 0.5 * extent, mug.upper + 0.5 * extent)], self.frames_seen)
        return original_step(self, frame)

    monkeypatch.setattr(mapper_module.Mapper, "step", step)
    frames = 10
    reconstruct(smoke_scene / "seq0", tmp_path / "whole", config=load_config(CLASS_CHANGE), frames=frames,
                progress=False)
    kill_at = 9
    with pytest.raises(KeyboardInterrupt):
        reconstruct(smoke_scene / "seq0", tmp_path / "resumed", config=load_config(CLASS_CHANGE), frames=frames,
                    progress=False)
    kill_at = None
    _, header = checkpoint.load(tmp_path / "resumed" / "checkpoint.npz")
    assert header["mapper"]["frames_seen"] == 8
    reconstruct(smoke_scene / "seq0", tmp_path / "resumed", config=load_config(CLASS_CHANGE), frames=frames,
                resume=True, progress=False)
    want, want_header = checkpoint.load(tmp_path / "whole" / "checkpoint.npz")
    got, got_header = checkpoint.load(tmp_path / "resumed" / "checkpoint.npz")
    classes = {row["instance_id"]: (row["size_class"], row["slot"]) for row in want_header["mapper"]["records"]}
    assert classes == {1: (2, 0), 2: (1, 1), 3: (1, 0)}, classes   # the mug moved up, into a free row
    assert classes == {row["instance_id"]: (row["size_class"], row["slot"]) for row in got_header["mapper"]["records"]}
    assert {"objects", "objects_class1", "objects_class2"} <= set(got)
    for key in ("objects", "objects_class1", "objects_class2"):
        np.testing.assert_array_equal(want[key]["steps"], got[key]["steps"])
        for group in ("grid_shape", "mlp_geometry", "grid_color", "mlp_color"):
            # The bound of test_resumed_run_matches_uninterrupted_run (float atomics).
            difference = np.abs(want[key][group].astype(np.float64) - got[key][group])
            assert difference.mean() < 2e-3, (key, group, difference.max(), difference.mean())


def test_resume_refuses_a_different_config(full_run, smoke_scene):
    from engine.run import RunError

    out, _ = full_run
    other = dict(SMALL, seed=1)
    with pytest.raises(RunError, match="differs"):
        reconstruct(smoke_scene / "seq0", out, config=load_config(other), frames=FRAMES, resume=True, progress=False)


def _trained_mapper(smoke_scene, frames=12, **overrides):
    from engine.backend import select
    from engine.mapper import Mapper

    config = load_config(SMALL, **overrides)
    backend = select(config.backend)
    sequence = open_sequence(smoke_scene / "seq0")
    mapper = Mapper(config, sequence.intrinsics, sequence.intrinsics.height, sequence.intrinsics.width,
                    warp_device=backend.warp_device)
    reports = [mapper.step(sequence[i]) for i in range(frames)]
    return mapper, sequence, reports


# 12 frames x 12 steps: enough for the mug to converge, so its box border is empty space.
CONVERGED_MUG_OPTIM = dict(SMALL["optim"], steps_per_frame=12)


@pytest.fixture(scope="module")
def converged_mug(smoke_scene):
    """(state_dict arrays, header, sequence, step reports) of SMALL trained 12 frames x 12 steps;
    the box-growth and size-class tests each restore their own copy (`_restored`)."""
    mapper, sequence, reports = _trained_mapper(smoke_scene, optim=CONVERGED_MUG_OPTIM)
    arrays, header = mapper.state_dict()
    return arrays, header, sequence, reports


def _restored(converged_mug, **overrides):
    """A fresh mapper holding the converged_mug state, under SMALL + CONVERGED_MUG_OPTIM + overrides."""
    from engine.backend import select
    from engine.mapper import Mapper

    arrays, header, sequence, reports = converged_mug
    config = load_config(SMALL, optim=CONVERGED_MUG_OPTIM, **overrides)
    mapper = Mapper(config, sequence.intrinsics, sequence.intrinsics.height, sequence.intrinsics.width,
                    warp_device=select(config.backend).warp_device)
    mapper.load_state_dict(arrays, header)
    return mapper, sequence, reports


def _render_depth(mapper, record, frame):
    from kernels.taichi.field import render_image

    group = mapper.group_of(record)
    models = group.models
    K = frame.intrinsics
    _, depth, mask = render_image(group.kernels, models.grid_shape, models.grid_color, models.mlp_geometry,
                                  models.mlp_color, models.world_to_cube, record.slot, frame.T_wc,
                                  K.fx, K.fy, K.cx, K.cy, K.width, K.height)
    return np.asarray(depth), np.asarray(mask)


@pytest.mark.xdist_group("mapper-converged-mug")  # with the fixture's other users; see tests/conftest.py
@pytest.mark.parametrize("reinitialise", [False, True])
def test_box_growth_resamples_grids_and_keeps_the_rendered_depth(converged_mug, reinitialise):
    # The growth under test is the one below; the training before it grew boxes with resampling.
    mapper, sequence, reports = _restored(converged_mug, objects={"reinitialise_on_growth": reinitialise})
    assert any(report.grew for report in reports), "boxes grow while the camera discovers the objects"
    assert any(record.growths > 0 for record in mapper.records.values())
    record = mapper.records[2]  # the mug
    frame = sequence[len(reports) - 1]
    on_object = (frame.instance == record.instance_id) & (frame.depth > 0)
    assert on_object.sum() > 50, "the mug is in view"
    depth_before, mask_before = _render_depth(mapper, record, frame)
    error_before = np.median(np.abs(depth_before[on_object] - frame.depth[on_object]))
    assert error_before < 0.01, "the trained mug renders at its measured depth"
    extent = record.upper - record.lower
    mapper._grow([record], [(record.lower - 0.3 * extent, record.upper + 0.3 * extent)], frame_index=len(reports))
    depth_after, mask_after = _render_depth(mapper, record, frame)
    error_after = np.median(np.abs(depth_after[on_object] - frame.depth[on_object]))
    silhouette_kept = np.mean(mask_after[on_object] > 0.5)
    if reinitialise:
        # Fresh grids forget the surface: the mug no longer renders where it was measured.
        assert error_after > 0.02 or silhouette_kept < 0.5, (error_after, silhouette_kept)
    else:
        # Interpolated grids describe the same field in the bigger box: the mug stays in place.
        assert silhouette_kept > 0.95 and error_after < error_before + 0.005, (error_before, error_after)


def _occupancy(mapper, record, points):
    group = mapper.group_of(record)
    occupancy, _ = group.kernels.query_points(group.models, points, record.slot, points_are_world=True,
                                              with_color=False)
    return np.asarray(occupancy)


@pytest.mark.xdist_group("mapper-converged-mug")
def test_finish_trains_objects_short_of_finish_min_steps_and_no_other(converged_mug):
    """End of the stream: an object with fewer than optim.finish_min_steps steps (as one created in
    the last frames) trains up to it; the other objects and the background are left as they are;
    a second call adds nothing."""
    mapper, sequence, reports = _restored(converged_mug)
    target = mapper.config.optim.finish_min_steps
    assert target > 0 and all(record.trained_steps >= target for record in mapper.records.values())
    assert mapper.finish() == {}
    young, other = mapper.records[2], next(r for i, r in mapper.records.items() if i != 2)
    young.trained_steps = target - 3
    other_steps, steps_before = other.trained_steps, mapper.step_count
    background_steps = mapper.background_record.trained_steps

    def occupancy(record):
        group = mapper.group_of(record)
        points = (record.lower + record.upper) / 2 + np.linspace(-0.02, 0.02, 9)[:, None]
        return np.asarray(group.kernels.query_points(group.models, points, record.slot, points_are_world=True,
                                                     with_color=False)[0])

    young_before, other_before = occupancy(young), occupancy(other)
    assert mapper.finish() == {2: 3}
    assert young.trained_steps == target and other.trained_steps == other_steps
    assert mapper.step_count == steps_before + 3
    assert mapper.background_record.trained_steps == background_steps
    assert not np.allclose(occupancy(young), young_before), "the young object was trained"
    np.testing.assert_array_equal(occupancy(other), other_before)
    assert mapper.finish() == {}


@pytest.mark.xdist_group("mapper-converged-mug")
def test_a_size_class_change_keeps_the_surface(converged_mug):
    """The trained mug moved to the largest size class (grids resampled at 3x the vertices per side,
    MLPs kept) renders at the same depth and has the same occupancy at fixed points."""
    mapper, sequence, reports = _restored(converged_mug)
    record = mapper.records[2]  # the mug
    assert record.size_class == 0, "a 10 cm mug has 3 mm cells in the smallest class"
    frame = sequence[len(reports) - 1]
    on_object = (frame.instance == record.instance_id) & (frame.depth > 0)
    depth_before, _ = _render_depth(mapper, record, frame)
    error_before = np.median(np.abs(depth_before[on_object] - frame.depth[on_object]))
    assert error_before < 0.01, "the trained mug renders at its measured depth"
    # Fixed points: a 4 mm lattice over the mug's box (object frame = world frame, no prior).
    axes = [np.arange(lo, hi, 0.004) for lo, hi in zip(record.lower, record.upper)]
    points = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
    before = _occupancy(mapper, record, points)
    steps_before = mapper.group_of(record).models.get_object(record.slot)["step"]
    largest = len(mapper.class_specs) - 1
    mapper._change_class([record], largest, frame_index=len(reports))
    assert record.size_class == largest
    assert mapper.group_of(record).models.get_object(record.slot)["step"] == steps_before
    after = _occupancy(mapper, record, points)
    depth_after, mask_after = _render_depth(mapper, record, frame)
    error_after = np.median(np.abs(depth_after[on_object] - frame.depth[on_object]))
    # Every new vertex holds the old field's value at its position, so the two fields differ only
    # inside the new cells that straddle an old cell face, where the old trilinear field has a
    # kink: the embedding moves by a fraction of one old cell's change, small against the
    # occupancy MLP's transition. Measured here (f32, 25 515 points): median |change| 1e-4, 99th
    # percentile 0.028, largest 0.14, 0.19 % of the points cross the 0.5 level, rendered depth
    # error 1.213 -> 1.211 mm. The bounds leave 5-100x of that; a transfer that loses the grids
    # or the MLPs, or misplaces the new grid by a cell, moves occupancy by O(0.5) at the surface.
    difference = np.abs(after - before)
    assert np.median(difference) < 0.01 and np.quantile(difference, 0.99) < 0.15, difference.max()
    assert np.mean((after > 0.5) != (before > 0.5)) < 0.01
    assert np.mean(mask_after[on_object] > 0.5) > 0.95 and error_after < error_before + 0.002, \
        (error_before, error_after)


def _with_a_small_bowl(smoke_scene, folder, pixels=60):
    """A copy of the smoke sequence whose masks keep at most `pixels` pixels of the bowl (id 3)."""
    import shutil

    import imageio.v3 as iio

    sequence_dir = folder / "seq0"
    shutil.copytree(smoke_scene / "seq0", sequence_dir)
    shutil.copytree(smoke_scene / "meshes", folder / "meshes")
    for path in sorted((sequence_dir / "semantic_instance").glob("*.png")):
        instance = iio.imread(path)
        rows, cols = np.nonzero(instance == 3)
        instance[rows[pixels:], cols[pixels:]] = 0
        iio.imwrite(path, instance)
    return sequence_dir


def test_small_objects_are_skipped_with_a_log_line(smoke_scene, tmp_path):
    sequence_dir = _with_a_small_bowl(smoke_scene, tmp_path)  # 4 frames of 60 pixels: 240 < 500 in sum
    lines = []
    config = load_config(SMALL, optim={"steps_per_frame": 1}, background={"enabled": False})
    reconstruct(sequence_dir, tmp_path / "run", config=config, frames=4, progress=False, log=lines.append)
    assert any("instance 3 skipped" in line for line in lines), lines
    assert sum("instance 3 skipped" in line for line in lines) == 1, "logged once, not every frame"
    assert not (tmp_path / "run" / "meshes" / "obj_3.ply").exists()
    report = json.loads((tmp_path / "run" / "objects.json").read_text())
    rows = {row["instance_id"]: row for row in report["objects"]}
    assert rows[3]["status"] == "below_pixel_threshold" and rows[3]["sighting"]["max_mask_pixels"] <= 60
    assert 3 in report["without_mesh"]
    for instance_id, row in rows.items():  # 4 steps: the others have a mesh or are reported as too young
        has_file = (tmp_path / "run" / "meshes" / f"obj_{instance_id}.ply").exists()
        assert (row["status"] == "mesh") == has_file, row
        assert row["status"] in ("mesh", "below_pixel_threshold", "too_few_steps"), row


def _with_a_spurious_blob(sequence_dir, instance_id=9, frames=(0, 1), last_frame=8, side=12):
    """Label a 12 px square of background `instance_id` in `frames`: a wrong id on a patch of the
    floor or wall, which the frames up to `last_frame` see as background everywhere else."""
    import imageio.v3 as iio

    def images(frame):
        return (sequence_dir / "semantic_instance" / f"semantic_instance_{frame}.png",
                iio.imread(sequence_dir / "depth" / f"depth_{frame}.png"))

    background = np.ones_like(iio.imread(images(0)[0]), bool)
    for frame in range(last_frame):
        path, depth = images(frame)
        background &= (iio.imread(path) == 0) & (depth > 0)
    height, width = background.shape
    windows = [(v, u) for v in range(0, height - side, 4) for u in range(0, width - side, 4)
               if background[v:v + side, u:u + side].all()]
    v, u = min(windows, key=lambda w: (w[0] - height / 2) ** 2 + (w[1] - width / 2) ** 2)
    for frame in frames:
        path, _ = images(frame)
        instance = iio.imread(path)
        instance[v:v + side, u:u + side] = instance_id
        iio.imwrite(path, instance)


def test_small_and_spurious_objects(smoke_scene, tmp_path):
    """Two masks the paper's rule gets wrong, in one run. The bowl shows at most 60 mask pixels a
    frame (< 100): two frames' 120 create it, and it ends with a mesh on the real bowl (without the
    sum, the paper's rule, it gets no model: test_small_objects_are_skipped_with_a_log_line, whose 4
    frames sum to less than 500). A 144-pixel blob of id 9 on the background in frames 0 and 1 gets
    a box, and is not meshed: the 6 frames after see its place as background."""
    from engine.evaluation.metrics import point_to_surface_distance

    sequence_dir = _with_a_small_bowl(smoke_scene, tmp_path)
    _with_a_spurious_blob(sequence_dir)
    # one step a frame, then the end of the stream tops every object up to finish_min_steps (100)
    config = load_config(SMALL, background={"enabled": False}, objects={"min_accumulated_pixels": 120},
                         optim={"steps_per_frame": 1})
    reconstruct(sequence_dir, tmp_path / "run", config=config, frames=8, progress=False)
    rows = {row["instance_id"]: row for row in json.loads((tmp_path / "run" / "objects.json").read_text())["objects"]}
    assert rows[3]["status"] == "mesh" and rows[3]["created_frame"] == 2, rows[3]  # counted in frames 1 and 2
    assert rows[3]["sighting"]["max_mask_pixels"] <= 60
    mesh = trimesh.load(tmp_path / "run" / "meshes" / "obj_3.ply", process=False)
    distance = point_to_surface_distance(trimesh.load(tmp_path / "meshes" / "obj_3.ply", process=False),
                                         np.asarray(mesh.vertices))
    assert np.median(distance) < 0.01, np.median(distance)
    assert rows[9]["created_frame"] == 1 and rows[9]["status"] == "outvoted", rows[9]
    assert rows[9]["reason"].startswith("spurious mask: ")
    assert not (tmp_path / "run" / "meshes" / "obj_9.ply").exists()
    assert all(rows[i]["status"] == "mesh" for i in (1, 2, 3)), rows


def test_reader_errors_surface_unchanged(smoke_scene, tmp_path):
    import shutil

    sequence_dir = tmp_path / "seq0"
    shutil.copytree(smoke_scene / "seq0", sequence_dir)
    (sequence_dir / "depth" / "depth_2.png").write_bytes(b"not a png")
    config = load_config(SMALL, optim={"steps_per_frame": 1}, background={"enabled": False})
    with pytest.raises(DatasetError, match="depth_2.png"):
        reconstruct(sequence_dir, tmp_path / "run", config=config, frames=4, progress=False)


def test_converged_out_of_view_objects_pause_and_resume(smoke_scene):
    from engine.mapper import Mapper
    from engine.objects import ObjectRecord

    config = load_config(SMALL, objects={"pause_converged": True, "pause_patience_frames": 3})
    mapper = Mapper.__new__(Mapper)  # only the pause bookkeeping is exercised
    mapper.config = config
    steady = ObjectRecord(1, 0, 0, np.zeros(3), np.ones(3), last_seen_frame=0)
    moving = ObjectRecord(2, 1, 0, np.zeros(3), np.ones(3), last_seen_frame=0)
    mapper.records = {1: steady, 2: moving}
    for frame in range(1, 5):
        mapper._update_pauses(frame, visible=[], losses={1: (0, 0, 0, 1.0), 2: (0, 0, 0, float(frame))})
    assert steady.paused and not moving.paused
    from engine.budget import step_plan

    plan = step_plan(list(mapper.records.values()), 5, config.optim)
    assert all([r.instance_id for r in step] == [2] for step in plan), "a paused object takes no step"
    mapper._update_pauses(5, visible=[1], losses={})
    assert not steady.paused, "an object seen again resumes"


# vMAP's background MLP at reduced widths (same code paths, a fraction of the CPU time).
SMALL_MLP_BACKGROUND = {"model": "mlp", "mlp_frequencies": 6, "mlp_geometry_hidden": [32, 32],
                        "mlp_color_hidden": [32]}


@pytest.mark.xdist_group("mapper-mlp-background")  # long: a group of its own
def test_mlp_background_trains_yields_a_mesh_and_resumes(smoke_scene):
    from engine.backend import select
    from engine.mapper import BACKGROUND_ID, Mapper

    # More steps and a higher MLP rate than SMALL: an MLP field needs them to cross 0.5 occupancy.
    # The objects, not under test, take a third of SMALL's rays (the background's losses are the
    # same bit for bit: it draws its own rays); a 2 cm lattice meshes the room in ~50k faces, not 720k.
    mapper, sequence, reports = _trained_mapper(smoke_scene, frames=12, background=SMALL_MLP_BACKGROUND,
                                                optim=dict(SMALL["optim"], steps_per_frame=10, mlp_lr=0.005),
                                                sampling=dict(SMALL["sampling"], rays_per_object=256),
                                                meshing={"voxel_size_m": 0.02})
    spec = mapper.background_group.spec
    assert spec.encoding == "frequency" and spec.geometry_widths == (39, 32, 32, 1)
    losses = [report.losses[BACKGROUND_ID][3] for report in reports if BACKGROUND_ID in report.losses]
    assert len(losses) >= 10
    assert np.mean(losses[-3:]) < 0.7 * np.mean(losses[:3]), losses
    mesh = mapper.background_mesh()
    assert mesh is not None and len(mesh.faces) > 100
    # (Box growth keeping the field: test_taichi_frequency.py.)
    # Checkpoint round trip: a fresh mapper continues from the same state.
    arrays, header = mapper.state_dict()
    backend = select(mapper.config.backend)
    restored = Mapper(mapper.config, sequence.intrinsics, sequence.intrinsics.height, sequence.intrinsics.width,
                      warp_device=backend.warp_device)
    restored.load_state_dict(arrays, header)
    for name in ("grid_shape", "mlp_geometry", "mlp_color", "world_to_cube", "frozen"):
        np.testing.assert_array_equal(getattr(restored.background_group.models, name).to_numpy(),
                                      getattr(mapper.background_group.models, name).to_numpy())


@pytest.mark.parametrize("background, message", [
    ({"model": "sdf"}, "background.model"),
    ({"model": "mlp", "mlp_frequencies": 0}, "background.mlp_frequencies"),
    ({"model": "mlp", "mlp_geometry_hidden": []}, "background.mlp_geometry_hidden"),
    ({"model": "mlp", "mlp_color_hidden": [64, 0]}, r"background.mlp_color_hidden\[1\]"),
    ({"model": "mlp", "mlp_hidden": [64]}, "unknown field"),
])
def test_background_model_config_is_validated(background, message):
    from engine.config import ConfigError

    with pytest.raises(ConfigError, match=message):
        load_config(SMALL, background=background)


def test_background_model_defaults():
    config = load_config()
    assert config.background.model == "grid"  # see docs/mapping.md, Background model: measured choice
    spec = load_config(background={"model": "mlp"}).background.spec(config.model.spec(14))
    assert (spec.encoding, spec.frequencies, spec.geometry_hidden) == ("frequency", 6, (128, 128, 128, 128))
    grid = config.background.spec(config.model.spec(14))
    assert (grid.encoding, grid.grid_levels, grid.grid_base_resolution) == ("grid", 4, 32)


def test_steps_by_need_keep_the_uniform_total_work(smoke_scene):
    from engine.backend import select
    from engine.mapper import Mapper

    config = load_config(SMALL, optim=dict(SMALL["optim"], budget="need", need_young_steps=6))
    sequence = open_sequence(smoke_scene / "seq0")
    mapper = Mapper(config, sequence.intrinsics, sequence.intrinsics.height, sequence.intrinsics.width,
                    warp_device=select(config.backend).warp_device)
    uneven = False
    for i in range(6):
        before = {r.instance_id: r.trained_steps for r in mapper.object_records()}
        mapper.step(sequence[i])
        taken = {r.instance_id: r.trained_steps - before.get(r.instance_id, 0) for r in mapper.object_records()}
        if not taken:
            continue  # no object yet
        assert sum(taken.values()) == config.optim.steps_per_frame * len(taken), (i, taken)
        assert min(taken.values()) >= 1 and max(taken.values()) <= 2 * config.optim.steps_per_frame
        uneven |= len(set(taken.values())) > 1
    assert uneven, "once the objects are past their first steps, need shares the steps unevenly"
