"""Reference ray sampler: which pixels supervise each object this step, and where along each ray.

Specification (supplementary, "Sampling points"): for object k, R rays are split evenly over its
scheduled keyframes (ray r uses keyframe r mod J_k). Each ray picks a pixel uniformly inside the
object's enlarged 2D box in that keyframe, so mask and non-mask pixels both supervise the mask
term. With a valid depth D, S-1 samples follow N(D, sigma) and one is uniform between the box's
near side and D - 3 sigma; without depth, all S samples are stratified uniformly between the box's
entry and exit. Samples are sorted.

Beyond the paper (`other_object_margin` >= 0): a pixel of another object (label > 0, not the
object's) with a valid depth says only that the space in front of that depth is empty; what lies
behind the other object is hidden from that pixel. Its S samples are stratified uniformly between
the box's entry and D - `other_object_margin`, so the mask term (target 0) empties only space the
pixel saw through; where that interval is empty (the other object in front of the whole box) the
ray has weight 0, as has a ray at another object's pixel without depth (something stands in front,
at an unknown depth). The paper's draw (Gaussian about D) also pushes this object's occupancy to
zero behind the other object, where it may stand: under a mug on the table, or the hidden side of
a neighbour 2 mm away. Negative: the paper's draw for every pixel.

Random numbers come from a counter-based hash of (seed, step, object, ray, draw) so every backend
and thread schedule draws the same numbers.
"""
from __future__ import annotations

import numpy as np

_MASK32 = np.uint64(0xFFFFFFFF)


def pcg_hash(x: np.ndarray) -> np.ndarray:
    """PCG-RXS-M-XS 32-bit hash, elementwise on uint32 arrays (Jarzynski & Olano 2020)."""
    x = np.asarray(x, dtype=np.uint64) & _MASK32
    state = (x * np.uint64(747796405) + np.uint64(2891336453)) & _MASK32
    shift = (state >> np.uint64(28)) + np.uint64(4)
    word = (((state >> shift) ^ state) * np.uint64(277803737)) & _MASK32
    return ((word >> np.uint64(22)) ^ word).astype(np.uint32)


def hashed_uniform(seed, step, obj, ray, draw) -> np.ndarray:
    """Uniform numbers in [0, 1) from the counter tuple, 24-bit resolution."""
    h = pcg_hash(np.uint64(draw) + pcg_hash(np.asarray(ray, np.uint64) + pcg_hash(
        np.asarray(obj, np.uint64) + pcg_hash(np.uint64(step) + pcg_hash(np.uint64(seed))))))
    return (h >> np.uint32(8)).astype(np.float64) * (1.0 / 16777216.0)


def box_interval(origin_cube: np.ndarray, dir_cube: np.ndarray, near_limit: float):
    """Entry and exit ray parameters of the unit cube (slab test); miss -> exit < entry."""
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / np.where(np.abs(dir_cube) < 1e-12, 1e-12, dir_cube)
    t0 = (0.0 - origin_cube) * inv
    t1 = (1.0 - origin_cube) * inv
    entry = np.maximum(np.minimum(t0, t1).max(axis=-1), near_limit)
    exit_ = np.maximum(t0, t1).min(axis=-1)
    return entry, exit_


