"""Render-only, point-query and embedding kernels (no gradients), and `render_image`.

Per-sample MLP scratch as the staged pass (`mlp.sample_mlp`); a kernel set's render, query and
embed kernels are built once per what each depends on (render: the samples per ray, scratch layout
and MLP block; query: the last two; embed: neither), so changing one option rebuilds only its kernel.
"""
import functools

import numpy as np
import taichi as ti

from kernels.spec import ModelSpec
from kernels.taichi.field.common import array_types, point_funcs
from kernels.taichi.field.encodings import build_encoding
from kernels.taichi.field.mlp import MlpLayout, sample_mlp
from kernels.taichi.field.scratch import scratch_access


@functools.lru_cache(maxsize=None)
def _field_at(spec: ModelSpec, dt, feature_major: bool, mlp_block: int):
    """ti.func (grid_shape, grid_color, mlp_geometry, mlp_color, act_g, act_c: template, slot, ks, n, x,
    with_color: template) -> (occupancy, 1 - occupancy, rgb) of one cube point inside the cube."""
    width = spec.embedding_width
    geometry, color = MlpLayout.of(spec.geometry_widths), MlpLayout.of(spec.color_widths)
    encoding = build_encoding(spec, dt)
    _, sset = scratch_access(dt, feature_major)
    mlp = sample_mlp(dt, feature_major, mlp_block)
    zero = 0.0

    @ti.func
    def field_at(grid_shape: ti.template(), grid_color: ti.template(), mlp_geometry: ti.template(),
                 mlp_color: ti.template(), act_g: ti.template(), act_c: ti.template(), slot, ks, n, x,
                 with_color: ti.template()):
        emb_s = encoding.embed(grid_shape, slot, x)
        for q in ti.static(range(width)):
            sset(act_g, ks, n, q, emb_s[q])
        occupancy_v, free_v = mlp.forward(mlp_geometry, slot, act_g, ks, n, geometry)
        rgb = ti.Vector([zero, zero, zero], dt=dt)
        if ti.static(with_color):
            emb_c = encoding.embed(grid_color, slot, x)
            for q in ti.static(range(width)):
                sset(act_c, ks, n, q, emb_c[q])
            rgb, _ = mlp.forward(mlp_color, slot, act_c, ks, n, color)
        return occupancy_v[0], free_v[0], rgb

    return field_at


@functools.lru_cache(maxsize=None)
def render_kernel(spec: ModelSpec, dt, render_samples: int, feature_major: bool, mlp_block: int):
    """Kernel (params..., slots, ray_origin, ray_dir, box_cube, out_rgb, out_depth, out_mask, act_g,
    act_c, min_transmittance): `render_samples` uniform samples per ray inside its box (see
    NeuralFieldKernels.render)."""
    field_at = _field_at(spec, dt, feature_major, mlp_block)
    to_cube, inside, _ = point_funcs(dt)
    _, arr2, arr3, idx1 = array_types(dt)
    zero = 0.0
    midpoint = spec.rendered_depth == "midpoint"

    @ti.kernel
    def render(grid_shape: arr2, grid_color: arr2, mlp_geometry: arr2, mlp_color: arr2, world_to_cube: arr3,
               slots: idx1, ray_origin: arr3, ray_dir: arr3, box_cube: arr2, out_rgb: arr3, out_depth: arr2,
               out_mask: arr2, act_g: arr3, act_c: arr3, min_transmittance: dt):
        for b, r in ti.ndrange(ray_origin.shape[0], ray_origin.shape[1]):
            slot = slots[b]
            origin = to_cube(world_to_cube, slot, ti.Vector([ray_origin[b, r, a] for a in ti.static(range(3))]))
            direction = ti.Vector([zero, zero, zero], dt=dt)
            for row in ti.static(range(3)):
                direction[row] = (world_to_cube[slot, row, 0] * ray_dir[b, r, 0]
                                  + world_to_cube[slot, row, 1] * ray_dir[b, r, 1]
                                  + world_to_cube[slot, row, 2] * ray_dir[b, r, 2])
            t_near = ti.cast(zero, dt)
            t_far = ti.cast(ti.math.inf, dt)
            for a in ti.static(range(3)):
                low, high = box_cube[b, a], box_cube[b, 3 + a]
                if direction[a] != 0.0:
                    t0 = (low - origin[a]) / direction[a]
                    t1 = (high - origin[a]) / direction[a]
                    t_near = ti.max(t_near, ti.min(t0, t1))
                    t_far = ti.min(t_far, ti.max(t0, t1))
                elif origin[a] < low or origin[a] > high:
                    t_far = -1.0
            color_r = ti.Vector([zero, zero, zero], dt=dt)
            depth_r = ti.cast(zero, dt)
            mask_r = ti.cast(zero, dt)
            if t_far > t_near:
                through = ti.cast(1.0, dt)
                step = (t_far - t_near) / render_samples
                for s in range(render_samples):
                    t = t_near + (s + 0.5) * step
                    # the depth the sample's weight stands for (ModelSpec.rendered_depth)
                    d = t
                    if ti.static(midpoint):
                        d = t - 0.5 * step
                    x = origin + t * direction
                    if inside(x):
                        occupancy, free, rgb = field_at(grid_shape, grid_color, mlp_geometry, mlp_color,
                                                        act_g, act_c, slot, b, r, x, True)
                        w = occupancy * through
                        color_r += w * rgb
                        depth_r += w * d
                        mask_r += w
                        through *= free
                        if through < min_transmittance:
                            break
            for a in ti.static(range(3)):
                out_rgb[b, r, a] = color_r[a]
            out_depth[b, r] = depth_r
            out_mask[b, r] = mask_r

    return render


