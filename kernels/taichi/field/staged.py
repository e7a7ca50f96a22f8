"""The staged training pass (the CUDA default): per-sample scratch between offloaded loops.

One launch: the opening loops (`compositing.begin_step`), then
  1. per sample: world -> cube, both embeddings, geometry and colour MLP forward; layer inputs
     kept in scratch;
  2. per ray: occupancy compositing, losses, dL/d(occupancy, rgb) of every sample (suffix form,
     no division by 1 - o);
  3. per sample: MLP backward (layer output deltas into scratch) and the encodings' backward
     (grid gradients: atomic adds to 8 corners x L levels);
  4. per (object, sample tile, MLP parameter): weight/bias gradient = sum over the tile of
     delta x input in a local accumulator, one atomic add per (tile, parameter).
K = 50, R = 9600, f32 on an H200: 39.9 ms per step with AdamW (12.5x the fp32 floor); 43.4 ms on
an H100.
"""
import functools
import math
import typing

import taichi as ti

from kernels.spec import ModelSpec
from kernels.taichi.field.common import array_types, point_funcs
from kernels.taichi.field.compositing import compositing
from kernels.taichi.field.encodings import build_encoding
from kernels.taichi.field.mlp import MlpLayout, sample_mlp, weight_gradient_reduction
from kernels.taichi.field.scratch import Buffers, scratch_access

REGISTER_BLOCK = 4
"""Rows of the weight-gradient reduction's register blocks (4 x 8). Only blocks are unrolled,
never the 64-wide loops."""


class StagedOptions(typing.NamedTuple):
    """Compile-time options of the staged pass (build_kernels documents them)."""

    feature_major: bool
    reduction_tile: int
    interleaved_reduction: bool
    mlp_block: int


class StagedPass:
    """The staged pass of one (spec, float type, options); one Taichi kernel."""

    fused = False

    def __init__(self, spec: ModelSpec, dt, options: StagedOptions):
        self.spec, self.dtype, self.options = spec, dt, options
        self.geometry = MlpLayout.of(spec.geometry_widths)
        self.color = MlpLayout.of(spec.color_widths)
        self.kernel = _build(spec, dt, options, self.geometry, self.color)

    def launch(self, buffers: Buffers, arrays: tuple, scalars: tuple, batch: int, rays: int) -> None:
        """One launch over `arrays` (the train_step arrays, then terms, object_weight, ray_out)."""
        n = rays * self.spec.samples_per_ray
        sample_out = buffers.samples("sample_out", batch, n, 8)
        sample_grad = buffers.samples("sample_grad", batch, n, 4)
        act_g = buffers.samples("act_geometry", batch, n, self.geometry.activation_width)
        act_c = buffers.samples("act_color", batch, n, self.color.activation_width)
        delta_g = buffers.samples("delta_geometry", batch, n, self.geometry.delta_width)
        delta_c = buffers.samples("delta_color", batch, n, self.color.delta_width)
        tiles = max(1, math.ceil(n / self.options.reduction_tile))  # == lanes when interleaved
        self.kernel(*arrays, sample_out, sample_grad, act_g, act_c, delta_g, delta_c, *scalars, tiles)


@functools.lru_cache(maxsize=None)
def staged_pass(spec: ModelSpec, dt, options: StagedOptions) -> StagedPass:
    """The staged pass, built once per (spec, float type, options)."""
    return StagedPass(spec, dt, options)


