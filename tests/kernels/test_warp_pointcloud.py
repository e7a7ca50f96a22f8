"""ObjectClouds (Warp) against its numpy twin, the box growth rule, and the smoke scene."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from kernels.host.boxes import grow_boxes
from kernels.host.pointcloud import ObjectCloudConfig
from kernels.reference.pointcloud import ReferenceObjectClouds, behind_own_edge
from kernels.warp.pointcloud import ObjectClouds
from kernels.warp.runtime import device
from tests.kernels.warp_scene import backends, load_mesh, load_smoke, mesh_distance

INTRINSICS = dict(fx=60.0, fy=62.0, cx=31.5, cy=23.5)


def random_pose(rng, scale=0.05):
    angle = rng.normal(size=3) * scale
    skew = np.array([[0, -angle[2], angle[1]], [angle[2], 0, -angle[0]], [-angle[1], angle[0], 0]])
    u, _, vt = np.linalg.svd(np.eye(3) + skew)
    pose = np.eye(4)
    pose[:3, :3] = u @ vt
    pose[:3, 3] = rng.normal(size=3) * scale
    return pose


def random_frame(rng, shape=(48, 64), ids=(3, 7, 9, 40)):
    """Depth on a bumpy surface with holes, rectangles of object ids plus salt-noise ids."""
    height, width = shape
    v, u = np.mgrid[0:height, 0:width]
    depth = 1.0 + 0.2 * np.sin(u / 7.0 + rng.uniform(0, 6)) * np.cos(v / 5.0) + 0.05 * rng.random(shape)
    depth[rng.random(shape) < 0.05] = 0.0
    instance = np.zeros(shape, np.int32)
    for instance_id in ids:
        top, left = rng.integers(0, height - 12), rng.integers(0, width - 12)
        instance[top: top + rng.integers(10, 25), left: left + rng.integers(10, 25)] = instance_id
    instance[rng.random(shape) < 0.01] = 11
    return depth.astype(np.float32), instance


def assert_same(warp_clouds: ObjectClouds, reference: ReferenceObjectClouds):
    np.testing.assert_array_equal(warp_clouds.instance_ids, reference.instance_ids)
    for instance_id in reference.instance_ids:
        ours, expected = warp_clouds.cloud(instance_id), reference.cloud(instance_id)
        assert ours.voxel_size == expected.voxel_size
        np.testing.assert_array_equal(ours.keys, expected.keys)
        for name in ("observations", "frames", "foreign_frames", "neighbours", "accepted"):
            np.testing.assert_array_equal(getattr(ours, name), getattr(expected, name), err_msg=name)
        np.testing.assert_allclose(ours.points, expected.points, rtol=0, atol=1e-12)
    ours, expected = warp_clouds.boxes(), reference.boxes()
    np.testing.assert_array_equal(ours.has_box, expected.has_box)
    np.testing.assert_allclose(ours.lower, expected.lower, atol=1e-12)
    np.testing.assert_allclose(ours.upper, expected.upper, atol=1e-12)


def assert_same_report(ours, expected):
    assert ours.frame == expected.frame and ours.pixel_counts == expected.pixel_counts
    for name in ("counted", "grew", "new_boxes", "coarsened"):
        np.testing.assert_array_equal(getattr(ours, name), getattr(expected, name), err_msg=name)


@pytest.mark.parametrize("backend", backends())
@pytest.mark.parametrize("config", [
    ObjectCloudConfig(voxel_size=0.02, max_voxels=64, min_mask_pixels=100),
    ObjectCloudConfig(voxel_size=0.005, max_voxels=4096, min_mask_pixels=50, min_frames=1, min_neighbours=3),
    ObjectCloudConfig(voxel_size=0.01, max_voxels=4096, min_mask_pixels=300, min_growth_pixels=60),
    # edges every few pixels, seen across the frames' holes
    ObjectCloudConfig(voxel_size=0.01, max_voxels=4096, min_mask_pixels=50, edge_jump=0.02, edge_gap=3),
    # a strict label vote, and none
    ObjectCloudConfig(voxel_size=0.01, max_voxels=4096, min_mask_pixels=50, max_foreign_ratio=0.5),
    ObjectCloudConfig(voxel_size=0.02, max_voxels=64, min_mask_pixels=100, max_foreign_ratio=0.0),
    # objects started by their summed sightings (rectangles of 100-600 pixels under a 400 threshold)
    ObjectCloudConfig(voxel_size=0.01, max_voxels=4096, min_mask_pixels=400, min_accumulated_pixels=500,
                      min_sighting_pixels=120),
])
def test_matches_reference_on_random_frames(backend, config):
    rng = np.random.default_rng(1)
    clouds = ObjectClouds(config, device(backend), initial_objects=2)  # forces slot growth
    reference = ReferenceObjectClouds(config)
    coarsened = 0
    for _ in range(5):
        depth, instance = random_frame(rng)
        pose = random_pose(rng)
        report = clouds.integrate(depth, instance, INTRINSICS, pose)
        assert_same_report(report, reference.integrate(depth, instance, INTRINSICS, pose))
        coarsened += len(report.coarsened)
    assert_same(clouds, reference)
    assert len(clouds.instance_ids) >= 3
    foreign = np.concatenate([clouds.cloud(i).foreign_frames for i in clouds.instance_ids])
    if config.max_foreign_ratio > 0:
        assert foreign.any()  # the vote was exercised (pixels of other ids over the same places)
    else:
        assert not foreign.any()
    if config.min_accumulated_pixels:
        assert reference._tally.started_by_sum.any()  # an object was started by its summed sightings
    if config.max_voxels == 64:
        assert coarsened > 0  # the bound was exercised
        assert all(len(clouds.cloud(i).keys) <= 64 for i in clouds.instance_ids)


def spilled_band_on_a_grazing_plane():
    """Object 5: a plane whose depth rises 3 cm per column (seen at a grazing angle), its mask
    spilled 2 px onto a wall 1.4 m behind its right silhouette; a nearer object 6 below it."""
    depth = np.full((20, 30), 3.0)
    depth[:, :20] = 1.0 + 0.03 * np.arange(20)
    instance = np.zeros((20, 30), np.int32)
    instance[:, :22] = 5
    depth[15:, :10] = 0.5
    instance[15:, :10] = 6
    return depth.astype(np.float32), instance


@pytest.mark.parametrize("backend", backends())
def test_own_edge_band_drops_a_spilled_mask_and_keeps_a_grazing_surface(backend):
    import warp as wp

    depth, instance = spilled_band_on_a_grazing_plane()
    band = behind_own_edge(depth, instance, window=2, jump=0.05, gap=4)
    assert not band[:, :20].any()  # pixels 2 apart differ by 6 cm: a slope, not an edge
    assert band[:, 20:22].all()  # the spill: an edge, then a step within 5 cm
    assert not band[15:, :10].any() and not band[:15, 22:].any()  # another id's edge, the background
    only_seeds = behind_own_edge(depth, instance, window=1, jump=0.05, gap=4)
    assert only_seeds[:, 20].all() and not only_seeds[:, 21].any()
    assert not behind_own_edge(depth, instance, window=0, jump=0.05, gap=4).any()
    for window in (0, 1, 2, 3):
        clouds = ObjectClouds(ObjectCloudConfig(edge_window=window), device=device(backend))
        ours = clouds._behind_own_edge(wp.array(depth, dtype=wp.float32, device=clouds.device),
                                       wp.array(instance, dtype=wp.int32, device=clouds.device)).numpy()
        np.testing.assert_array_equal(ours != 0, behind_own_edge(depth, instance, window, 0.05, gap=4))


@pytest.mark.parametrize("backend", backends())
def test_own_edge_band_looks_across_the_depth_a_sensor_lost_at_the_edge(backend):
    """The spill of the grazing-plane frame, with the plane's last columns before the silhouette
    without depth (edge dropout): the spilled pixels have no valid same-id neighbour. Looking
    across the gap they are dropped (1.4 m behind, over 2 steps: far more than 2 x 5 cm); holes in
    the grazing slope itself, 6 cm per 2 px, are no edge."""
    import warp as wp

    depth, instance = spilled_band_on_a_grazing_plane()
    depth[:, 18:20] = 0.0  # the edge lost its depth
    depth[:10, 8] = 0.0  # a hole in the slope: 3 cm per column on either side
    assert not behind_own_edge(depth, instance, window=2, jump=0.05, gap=0)[:, 20:22].any()  # adjacent only
    assert not behind_own_edge(depth, instance, window=2, jump=0.05, gap=1)[:, 20].any()  # 3 steps away
    band = behind_own_edge(depth, instance, window=2, jump=0.05, gap=2)
    assert band[:, 20:22].all()
    assert not band[:, :20].any() and not band[:15, 22:].any()
    # a step of 8 cm over two pixels is not an edge at 5 cm per step
    sloped = depth.copy()
    sloped[:, 20:22] = depth[:, 17:18] + 0.08
    assert not behind_own_edge(sloped, instance, window=2, jump=0.05, gap=2)[:, 20:22].any()
    for gap in (0, 1, 2, 3):
        for frame in (depth, sloped):
            clouds = ObjectClouds(ObjectCloudConfig(edge_window=2, edge_gap=gap), device=device(backend))
            ours = clouds._behind_own_edge(wp.array(frame, dtype=wp.float32, device=clouds.device),
                                           wp.array(instance, dtype=wp.int32, device=clouds.device)).numpy()
            np.testing.assert_array_equal(ours != 0, behind_own_edge(frame, instance, 2, 0.05, gap=gap))


def spill_onto_the_table(spill: bool):
    """A block (id 1, 2 cm proud of the table: no depth edge) on a table (id 2) seen from 1 m;
    with `spill` the block's mask also covers 8 columns of the table to its right (13 cm)."""
    depth = np.full((48, 64), 1.0, np.float32)
    instance = np.full((48, 64), 2, np.int32)
    depth[18:30, 26:38] = 0.98
    instance[18:30, 26:38] = 1
    if spill:
        instance[18:30, 38:46] = 1
    return depth, instance