def sample_rays(frame_rgb, frame_depth, frame_instance, frame_pose, intrinsics,
                object_keyframes, object_keyframe_boxes, object_instance, object_slot, world_to_cube,
                rays_per_object: int, samples_per_ray: int, sigma: float, seed: int, step: int,
                near_limit: float = 0.01, other_object_margin: float = -1.0):
    """Float64 twin of `kernels.taichi.sampler`.

    frame_*: the shared keyframe store ([F,H,W,3] uint8, [F,H,W] metres, [F,H,W] ids, [F,4,4] T_wc);
    intrinsics (fx, fy, cx, cy); object_keyframes [K,J] frame slots (-1 = unused, used ones first);
    object_keyframe_boxes [K,J,4] pixel boxes (u0, v0, u1, v1), end exclusive;
    object_instance [K] instance id of each object; object_slot [K] its row of world_to_cube [C,3,4].
    Returns a dict of [K,R,...] arrays: ray_origin, ray_dir, sample_t, target_rgb, target_depth,
    target_mask, ray_weight.
    """
    fx, fy, cx, cy = intrinsics
    K, J = object_keyframes.shape
    R, S = rays_per_object, samples_per_ray
    obj = np.arange(K)[:, None]
    ray = np.arange(R)[None, :]
    used = (object_keyframes >= 0).sum(axis=1)
    valid = used[:, None] > 0
    j = np.where(valid, ray % np.maximum(used, 1)[:, None], 0)
    slot = np.where(valid, np.take_along_axis(object_keyframes, j, axis=1), 0)
    box = np.take_along_axis(object_keyframe_boxes, j[..., None], axis=1)
    u0, v0, u1, v1 = (box[..., i] for i in range(4))
    pu = u0 + np.minimum(np.floor(hashed_uniform(seed, step, obj, ray, 0) * (u1 - u0)), u1 - u0 - 1)
    pv = v0 + np.minimum(np.floor(hashed_uniform(seed, step, obj, ray, 1) * (v1 - v0)), v1 - v0 - 1)
    pu = pu.astype(np.int64)
    pv = pv.astype(np.int64)
    rgb = frame_rgb[slot, pv, pu].astype(np.float64) / 255.0
    depth = frame_depth[slot, pv, pu].astype(np.float64)
    label = frame_instance[slot, pv, pu]
    mask = (label == object_instance[:, None]).astype(np.float64)
    pose = frame_pose[slot].astype(np.float64)
    cam_dir = np.stack([(pu - cx) / fx, (pv - cy) / fy, np.ones_like(pu, dtype=np.float64)], axis=-1)
    direction = np.einsum("krij,krj->kri", pose[..., :3, :3], cam_dir)
    origin = pose[..., :3, 3]
    A = world_to_cube[object_slot][:, None, :, :3].astype(np.float64)
    b = world_to_cube[object_slot][:, None, :, 3].astype(np.float64)
    origin_cube = np.einsum("krij,krj->kri", np.broadcast_to(A, (K, R, 3, 3)), origin) + b
    dir_cube = np.einsum("krij,krj->kri", np.broadcast_to(A, (K, R, 3, 3)), direction)
    entry, exit_ = box_interval(origin_cube, dir_cube, near_limit)
    exit_ = np.maximum(exit_, entry)

    draws = np.arange(S)[None, None, :]
    xi = hashed_uniform(seed, step, obj[..., None], ray[..., None], 2 + draws)
    xi2 = hashed_uniform(seed, step, obj[..., None], ray[..., None], 2 + S + draws)
    gaussian = np.sqrt(-2.0 * np.log(1.0 - xi)) * np.cos(2.0 * np.pi * xi2)
    has_depth = depth > 0
    surface = depth[..., None] + sigma * gaussian[..., : S - 1]
    front_end = np.maximum(depth - 3.0 * sigma, entry)
    front = entry + xi[..., S - 1] * (front_end - entry)
    with_depth = np.concatenate([surface, front[..., None]], axis=-1)
    stratified = entry[..., None] + (exit_ - entry)[..., None] * (draws + xi) / S
    t = np.where(has_depth[..., None], with_depth, stratified)
    if other_object_margin >= 0:
        another = (label > 0) & (label != object_instance[:, None])
        other_object = has_depth & another
        front_of_other = entry[..., None] + (np.maximum(depth - other_object_margin, entry) - entry)[..., None] \
            * (draws + xi) / S
        t = np.where(other_object[..., None], front_of_other, t)
        hidden_box = (other_object & (depth - other_object_margin <= entry)) | (another & ~has_depth)
    t = np.sort(np.maximum(t, near_limit), axis=-1)
    outputs = {
        "ray_origin": np.broadcast_to(origin, (K, R, 3)),
        "ray_dir": direction,
        "sample_t": t,
        "target_rgb": rgb,
        "target_depth": np.where(has_depth, depth, 0.0),
        "target_mask": mask,
        "ray_weight": np.where(hidden_box, 0.0, 1.0) if other_object_margin >= 0 else np.ones((K, R)),
    }
    # Padding rays (objects with no scheduled keyframe) are all zeros.
    return {name: np.where(valid.reshape(valid.shape + (1,) * (value.ndim - 2)), value, 0.0)
            for name, value in outputs.items()}
