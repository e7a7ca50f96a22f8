"""Ray sampler kernel: keyframe store -> per-object training rays, in one launch for all objects.

Twin of `kernels.reference.sampler` (read its docstring for the specification). The counter-based
hash makes the draws independent of thread scheduling, so CPU runs are reproducible bit for bit
and a resumed run continues with exactly the numbers an uninterrupted one would have drawn.
"""

import functools

import numpy as np
import taichi as ti

from kernels.taichi import runtime


@ti.func
def pcg_hash(x):
    state = x * ti.u32(747796405) + ti.u32(2891336453)
    word = ((state >> ((state >> ti.u32(28)) + ti.u32(4))) ^ state) * ti.u32(277803737)
    return (word >> ti.u32(22)) ^ word


@ti.func
def hashed_uniform(seed, step, obj, ray, draw):
    h = pcg_hash(draw + pcg_hash(ray + pcg_hash(obj + pcg_hash(step + pcg_hash(seed)))))
    return ti.cast(h >> ti.u32(8), ti.f64) * (1.0 / 16777216.0)


class RaySampler:
    """The sampler kernel of one (samples per ray, float type). Arguments as the kernel's; numpy
    arrays among them (a step's keyframe schedule) go into cached device arrays through
    `runtime.upload`, which does not wait for the device (passing numpy to a Taichi kernel does)."""

    def __init__(self, kernel):
        self.kernel = kernel
        self._staged: dict = {}

    def __call__(self, *arguments):
        device = []
        for index, argument in enumerate(arguments):
            if isinstance(argument, np.ndarray):
                key = (index, argument.shape, argument.dtype.str)
                if key not in self._staged:
                    self._staged[key] = ti.ndarray(runtime.twin_of(argument.dtype), argument.shape)
                runtime.upload(self._staged[key], argument)
                argument = self._staged[key]
            device.append(argument)
        self.kernel(*device)