@pytest.mark.parametrize("backend", backends())
def test_the_label_vote_keeps_a_spilled_mask_out_of_the_box(backend):
    """Rule (d): six frames label the table, then two label a strip of it as the block. The strip's
    voxels start with the table's frames there and stay outvoted, so the block's box keeps to the
    block and one voxel past it; without the vote the box takes in the strip. Warp matches its
    twin throughout."""
    frames = [spill_onto_the_table(spill=index in (6, 7)) for index in range(10)]
    pose = np.eye(4)
    widths = {}
    for ratio in (0.0, 2.0):
        config = ObjectCloudConfig(max_foreign_ratio=ratio)
        clouds, reference = ObjectClouds(config, device(backend)), ReferenceObjectClouds(config)
        for depth, instance in frames:
            assert_same_report(clouds.integrate(depth, instance, INTRINSICS, pose),
                               reference.integrate(depth, instance, INTRINSICS, pose))
        assert_same(clouds, reference)
        boxes = clouds.boxes()
        slot = list(boxes.instance_ids).index(1)
        widths[ratio] = boxes.upper[slot, 0] - boxes.lower[slot, 0]
        strip = clouds.cloud(1)
        in_strip = strip.points[:, 0] > (37.5 - INTRINSICS["cx"]) / INTRINSICS["fx"]
        assert in_strip.sum() >= 8 and (strip.frames[in_strip] == 2).all()
        if ratio > 0:
            # outvoted; only the strip's first layer, next to the block, joins it
            assert (strip.foreign_frames[in_strip] >= 6).all()
            beyond_one_layer = strip.keys[:, 0] > strip.keys[~in_strip, 0].max() + 1
            assert (beyond_one_layer & in_strip).sum() >= 8 and not strip.accepted[beyond_one_layer].any()
    block = 12 / INTRINSICS["fx"] * 0.98  # 19.6 cm
    assert widths[0.0] > block + 0.12  # the strip is in the box
    assert widths[2.0] < 1.25 * block  # the block and the growth margin only


