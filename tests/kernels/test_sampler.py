import os

import numpy as np
import pytest
import taichi as ti

from kernels.reference import sampler as reference
from kernels.taichi import runtime
from kernels.taichi.sampler import RayBatch, build_sampler

S = 14
INTRINSICS = (50.0, 52.0, 31.5, 23.5)


def _store(rng, frames=3, height=48, width=64):
    rgb = rng.integers(0, 256, (frames, height, width, 3), dtype=np.uint8)
    depth = rng.uniform(0.5, 2.0, (frames, height, width)).astype(np.float32)
    depth[rng.random(depth.shape) < 0.2] = 0.0
    instance = rng.integers(0, 4, (frames, height, width)).astype(np.int32)
    pose = np.tile(np.eye(4, dtype=np.float32), (frames, 1, 1))
    for f in range(frames):
        angle = rng.uniform(-0.3, 0.3)
        pose[f, :3, :3] = [[np.cos(angle), 0, np.sin(angle)], [0, 1, 0], [-np.sin(angle), 0, np.cos(angle)]]
        pose[f, :3, 3] = rng.uniform(-0.2, 0.2, 3)
    return rgb, depth, instance, pose


def _schedule(rng, objects=4, max_keyframes=6, frames=3, height=48, width=64):
    keyframes = np.full((objects, max_keyframes), -1, np.int32)
    boxes = np.zeros((objects, max_keyframes, 4), np.int32)
    for k in range(objects - 1):  # the last object has no keyframe: its rays are padding
        count = rng.integers(1, max_keyframes + 1)
        keyframes[k, :count] = rng.integers(0, frames, count)
        u0, v0 = rng.integers(0, width // 2), rng.integers(0, height // 2)
        boxes[k, :count] = [u0, v0, rng.integers(u0 + 1, width + 1), rng.integers(v0 + 1, height + 1)]
    instance = np.arange(1, objects + 1, dtype=np.int32)
    slots = rng.permutation(objects + 2)[:objects].astype(np.int32)  # model rows need not follow batch order
    world_to_cube = np.zeros((objects + 2, 3, 4))
    for k in range(objects + 2):
        world_to_cube[k, :3, :3] = np.diag(rng.uniform(0.5, 1.5, 3))
        world_to_cube[k, :3, 3] = rng.uniform(-0.5, 1.5, 3)
    return keyframes, boxes, instance, slots, world_to_cube


def _run(dtype, store, schedule, rays, seed, step, sigma=0.05 / 3, margin=-1.0):
    runtime.init(os.environ.get("PRIORMAP_TEST_BACKEND", "cpu"))
    rgb, depth, instance, pose = store
    keyframes, boxes, object_instance, object_slot, world_to_cube = schedule
    batch = RayBatch(len(object_instance), rays, S, dtype)
    w2c = ti.ndarray(dtype, world_to_cube.shape)
    w2c.from_numpy(world_to_cube.astype(np.float64 if dtype == ti.f64 else np.float32))
    arrays = []
    for host, kind in ((rgb, ti.u8), (depth, ti.f32), (instance, ti.i32), (pose, ti.f32),
                       (keyframes, ti.i32), (boxes, ti.i32), (object_instance, ti.i32), (object_slot, ti.i32)):
        device = ti.ndarray(kind, host.shape)
        device.from_numpy(host)
        arrays.append(device)
    build_sampler(S, dtype)(*arrays, w2c, *INTRINSICS, sigma, seed, step, 0.01, margin, *batch.arrays())
    return batch.to_numpy()


@pytest.mark.parametrize("margin", [-1.0, 0.01])
@pytest.mark.parametrize("dtype,tolerance", [(ti.f64, 1e-9), (ti.f32, 2e-5)])
def test_sampler_matches_reference(dtype, tolerance, margin):
    rng = np.random.default_rng(3)
    store, schedule = _store(rng), _schedule(rng)
    got = _run(dtype, store, schedule, rays=200, seed=11, step=5, margin=margin)
    want = reference.sample_rays(*store, INTRINSICS, *schedule, rays_per_object=200, samples_per_ray=S,
                                 sigma=0.05 / 3, seed=11, step=5, other_object_margin=margin)
    for name, value in want.items():
        scale = max(1.0, float(np.abs(value).max()))
        np.testing.assert_allclose(got[name], value, atol=tolerance * scale, err_msg=name)


def test_sampler_draws_follow_the_specification():
    rng = np.random.default_rng(4)
    store, schedule = _store(rng), _schedule(rng)
    got = _run(ti.f64, store, schedule, rays=4000, seed=1, step=0)
    t, depth, weight = got["sample_t"], got["target_depth"], got["ray_weight"]
    assert np.all(np.diff(t, axis=-1) >= 0), "samples must be sorted along each ray"
    assert np.all(weight[-1] == 0) and np.all(weight[:-1] == 1), "objects without keyframes give padding rays"
    with_depth = (depth > 0) & (weight > 0)
    sigma = 0.05 / 3
    offsets = t[with_depth] - depth[with_depth][:, None]
    near_surface = np.abs(offsets) < 4 * sigma
    # 13 of 14 samples are Gaussian around the depth: per ray at least 12 of them fall within 4 sigma.
    assert np.mean(near_surface.sum(axis=1) >= S - 2) > 0.99
    assert abs(np.std(offsets[near_surface]) - sigma) < 0.1 * sigma
    keyframes, boxes = schedule[:2]
    u_range = boxes[0, 0, 2] - boxes[0, 0, 0]
    assert u_range > 0


def test_sampler_is_deterministic_and_step_dependent():
    rng = np.random.default_rng(5)
    store, schedule = _store(rng), _schedule(rng)
    first = _run(ti.f32, store, schedule, rays=64, seed=2, step=7)
    again = _run(ti.f32, store, schedule, rays=64, seed=2, step=7)
    other = _run(ti.f32, store, schedule, rays=64, seed=2, step=8)
    assert all(np.array_equal(first[k], again[k]) for k in first)
    assert not np.array_equal(first["sample_t"], other["sample_t"])


def _pixel_labels(store, batch):
    """The instance label of each ray's pixel, recovered from its origin (which keyframe) and
    direction (which pixel)."""
    _, _, instance, pose = store
    origin, direction = batch["ray_origin"], batch["ray_dir"]
    slot = np.argmin(np.linalg.norm(origin[..., None, :] - pose[:, :3, 3].astype(np.float64), axis=-1), axis=-1)
    cam = np.einsum("krji,krj->kri", pose[slot][..., :3, :3].astype(np.float64), direction)
    fx, fy, cx, cy = INTRINSICS
    z = np.where(batch["ray_weight"] > 0, cam[..., 2], 1.0)  # padding rays have no direction
    pu = np.clip(np.rint(fx * cam[..., 0] / z + cx), 0, instance.shape[2] - 1).astype(int)
    pv = np.clip(np.rint(fy * cam[..., 1] / z + cy), 0, instance.shape[1] - 1).astype(int)
    return instance[slot, pv, pu]


def test_rays_at_other_objects_pixels_sample_only_the_space_in_front_of_their_depth():
    """With other_object_margin >= 0, a ray at a pixel of another object (label > 0, not the
    object's, valid depth) has every sample between the box's entry and depth - margin (weight 0
    without depth); rays at the object's own pixels and background pixels (label 0) draw as before."""
    rng = np.random.default_rng(6)
    store, schedule = _store(rng), _schedule(rng)
    margin = 0.03
    paper = _run(ti.f64, store, schedule, rays=2000, seed=1, step=0)
    free = _run(ti.f64, store, schedule, rays=2000, seed=1, step=0, margin=margin)
    object_instance = schedule[2]
    label = _pixel_labels(store, free)
    depth, weight = free["target_depth"], free["ray_weight"]
    assert np.array_equal((label == object_instance[:, None])[weight > 0], free["target_mask"][weight > 0] == 1)
    active = paper["ray_weight"] > 0
    another = active & (label > 0) & (label != object_instance[:, None])
    assert np.all(weight[another & (depth == 0)] == 0), "another object at an unknown depth: no ray"
    other = another & (depth > 0)
    hidden = other & (weight == 0)  # the other object lies in front of the whole box: no ray
    assert hidden.any() and np.all(weight[active & ~another] == 1)
    other &= ~hidden
    unchanged = active & ~another
    assert other.sum() > 1000 and unchanged.sum() > 1000
    assert np.all(free["sample_t"][other] <= (depth[other] - margin)[:, None] + 1e-12)
    # the paper's draw puts samples about the depth, behind it too
    assert np.mean(paper["sample_t"][other] > depth[other][:, None]) > 0.3
    assert np.array_equal(free["sample_t"][unchanged], paper["sample_t"][unchanged])
    assert np.array_equal(free["target_mask"], paper["target_mask"])