@functools.lru_cache(maxsize=None)
def query_kernel(spec: ModelSpec, dt, feature_major: bool, mlp_block: int):
    """Kernel (params..., points, object_index, points_are_world, out_occupancy, out_rgb, act_g,
    act_c, with_color: template): the field at points (see NeuralFieldKernels.query)."""
    field_at = _field_at(spec, dt, feature_major, mlp_block)
    to_cube, inside, _ = point_funcs(dt)
    arr1, arr2, arr3, idx1 = array_types(dt)
    zero = 0.0

    @ti.kernel
    def query(grid_shape: arr2, grid_color: arr2, mlp_geometry: arr2, mlp_color: arr2, world_to_cube: arr3,
              points: arr2, object_index: idx1, points_are_world: ti.i32, out_occupancy: arr1, out_rgb: arr2,
              act_g: arr3, act_c: arr3, with_color: ti.template()):
        for p in range(points.shape[0]):
            slot = object_index[p]
            x = ti.Vector([points[p, a] for a in ti.static(range(3))])
            if points_are_world != 0:
                x = to_cube(world_to_cube, slot, x)
            occupancy = ti.cast(zero, dt)
            rgb = ti.Vector([zero, zero, zero], dt=dt)
            if inside(x):
                occupancy, _, rgb = field_at(grid_shape, grid_color, mlp_geometry, mlp_color, act_g, act_c,
                                             slot, 0, p, x, with_color)
            out_occupancy[p] = occupancy
            for a in ti.static(range(3)):
                out_rgb[p, a] = rgb[a]

    return query


@functools.lru_cache(maxsize=None)
def embed_kernel(spec: ModelSpec, dt):
    """Kernel (grid, points, object_index, out): the embedding of cube points (a test hook)."""
    width = spec.embedding_width
    encoding = build_encoding(spec, dt)
    _, arr2, _, idx1 = array_types(dt)

    @ti.kernel
    def embed(grid: arr2, points: arr2, object_index: idx1, out: arr2):
        for p in range(points.shape[0]):
            x = ti.Vector([points[p, a] for a in ti.static(range(3))])
            emb = encoding.embed(grid, object_index[p], x)
            for q in ti.static(range(width)):
                out[p, q] = emb[q]

    return embed


@functools.lru_cache(maxsize=None)
def zero_kernel(dt):
    """Kernel (a): zero a 2-D array."""
    arr2 = array_types(dt).arr2

    @ti.kernel
    def zero2d(a: arr2):
        for i, j in a:
            a[i, j] = 0.0

    return zero2d


def render_image(kernels, grid_shape, grid_color, mlp_geometry, mlp_color, world_to_cube,
                 object_slot: int, T_wc: np.ndarray, fx: float, fy: float, cx: float, cy: float,
                 width: int, height: int, min_transmittance: float = 0.0, window=None, box_cube=None):
    """numpy (rgb [H,W,3], depth [H,W] planar metres, mask [H,W]) of one object seen by camera T_wc.

    Pixel (u, v) casts dir = R_wc ((u - cx)/fx, (v - cy)/fy, 1) from the camera centre, so the
    rendered depth is planar z. window (u0, v0, u1, v1), end exclusive: render only those pixels
    (an object's projected box) and return images of that size. box_cube (lower xyz, upper xyz) in
    the object's cube coordinates: sample only that box (default the unit cube;
    `engine.objects.box_in_cube` gives an object's box)."""
    T_wc = np.asarray(T_wc, dtype=np.float64)
    if T_wc.shape != (4, 4):
        raise ValueError(f"T_wc must be a 4x4 camera-to-world matrix, got shape {T_wc.shape}")
    u0, v0, u1, v1 = (0, 0, width, height) if window is None else (int(x) for x in window)
    if not (0 <= u0 < u1 <= width and 0 <= v0 < v1 <= height):
        raise ValueError(f"window {window} must be a non-empty pixel range inside {width}x{height}")
    width, height = u1 - u0, v1 - v0
    u, v = np.meshgrid(np.arange(u0, u1, dtype=np.float64), np.arange(v0, v1, dtype=np.float64))
    camera_dirs = np.stack([(u - cx) / fx, (v - cy) / fy, np.ones_like(u)], axis=-1).reshape(-1, 3)
    dirs = camera_dirs @ T_wc[:3, :3].T
    origins = np.broadcast_to(T_wc[:3, 3], dirs.shape)
    nd = kernels.numpy_dtype
    origin_nd = ti.ndarray(kernels.dtype, (1, dirs.shape[0], 3))
    origin_nd.from_numpy(np.ascontiguousarray(origins[None], dtype=nd))
    dir_nd = ti.ndarray(kernels.dtype, (1, dirs.shape[0], 3))
    dir_nd.from_numpy(np.ascontiguousarray(dirs[None], dtype=nd))
    slots = ti.ndarray(ti.i32, (1,))
    slots.from_numpy(np.array([object_slot], dtype=np.int32))
    box_nd = None
    if box_cube is not None:
        box = np.asarray(box_cube, np.float64).reshape(-1)
        if box.shape != (6,) or not np.all(np.isfinite(box)) or np.any(box[:3] >= box[3:]):
            raise ValueError(f"box_cube must be (lower xyz, upper xyz) with lower < upper, got {box_cube}")
        box_nd = ti.ndarray(kernels.dtype, (1, 6))
        box_nd.from_numpy(box[None].astype(nd))
    rgb, depth, mask = kernels.render(grid_shape, grid_color, mlp_geometry, mlp_color, world_to_cube, slots,
                                      origin_nd, dir_nd, min_transmittance, box_nd)
    return (rgb.to_numpy()[0].reshape(height, width, 3), depth.to_numpy()[0].reshape(height, width),
            mask.to_numpy()[0].reshape(height, width))