def test_a_checkpoint_resumes_the_vote_and_one_without_it_loads():
    """state_dict carries the foreign counts, so a resumed cloud integrates like one never stopped;
    a state written before the label vote existed loads with zero foreign frames."""
    rng = np.random.default_rng(3)
    config = ObjectCloudConfig(max_foreign_ratio=0.5)
    frames = [(random_frame(rng), random_pose(rng)) for _ in range(4)]
    whole = ObjectClouds(config, device("cpu"))
    for (depth, instance), pose in frames:
        whole.integrate(depth, instance, INTRINSICS, pose)
    first = ObjectClouds(config, device("cpu"))
    for (depth, instance), pose in frames[:2]:
        first.integrate(depth, instance, INTRINSICS, pose)
    state = first.state_dict()
    resumed = ObjectClouds(config, device("cpu"))
    resumed.load_state_dict(state)
    for (depth, instance), pose in frames[2:]:
        resumed.integrate(depth, instance, INTRINSICS, pose)
    for instance_id in whole.instance_ids:
        for name in ("keys", "frames", "foreign_frames", "accepted"):
            np.testing.assert_array_equal(getattr(resumed.cloud(instance_id), name),
                                          getattr(whole.cloud(instance_id), name), err_msg=name)
    assert any(first.cloud(i).foreign_frames.any() for i in first.instance_ids)
    older = {key: value for key, value in state.items()
             if key not in {f"device_{name}" for name in ("foreign", "foreign_pending", "key_lower", "key_upper")}}
    legacy = ObjectClouds(config, device("cpu"))
    legacy.load_state_dict(older)
    for instance_id in first.instance_ids:
        cloud = legacy.cloud(instance_id)
        np.testing.assert_array_equal(cloud.keys, first.cloud(instance_id).keys)
        assert not cloud.foreign_frames.any()
    (depth, instance), pose = frames[2]
    legacy.integrate(depth, instance, INTRINSICS, pose)