def _build(spec: ModelSpec, dt, options: StagedOptions, geometry: MlpLayout, color: MlpLayout):
    width = spec.embedding_width
    num_samples = spec.samples_per_ray
    encoding = build_encoding(spec, dt)
    to_cube, inside, _ = point_funcs(dt)
    sget, sset = scratch_access(dt, options.feature_major)
    mlp = sample_mlp(dt, options.feature_major, options.mlp_block)
    reduce_weight_gradients = weight_gradient_reduction(dt, options.feature_major, options.reduction_tile,
                                                        options.interleaved_reduction, REGISTER_BLOCK)
    rays_ = compositing(dt, num_samples, spec.rendered_depth)
    arr1, arr2, arr3, idx1 = array_types(dt)
    zero = 0.0

    @ti.func
    def load_sample(samples: ti.template(), b, r, s: ti.template()):
        """(o, 1 - o, rgb, t) of sample s of ray r from the forward's scratch (columns o, rgb, 1 - o, 1 - rgb)."""
        sample_out, sample_t = ti.static(samples)
        n = r * num_samples + s
        return (sget(sample_out, b, n, 0), sget(sample_out, b, n, 4),
                ti.Vector([sget(sample_out, b, n, 1 + a) for a in ti.static(range(3))], dt=dt), sample_t[b, r, s])

    @ti.func
    def store_gradient(sample_grad: ti.template(), b, r, s: ti.template(), d_occupancy, d_rgb, o_s, free_s, c_s):
        n = r * num_samples + s
        sset(sample_grad, b, n, 0, d_occupancy)
        for a in ti.static(range(3)):
            sset(sample_grad, b, n, 1 + a, d_rgb[a])

    @ti.kernel
    def train_staged(grid_shape: arr2, grid_color: arr2, mlp_geometry: arr2, mlp_color: arr2, world_to_cube: arr3,
                     grad_grid_shape: arr2, grad_grid_color: arr2, grad_mlp_geometry: arr2, grad_mlp_color: arr2,
                     slots: idx1, ray_origin: arr3, ray_dir: arr3, sample_t: arr3, target_rgb: arr3,
                     target_depth: arr2, target_mask: arr2, ray_weight: arr2,
                     terms: arr2, object_weight: arr1, ray_out: arr3, sample_out: arr3, sample_grad: arr3,
                     act_g: arr3, act_c: arr3, delta_g: arr3, delta_c: arr3,
                     color_weight: dt, mask_weight: dt, variance_epsilon: dt, zero_grads: ti.i32, tiles: ti.i32):
        batch = sample_t.shape[0]
        rays = sample_t.shape[1]
        n_total = rays * num_samples
        rays_.begin_step(grad_grid_shape, grad_grid_color, grad_mlp_geometry, grad_mlp_color, terms, object_weight,
                         ray_weight, zero_grads)
        # 1. per-sample forward
        for b, n in ti.ndrange(batch, n_total):
            r = n // num_samples
            s = n - r * num_samples
            occupancy = ti.cast(zero, dt)
            free = ti.cast(1.0, dt)  # 1 - occupancy, as sigmoid(-pre): exact where o -> 1 in f32
            rgb = ti.Vector([zero, zero, zero], dt=dt)
            rgb_complement = ti.Vector([zero, zero, zero], dt=dt)
            if ray_weight[b, r] > 0.0:
                slot = slots[b]
                t = sample_t[b, r, s]
                p = ti.Vector([ray_origin[b, r, a] + t * ray_dir[b, r, a] for a in ti.static(range(3))])
                x = to_cube(world_to_cube, slot, p)
                if inside(x):
                    emb_s = encoding.embed(grid_shape, slot, x)
                    emb_c = encoding.embed(grid_color, slot, x)
                    for q in ti.static(range(width)):
                        sset(act_g, b, n, q, emb_s[q])
                        sset(act_c, b, n, q, emb_c[q])
                    occupancy_v, free_v = mlp.forward(mlp_geometry, slot, act_g, b, n, geometry)
                    occupancy = occupancy_v[0]
                    free = free_v[0]
                    rgb, rgb_complement = mlp.forward(mlp_color, slot, act_c, b, n, color)
            # columns: o, rgb, 1 - o, 1 - rgb
            sset(sample_out, b, n, 0, occupancy)
            sset(sample_out, b, n, 4, free)
            for a in ti.static(range(3)):
                sset(sample_out, b, n, 1 + a, rgb[a])
                sset(sample_out, b, n, 5 + a, rgb_complement[a])
        # 2. per-ray compositing, losses, per-sample output gradients
        for b, r in ti.ndrange(batch, rays):
            weight_r = ray_weight[b, r]
            if weight_r > 0.0:
                scale = weight_r / object_weight[b]
                color_r, depth_r, mask_r, variance_r, o, free, cs, ts, transmittance = rays_.composite(
                    (sample_out, sample_t), load_sample, b, r)
                loss_depth, loss_color, loss_mask, g_depth, g_color, g_mask = rays_.ray_losses(
                    color_r, depth_r, mask_r, variance_r, (target_rgb, target_depth, target_mask), b, r, scale,
                    color_weight, mask_weight, variance_epsilon)
                ti.atomic_add(terms[b, 0], scale * loss_depth)
                ti.atomic_add(terms[b, 1], scale * loss_color)
                ti.atomic_add(terms[b, 2], scale * loss_mask)
                ti.atomic_add(terms[b, 3], scale * (loss_depth + color_weight * loss_color
                                                    + mask_weight * loss_mask))
                rays_.sample_gradients(o, free, cs, ts, transmittance, g_depth, g_color, g_mask, sample_grad,
                                       store_gradient, b, r)
                rays_.store_ray(ray_out, b, r, color_r, depth_r, mask_r, variance_r, loss_depth, loss_color, loss_mask,
                                color_weight, mask_weight)
            else:
                rays_.clear_ray(ray_out, b, r)
                for s in ti.static(range(num_samples)):
                    for q in ti.static(range(4)):
                        sset(sample_grad, b, r * num_samples + s, q, ti.cast(zero, dt))
        # 3. per-sample backward: MLP deltas, encoding gradients
        for b, n in ti.ndrange(batch, n_total):
            r = n // num_samples
            s = n - r * num_samples
            slot = slots[b]
            t = sample_t[b, r, s]
            p = ti.Vector([ray_origin[b, r, a] + t * ray_dir[b, r, a] for a in ti.static(range(3))])
            x = to_cube(world_to_cube, slot, p)
            if ray_weight[b, r] > 0.0 and inside(x):
                d_occ = ti.Vector([sget(sample_grad, b, n, 0) * sget(sample_out, b, n, 0) * sget(sample_out, b, n, 4)])
                d_emb_s = mlp.backward(mlp_geometry, slot, act_g, delta_g, b, n, geometry, d_occ)
                d_rgb = ti.Vector([zero, zero, zero], dt=dt)
                for a in ti.static(range(3)):
                    d_rgb[a] = sget(sample_grad, b, n, 1 + a) * sget(sample_out, b, n, 1 + a) * sget(
                        sample_out, b, n, 5 + a)
                d_emb_c = mlp.backward(mlp_color, slot, act_c, delta_c, b, n, color, d_rgb)
                encoding.backward(grad_grid_shape, slot, x, d_emb_s)
                encoding.backward(grad_grid_color, slot, x, d_emb_c)
            else:
                mlp.zero_deltas(delta_g, b, n, geometry)
                mlp.zero_deltas(delta_c, b, n, color)
        # 4. MLP weight gradients per (object, tile, parameter)
        reduce_weight_gradients(grad_mlp_geometry, slots, act_g, delta_g, geometry, batch, n_total, tiles)
        reduce_weight_gradients(grad_mlp_color, slots, act_c, delta_c, color, batch, n_total, tiles)

    return train_staged