@functools.lru_cache(maxsize=None)
def build_sampler(samples_per_ray: int, dtype=ti.f32) -> RaySampler:
    """Compile-time constants: samples per ray and the float type of the outputs."""
    S = samples_per_ray

    @ti.kernel
    def sample_rays(
        frame_rgb: ti.types.ndarray(dtype=ti.u8, ndim=4),
        frame_depth: ti.types.ndarray(dtype=ti.f32, ndim=3),
        frame_instance: ti.types.ndarray(dtype=ti.i32, ndim=3),
        frame_pose: ti.types.ndarray(dtype=ti.f32, ndim=3),
        object_keyframes: ti.types.ndarray(dtype=ti.i32, ndim=2),
        object_keyframe_boxes: ti.types.ndarray(dtype=ti.i32, ndim=3),
        object_instance: ti.types.ndarray(dtype=ti.i32, ndim=1),
        object_slot: ti.types.ndarray(dtype=ti.i32, ndim=1),
        world_to_cube: ti.types.ndarray(dtype=dtype, ndim=3),
        fx: ti.f64, fy: ti.f64, cx: ti.f64, cy: ti.f64,
        sigma: ti.f64, seed: ti.u32, step: ti.u32, near_limit: ti.f64, other_object_margin: ti.f64,
        ray_origin: ti.types.ndarray(dtype=dtype, ndim=3),
        ray_dir: ti.types.ndarray(dtype=dtype, ndim=3),
        sample_t: ti.types.ndarray(dtype=dtype, ndim=3),
        target_rgb: ti.types.ndarray(dtype=dtype, ndim=3),
        target_depth: ti.types.ndarray(dtype=dtype, ndim=2),
        target_mask: ti.types.ndarray(dtype=dtype, ndim=2),
        ray_weight: ti.types.ndarray(dtype=dtype, ndim=2),
    ):
        K, R = ray_weight.shape[0], ray_weight.shape[1]
        J = object_keyframes.shape[1]
        for k, r in ti.ndrange(K, R):
            used = 0
            for j in range(J):
                if object_keyframes[k, j] >= 0:
                    used += 1
            if used == 0:
                ray_weight[k, r] = 0.0
                target_mask[k, r] = 0.0
                target_depth[k, r] = 0.0
                for c in ti.static(range(3)):
                    ray_origin[k, r, c] = 0.0
                    ray_dir[k, r, c] = 0.0
                    target_rgb[k, r, c] = 0.0
                for s in ti.static(range(S)):
                    sample_t[k, r, s] = 0.0
            else:
                j = r % used
                slot = object_keyframes[k, j]
                model = object_slot[k]
                u0 = object_keyframe_boxes[k, j, 0]
                v0 = object_keyframe_boxes[k, j, 1]
                u1 = object_keyframe_boxes[k, j, 2]
                v1 = object_keyframe_boxes[k, j, 3]
                ku, kr = ti.cast(k, ti.u32), ti.cast(r, ti.u32)
                pu = u0 + ti.min(ti.cast(ti.floor(hashed_uniform(seed, step, ku, kr, ti.u32(0)) * (u1 - u0)), ti.i32),
                                 u1 - u0 - 1)
                pv = v0 + ti.min(ti.cast(ti.floor(hashed_uniform(seed, step, ku, kr, ti.u32(1)) * (v1 - v0)), ti.i32),
                                 v1 - v0 - 1)
                depth = ti.cast(frame_depth[slot, pv, pu], ti.f64)
                cam = ti.Vector([(pu - cx) / fx, (pv - cy) / fy, 1.0], dt=ti.f64)
                direction = ti.Vector([0.0, 0.0, 0.0], dt=ti.f64)
                origin = ti.Vector([0.0, 0.0, 0.0], dt=ti.f64)
                for a in ti.static(range(3)):
                    origin[a] = ti.cast(frame_pose[slot, a, 3], ti.f64)
                    for b in ti.static(range(3)):
                        direction[a] += ti.cast(frame_pose[slot, a, b], ti.f64) * cam[b]
                entry = ti.cast(-1e30, ti.f64)
                exit_ = ti.cast(1e30, ti.f64)
                for a in ti.static(range(3)):
                    oc = ti.cast(world_to_cube[model, a, 3], ti.f64)
                    dc = ti.cast(0.0, ti.f64)
                    for b in ti.static(range(3)):
                        m = ti.cast(world_to_cube[model, a, b], ti.f64)
                        oc += m * origin[b]
                        dc += m * direction[b]
                    if ti.abs(dc) < 1e-12:
                        dc = ti.cast(1e-12, ti.f64)
                    t0 = (0.0 - oc) / dc
                    t1 = (1.0 - oc) / dc
                    entry = ti.max(entry, ti.min(t0, t1))
                    exit_ = ti.min(exit_, ti.max(t0, t1))
                entry = ti.max(entry, near_limit)
                exit_ = ti.max(exit_, entry)
                t = ti.Vector([0.0] * S, dt=ti.f64)
                label = frame_instance[slot, pv, pu]
                weight = 1.0
                other_object = other_object_margin >= 0.0 and label > 0 and label != object_instance[k]
                if other_object and depth <= 0.0:  # another object, at an unknown depth: nothing known
                    weight = 0.0
                if depth > 0.0 and other_object:
                    front_end = ti.max(depth - other_object_margin, entry)
                    if front_end <= entry:  # the other object hides the whole box: nothing seen through
                        weight = 0.0
                    for s in ti.static(range(S)):
                        xi = hashed_uniform(seed, step, ku, kr, ti.u32(2 + s))
                        t[s] = entry + (front_end - entry) * (s + xi) / S
                elif depth > 0.0:
                    for s in ti.static(range(S - 1)):
                        xi = hashed_uniform(seed, step, ku, kr, ti.u32(2 + s))
                        xi2 = hashed_uniform(seed, step, ku, kr, ti.u32(2 + S + s))
                        g = ti.sqrt(-2.0 * ti.log(1.0 - xi)) * ti.cos(2.0 * 3.141592653589793 * xi2)
                        t[s] = depth + sigma * g
                    front_end = ti.max(depth - 3.0 * sigma, entry)
                    t[S - 1] = entry + hashed_uniform(seed, step, ku, kr, ti.u32(2 + S - 1)) * (front_end - entry)
                else:
                    for s in ti.static(range(S)):
                        xi = hashed_uniform(seed, step, ku, kr, ti.u32(2 + s))
                        t[s] = entry + (exit_ - entry) * (s + xi) / S
                for s in ti.static(range(S)):
                    t[s] = ti.max(t[s], near_limit)
                for i in ti.static(range(1, S)):
                    for q in ti.static(range(i, 0, -1)):
                        lo = ti.min(t[q - 1], t[q])
                        hi = ti.max(t[q - 1], t[q])
                        t[q - 1] = lo
                        t[q] = hi
                for s in ti.static(range(S)):
                    sample_t[k, r, s] = ti.cast(t[s], dtype)
                for c in ti.static(range(3)):
                    ray_origin[k, r, c] = ti.cast(origin[c], dtype)
                    ray_dir[k, r, c] = ti.cast(direction[c], dtype)
                    target_rgb[k, r, c] = ti.cast(frame_rgb[slot, pv, pu, c], dtype) / 255.0
                target_depth[k, r] = ti.cast(ti.max(depth, 0.0), dtype)
                target_mask[k, r] = ti.cast(1.0 if label == object_instance[k] else 0.0, dtype)
                ray_weight[k, r] = ti.cast(weight, dtype)

    return RaySampler(sample_rays)


class RayBatch:
    """Device buffers of one batch of training rays, [K, R, ...], reused across steps."""

    def __init__(self, objects: int, rays: int, samples: int, dtype=ti.f32):
        self.shape = (objects, rays, samples)
        self.ray_origin = ti.ndarray(dtype, (objects, rays, 3))
        self.ray_dir = ti.ndarray(dtype, (objects, rays, 3))
        self.sample_t = ti.ndarray(dtype, (objects, rays, samples))
        self.target_rgb = ti.ndarray(dtype, (objects, rays, 3))
        self.target_depth = ti.ndarray(dtype, (objects, rays))
        self.target_mask = ti.ndarray(dtype, (objects, rays))
        self.ray_weight = ti.ndarray(dtype, (objects, rays))

    def arrays(self):
        return (self.ray_origin, self.ray_dir, self.sample_t, self.target_rgb, self.target_depth,
                self.target_mask, self.ray_weight)

    def to_numpy(self) -> dict:
        names = ("ray_origin", "ray_dir", "sample_t", "target_rgb", "target_depth", "target_mask", "ray_weight")
        return {name: array.to_numpy() for name, array in zip(names, self.arrays())}