@pytest.mark.parametrize("backend", backends())
def test_rotated_object_frame_matches_reference(backend):
    rng = np.random.default_rng(2)
    config = ObjectCloudConfig(voxel_size=0.01, max_voxels=512)
    clouds, reference = ObjectClouds(config, device(backend)), ReferenceObjectClouds(config)
    frames = [(random_frame(rng), random_pose(rng)) for _ in range(3)]
    for (depth, instance), pose in frames[:2]:
        clouds.integrate(depth, instance, INTRINSICS, pose)
        reference.integrate(depth, instance, INTRINSICS, pose)
    rotation = random_pose(rng, 0.5)[:3, :3]
    instance_id = int(reference.instance_ids[0])
    for target in (clouds, reference):
        target.set_object_frame(instance_id, rotation, np.array([0.1, -0.2, 0.3]))
    (depth, instance), pose = frames[2]
    assert_same_report(clouds.integrate(depth, instance, INTRINSICS, pose),
                       reference.integrate(depth, instance, INTRINSICS, pose))
    assert_same(clouds, reference)
    boxes = clouds.boxes()
    slot = list(boxes.instance_ids).index(instance_id)
    np.testing.assert_allclose(boxes.rotation[slot], rotation)
    cloud = clouds.cloud(instance_id)
    local = cloud.points[cloud.accepted] @ rotation.T + np.array([0.1, -0.2, 0.3])
    assert np.all(local >= boxes.lower[slot]) and np.all(local <= boxes.upper[slot])


def test_growth_rule_margin_and_no_regrowth():
    nan = [np.nan] * 3
    box_lower = np.array([[0.0, 0.0, 0.0], [-0.05, -0.05, -0.05], nan])
    box_upper = np.array([[1.0, 1.0, 1.0], [1.05, 1.05, 1.05], nan])
    tight_lower = np.array([[0.1, 0.1, 0.1], [0.0, 0.0, 0.0], nan])
    tight_upper = np.array([[0.9, 0.9, 0.9], [1.0, 1.0, 1.0], nan])
    update = grow_boxes(
        box_lower, box_upper, tight_lower, tight_upper, np.array([True, True, False]),
        np.array([[0.2, 0.2, 0.2], [0.5, 0.5, 0.5], [0.0, 0.0, 0.0]]),
        np.array([[0.8, 0.8, 0.8], [2.0, 0.5, 0.5], [1.0, 2.0, 0.0]]),
        np.array([True, True, True]), np.array([0.01, 0.0, 0.0]), 0.10,
    )
    np.testing.assert_array_equal(update.grew, [False, True, True])
    np.testing.assert_allclose(update.lower[0], box_lower[0])  # inside: nothing changes
    np.testing.assert_allclose(update.upper[0], box_upper[0])
    np.testing.assert_allclose(update.tight_lower[0], tight_lower[0])
    # Union of the tight box [0, 1]^3 with [0.5, 2] x ..: [0, 2] x [0, 1]^2, plus 5 % of it per side,
    # not 5 % on top of the previous margin.
    np.testing.assert_allclose(update.tight_upper[1], [2.0, 1.0, 1.0])
    np.testing.assert_allclose(update.lower[1], [-0.1, -0.05, -0.05])
    np.testing.assert_allclose(update.upper[1], [2.1, 1.05, 1.05])
    np.testing.assert_allclose(update.lower[2], [-0.05, -0.1, 0.0])  # a flat first box
    np.testing.assert_allclose(update.upper[2], [1.05, 2.1, 0.0])


def plane_frame(instance_pixels: int, shape=(48, 64)):
    depth = np.full(shape, 1.0, np.float32)
    instance = np.zeros(shape, np.int32)
    instance.reshape(-1)[:instance_pixels] = 5
    return depth, instance


def test_frame_counts_only_with_enough_mask_pixels():
    clouds = ObjectClouds(ObjectCloudConfig(min_mask_pixels=100), device("cpu"))
    report = clouds.integrate(*plane_frame(99), INTRINSICS, np.eye(4))
    assert report.pixel_counts == {5: 99} and len(report.counted) == 0 and len(clouds.instance_ids) == 0
    report = clouds.integrate(*plane_frame(100), INTRINSICS, np.eye(4))
    np.testing.assert_array_equal(report.counted, [5])
    assert len(report.grew) == 0  # single-frame voxels are not accepted yet
    report = clouds.integrate(*plane_frame(100), INTRINSICS, np.eye(4))
    np.testing.assert_array_equal(report.grew, [5])
    np.testing.assert_array_equal(report.new_boxes, [5])
    report = clouds.integrate(*plane_frame(100), INTRINSICS, np.eye(4))
    assert len(report.grew) == 0  # same points again: inside the box, no growth


def test_an_existing_object_grows_on_views_below_the_creation_threshold():
    config = ObjectCloudConfig(min_mask_pixels=100, min_growth_pixels=30, min_frames=1)
    clouds, strict = ObjectClouds(config, device("cpu")), ObjectClouds(ObjectCloudConfig(min_mask_pixels=100,
                                                                                          min_frames=1), device("cpu"))
    for each in (clouds, strict):
        assert len(each.integrate(*plane_frame(40), INTRINSICS, np.eye(4)).counted) == 0  # creation needs 100
        np.testing.assert_array_equal(each.integrate(*plane_frame(100), INTRINSICS, np.eye(4)).counted, [5])
    shifted = np.eye(4)
    shifted[0, 3] = 0.5  # the same 40 pixels seen from elsewhere: new points beyond the box
    report = clouds.integrate(*plane_frame(40), INTRINSICS, shifted)
    np.testing.assert_array_equal(report.counted, [5])
    np.testing.assert_array_equal(report.grew, [5])
    assert len(strict.integrate(*plane_frame(40), INTRINSICS, shifted).counted) == 0
    assert clouds.boxes().upper[0, 0] > strict.boxes().upper[0, 0] + 0.05


@pytest.mark.parametrize("twin", ["warp", "reference"])
def test_an_object_too_small_for_any_frame_starts_once_its_sightings_sum_up(twin):
    config = ObjectCloudConfig(min_mask_pixels=100, min_accumulated_pixels=120, min_sighting_pixels=20, min_frames=2)
    make = (lambda c: ObjectClouds(c, device("cpu"))) if twin == "warp" else ReferenceObjectClouds
    clouds, paper = make(config), make(dataclasses.replace(config, min_accumulated_pixels=0))
    counted = [list(clouds.integrate(*plane_frame(pixels), INTRINSICS, np.eye(4)).counted)
               for pixels in (40, 19, 60, 30, 30)]
    # 40 + 60 (19 is a speck and adds nothing); 30 more reaches 130; then 30 px frames count
    assert counted == [[], [], [], [5], [5]]
    np.testing.assert_array_equal(clouds.boxes().has_box, [True])  # seen in two frames: a box
    assert all(len(paper.integrate(*plane_frame(pixels), INTRINSICS, np.eye(4)).counted) == 0
               for pixels in (40, 19, 60, 30, 30, 99))
    grown = make(config)  # an object that reached min_mask_pixels keeps the paper's growth threshold
    grown.integrate(*plane_frame(100), INTRINSICS, np.eye(4))
    assert len(grown.integrate(*plane_frame(30), INTRINSICS, np.eye(4)).counted) == 0


def test_a_checkpoint_resumes_the_summed_sightings_and_one_without_them_loads():
    config = ObjectCloudConfig(min_mask_pixels=100, min_accumulated_pixels=120, min_sighting_pixels=20)
    first = ObjectClouds(config, device("cpu"))
    for pixels in (40, 60):
        first.integrate(*plane_frame(pixels), INTRINSICS, np.eye(4))
    state = first.state_dict()
    resumed = ObjectClouds(config, device("cpu"))
    resumed.load_state_dict(state)
    np.testing.assert_array_equal(resumed.integrate(*plane_frame(30), INTRINSICS, np.eye(4)).counted, [5])
    legacy = ObjectClouds(config, device("cpu"))
    legacy.load_state_dict({key: value for key, value in state.items() if not key.startswith("host_tally_")})
    assert len(legacy.integrate(*plane_frame(30), INTRINSICS, np.eye(4)).counted) == 0  # the sum starts again


@pytest.mark.parametrize("bad, message", [
    (dict(depth=np.zeros((4, 4, 1), np.float32)), "depth"),
    (dict(depth=np.full((48, 64), np.nan, np.float32)), "depth"),
    (dict(depth=np.zeros((48, 64), np.uint16)), "depth"),
    (dict(instance=np.zeros((48, 63), np.int32)), "instance"),
    (dict(instance=np.full((48, 64), -1, np.int32)), "instance"),
    (dict(T_wc=np.eye(3)), "T_wc"),
    (dict(T_wc=np.diag([1.0, 2.0, 1.0, 1.0])), "T_wc"),
    (dict(intrinsics=dict(fx=1.0, fy=1.0, cx=0.0)), "intrinsics"),
])
def test_bad_input_names_the_field(bad, message):
    depth, instance = plane_frame(200)
    arguments = dict(depth=depth, instance=instance, intrinsics=INTRINSICS, T_wc=np.eye(4)) | bad
    with pytest.raises(ValueError, match=message):
        ObjectClouds(ObjectCloudConfig(), device("cpu")).integrate(**arguments)


def test_far_points_are_a_clear_error():
    depth, instance = plane_frame(200)
    pose = np.eye(4)
    pose[0, 3] = 1e5  # 100 km: beyond the voxel key range at 1 cm
    clouds = ObjectClouds(ObjectCloudConfig(), device("cpu"))
    clouds.integrate(depth, instance, INTRINSICS, np.eye(4))
    before = clouds.cloud(5)
    with pytest.raises(ValueError, match="frame 1"):
        clouds.integrate(depth, instance, INTRINSICS, pose)
    after = clouds.cloud(5)  # the failed frame left nothing behind
    np.testing.assert_array_equal(after.keys, before.keys)
    np.testing.assert_array_equal(after.observations, before.observations)
    clouds.integrate(depth, instance, INTRINSICS, np.eye(4))
    np.testing.assert_array_equal(clouds.cloud(5).observations, 2 * before.observations)


@pytest.fixture(scope="module")
def smoke(tmp_path_factory):
    return load_smoke(tmp_path_factory)


def integrate_all(frames, config, backend="cpu", noisy=None):
    clouds = ObjectClouds(config, device(backend))
    for frame in frames:
        instance = frame.instance if noisy is None else noisy(frame.instance)
        clouds.integrate(frame.depth, instance, frame.intrinsics, frame.T_wc)
    return clouds


@pytest.mark.parametrize("backend", backends())
def test_smoke_cloud_lies_on_gt_mesh(smoke, backend):
    frames, objects = smoke
    clouds = integrate_all(frames, ObjectCloudConfig(), backend)
    boxes = clouds.boxes()
    assert set(clouds.instance_ids) == {obj.instance_id for obj in objects}
    for obj in objects:
        cloud = clouds.cloud(obj.instance_id)
        distance = mesh_distance(load_mesh(obj.mesh), cloud.points)
        # Voxel means of surface points lie on the surface up to its curvature within one voxel.
        assert np.percentile(distance, 99) < 0.2 * cloud.voxel_size, obj.category
        slot = list(boxes.instance_ids).index(obj.instance_id)
        assert boxes.has_box[slot]
        accepted = cloud.points[cloud.accepted]
        assert np.all(accepted >= boxes.lower[slot]) and np.all(accepted <= boxes.upper[slot])


def box_escape(clouds, objects):
    """Largest distance (metres) by which a box pokes out of its GT mesh bounds (+ 15 % margin)."""
    boxes = clouds.boxes()
    worst = 0.0
    for obj in objects:
        if obj.instance_id not in boxes.instance_ids:
            continue
        slot = list(boxes.instance_ids).index(obj.instance_id)
        if not boxes.has_box[slot]:
            continue
        vertices = np.asarray(load_mesh(obj.mesh).vertices)
        low, high = vertices.min(axis=0), vertices.max(axis=0)
        allowance = 0.15 * (high - low) + 0.02
        worst = max(worst, float(np.max(np.maximum(low - allowance - boxes.lower[slot],
                                                   boxes.upper[slot] - high - allowance))))
    return worst


@pytest.mark.parametrize("noise_name", ["blobs", "realistic", "dilated"])
def test_mask_noise_does_not_grow_boxes(smoke, noise_name):
    """The generator's mask noise (scenes.noise): spurious blobs (rejected by the seen-in-2-frames
    and component rules), boundary flips and dilated masks (rejected by the own-edge pixel rule)."""
    from scenes.noise import NoiseConfig, apply_mask_noise

    noise = {"blobs": NoiseConfig(blob_rate=4.0, blob_radius_px=(3, 12)),
             "realistic": dataclasses.replace(NoiseConfig.realistic(), blob_rate=2.0),
             "dilated": NoiseConfig(mask_morph_px=2)}[noise_name]
    frames, objects = smoke
    ids = np.array([obj.instance_id for obj in objects if obj.category != "table"])

    def noisy_factory():
        rng = np.random.default_rng(5)
        return lambda instance: apply_mask_noise(instance, noise, rng, ids)

    robust = integrate_all(frames, ObjectCloudConfig(), noisy=noisy_factory())
    naive_config = dataclasses.replace(ObjectCloudConfig(), min_frames=1, min_neighbours=0, min_component_fraction=0,
                                       edge_window=0)
    naive = integrate_all(frames, naive_config, noisy=noisy_factory())
    assert box_escape(naive, objects) > 0.1  # the noise really does corrupt unprotected boxes
    assert box_escape(robust, objects) <= 0.0


@pytest.mark.parametrize("dense", [True, False])
def test_batched_acceptance_matches_one_reference_call_per_cloud(dense, monkeypatch):
    """Rules (c) and (d) of several clouds labelled together give each cloud's reference flags (both the
    dense-volume and the sorted-search neighbour look-ups)."""
    import kernels.warp.pointcloud as pointcloud
    from kernels.host.pointcloud import accepted_voxels, candidate_voxels, within_one_voxel_of_bounds

    if not dense:
        monkeypatch.setattr(pointcloud, "DENSE_LOOKUP_CELLS", 0)
    rng = np.random.default_rng(5)
    config = ObjectCloudConfig()
    parts = [(np.zeros((0, 3), np.int64), np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0, np.int64), 0.01)]
    for index in range(12):
        # a main blob, a smaller detached one and scattered voxels, at a random place
        blobs = [rng.integers(0, 6, (rng.integers(20, 120), 3)), rng.integers(0, 3, (rng.integers(1, 20), 3)) + 9,
                 rng.integers(-30, 30, (rng.integers(0, 10), 3))]
        keys = np.unique(np.concatenate(blobs), axis=0) + rng.integers(-500, 500, 3)
        # coarsened clouds (0.08 m voxels): 4 voxels hold the 0.02 m^2 that admit any component
        voxel_size = (0.01, 0.08)[index % 2]
        frames = rng.integers(1, 4, len(keys))
        parts.append((keys.astype(np.int64), frames, rng.integers(0, 8, len(keys)), rng.integers(0, 3, len(keys)),
                      voxel_size))
    got = pointcloud.accepted_voxels_batched(parts, config)
    admitted_disputed = rejected_disputed = 0
    for (keys, frames, foreign, neighbours, voxel_size), flags in zip(parts, got):
        np.testing.assert_array_equal(flags, accepted_voxels(keys, frames, neighbours, config, voxel_size,
                                                             foreign_frames=foreign))
        disputed = foreign > config.max_foreign_ratio * frames
        assert within_one_voxel_of_bounds(keys[flags & disputed], keys[flags & ~disputed]).all()
        admitted_disputed += int((flags & disputed).sum())
        rejected_disputed += int((candidate_voxels(frames, neighbours, config) & disputed & ~flags).sum())
    assert admitted_disputed > 0 and rejected_disputed > 0  # rule (d) acted both ways
    assert sum(flags.sum() for flags in got) > 100
    fraction_only = dataclasses.replace(config, min_component_area=0.0)
    admitted_by_area = sum(int((flags & ~accepted_voxels(keys, frames, neighbours, fraction_only, voxel_size,
                                                         foreign_frames=foreign)).sum())
                           for (keys, frames, foreign, neighbours, voxel_size), flags in zip(parts, got))
    assert admitted_by_area > 0  # the area rule acted on some detached component


def test_a_large_detached_part_reaches_the_box_and_strays_do_not():
    """Rule (c): a detached part with 0.02 m^2 of surface is accepted whatever its share of the
    largest component; a small detached cluster is not."""
    from kernels.host.pointcloud import accepted_voxels

    body = np.stack(np.meshgrid(np.arange(30), np.arange(30), [0], indexing="ij"), -1).reshape(-1, 3)  # 900 voxels
    seat = body[:250] + [0, 0, 40]  # 250 voxels = 0.025 m^2 at 1 cm, 28 % of the body
    stray = body[:40] + [0, 0, 80]  # 40 voxels = 0.004 m^2
    keys = np.concatenate([body, seat, stray]).astype(np.int64)
    frames, neighbours, foreign = np.full(len(keys), 3), np.full(len(keys), 5), np.zeros(len(keys), np.int64)
    flags = accepted_voxels(keys, frames, neighbours, ObjectCloudConfig(), 0.01, foreign_frames=foreign)
    assert flags[:1150].all() and not flags[1150:].any()
    fraction_only = accepted_voxels(keys, frames, neighbours, ObjectCloudConfig(min_component_area=0.0), 0.01,
                                    foreign_frames=foreign)
    assert fraction_only[:900].all() and not fraction_only[900:].any()
    coarse = accepted_voxels(keys, frames, neighbours, ObjectCloudConfig(), 0.04,
                             foreign_frames=foreign)  # 40 voxels hold 0.064 m^2
    assert coarse.all()
