"""Occupancy compositing of one ray, the training losses, and their gradients with respect to every
sample's occupancy and colour; plus the opening loops of a training launch (accumulators and the
per-object loss normaliser). Both training passes call these; float64 twins:
`kernels.reference.rendering` (compositing) and `kernels.reference.losses` (losses).

w_s = o_s T_s with T_s = prod_{j<s} (1 - o_j); C = sum w c, D = sum w d, M = sum w,
V = sum w (d - D)^2, d_s the depth sample s stands for (`ModelSpec.rendered_depth`: t_s, or
(t_{s-1} + t_s) / 2 with d_0 = t_0). Per ray L = L_depth + lambda_col L_col + lambda_mask L_mask, scaled by
ray_weight / sum of the object's ray weights; sqrt(V + eps) is a stop-gradient constant.

Each pass hands in how it reads a sample (`load`) and where a sample's gradients go (`store`);
the shared loops call them where the passes used to read and write inline. Keep it that way: Taichi
compiles the CPU kernels with fast math, and LLVM's reassociation orders a product's factors by
where their loads sit, so moving a load changes results in the last bits (CPU runs are
bit-reproducible, and stayed bit-identical through this split).
"""
import functools
import typing

import taichi as ti

RAY_OUTPUTS = 7
"""Columns of a training launch's per-ray output: rgb (3), depth, mask, variance, loss."""


class Compositing(typing.NamedTuple):
    begin_step: typing.Callable
    composite: typing.Callable
    ray_losses: typing.Callable
    sample_gradients: typing.Callable
    store_ray: typing.Callable
    clear_ray: typing.Callable


@functools.lru_cache(maxsize=None)
def compositing(dt, num_samples: int, rendered_depth: str) -> Compositing:
    """The ti.funcs for rays of `num_samples` samples (a compile-time constant: unrolled), whose
    weights stand for the depths `rendered_depth` ('midpoint' or 'sample', `ModelSpec`) names."""
    zero = 0.0
    midpoint = rendered_depth == "midpoint"

    @ti.func
    def begin_step(grad_grid_shape: ti.template(), grad_grid_color: ti.template(),
                   grad_mlp_geometry: ti.template(), grad_mlp_color: ti.template(), terms: ti.template(),
                   object_weight: ti.template(), ray_weight: ti.template(), zero_grads):
        """The opening loops of both training passes (inlined: each stays a parallel top-level loop):
        zero the loss accumulators (and the gradients, unless accumulating), sum each object's
        ray weights (the loss normaliser)."""
        for b in range(ray_weight.shape[0]):
            object_weight[b] = 0.0
            for q in ti.static(range(4)):
                terms[b, q] = 0.0
        # (the test sits inside the loops: a loop under an `if` would not be parallelised)
        for c, g in grad_grid_shape:
            if zero_grads != 0:
                grad_grid_shape[c, g] = 0.0
        for c, g in grad_grid_color:
            if zero_grads != 0:
                grad_grid_color[c, g] = 0.0
        for c, q in grad_mlp_geometry:
            if zero_grads != 0:
                grad_mlp_geometry[c, q] = 0.0
        for c, q in grad_mlp_color:
            if zero_grads != 0:
                grad_mlp_color[c, q] = 0.0
        for b, r in ti.ndrange(ray_weight.shape[0], ray_weight.shape[1]):
            ti.atomic_add(object_weight[b], ray_weight[b, r])

    @ti.func
    def composite(samples: ti.template(), load: ti.template(), b, r):
        """(rgb, depth, mask, variance) of one ray and its samples' (occupancy [S], 1 - occupancy [S],
        rgb [S, 3], depth d [S], transmittance [S]); `load(samples, b, r, s: template)` gives sample
        s's (o, 1 - o, rgb [3], t) (1 - o as sigmoid(-pre): exact where o -> 1 in f32)."""
        o = ti.Vector([zero] * num_samples, dt=dt)
        transmittance = ti.Vector([zero] * num_samples, dt=dt)
        free = ti.Vector([zero] * num_samples, dt=dt)
        ts = ti.Vector([zero] * num_samples, dt=dt)
        cs = ti.Matrix([[zero] * 3 for _ in range(num_samples)], dt=dt)
        color_r = ti.Vector([zero, zero, zero], dt=dt)
        depth_r = ti.cast(zero, dt)
        mask_r = ti.cast(zero, dt)
        through = ti.cast(1.0, dt)
        previous_t = ti.cast(zero, dt)
        for s in ti.static(range(num_samples)):
            o_s, free_s, c_s, t_s = load(samples, b, r, s)
            o[s] = o_s
            free[s] = free_s
            for a in ti.static(range(3)):
                cs[s, a] = c_s[a]
            if ti.static(midpoint and s > 0):
                ts[s] = 0.5 * (previous_t + t_s)
            else:
                ts[s] = t_s
            previous_t = t_s
            transmittance[s] = through
            w = o[s] * through
            for a in ti.static(range(3)):
                color_r[a] += w * cs[s, a]
            depth_r += w * ts[s]
            mask_r += w
            through *= free[s]
        variance_r = ti.cast(zero, dt)
        for s in ti.static(range(num_samples)):
            variance_r += o[s] * transmittance[s] * (ts[s] - depth_r) ** 2
        return color_r, depth_r, mask_r, variance_r, o, free, cs, ts, transmittance

    @ti.func
    def ray_losses(color_r, depth_r, mask_r, variance_r, targets: ti.template(), b, r, scale,
                   color_weight: ti.template(), mask_weight: ti.template(), variance_epsilon: ti.template()):
        """(L_depth, L_col, L_mask, dL/dD, dL/dC [3], dL/dM) of ray r of batch entry b against
        targets = (target_rgb, target_depth, target_mask), the gradients of
        scale * (L_depth + lambda_col L_col + lambda_mask L_mask); no depth term where depth is 0.
        (The weights are templates so that a kernel argument is read where it is used, as the
        passes read it before the split: see the module docstring.)"""
        target_rgb, target_depth, target_mask = ti.static(targets)
        sigma = ti.sqrt(variance_r + variance_epsilon)
        m_gt = target_mask[b, r]
        d_gt = target_depth[b, r]
        valid_depth = ti.cast(1.0 if d_gt > 0.0 else 0.0, dt)
        loss_depth = valid_depth * m_gt * ti.abs(d_gt - depth_r) / sigma
        g_depth = -valid_depth * m_gt * ti.math.sign(d_gt - depth_r) / sigma * scale
        loss_color = ti.cast(zero, dt)
        g_color = ti.Vector([zero, zero, zero], dt=dt)
        for a in ti.static(range(3)):
            residual = target_rgb[b, r, a] - color_r[a]
            loss_color += m_gt * ti.abs(residual)
            g_color[a] = -color_weight * m_gt * ti.math.sign(residual) * scale
        loss_mask = ti.abs(m_gt - mask_r)
        g_mask = -mask_weight * ti.math.sign(m_gt - mask_r) * scale
        return loss_depth, loss_color, loss_mask, g_depth, g_color, g_mask

    @ti.func
    def sample_gradients(o, free, cs, ts, transmittance, g_depth, g_color, g_mask, out: ti.template(),
                         store: ti.template(), b, r):
        """dL/do and dL/drgb [3] of every sample, in suffix form (no division by 1 - o):
        dL/do_s = T_s (g_s - A_{s+1}), g_s = dL/dw_s, A_s = g_s o_s + (1 - o_s) A_{s+1}; handed to
        `store(out, b, r, s: template, dL/do_s, dL/drgb_s, o_s, 1 - o_s, rgb_s)`, last sample first."""
        suffix = ti.cast(zero, dt)
        for s_rev in ti.static(range(num_samples)):
            s = ti.static(num_samples - 1 - s_rev)
            g = g_depth * ts[s] + g_mask
            for a in ti.static(range(3)):
                g += g_color[a] * cs[s, a]
            store(out, b, r, s, transmittance[s] * (g - suffix),
                  ti.Vector([o[s] * transmittance[s] * g_color[a] for a in ti.static(range(3))], dt=dt),
                  o[s], free[s], ti.Vector([cs[s, a] for a in ti.static(range(3))], dt=dt))
            suffix = g * o[s] + free[s] * suffix

    @ti.func
    def store_ray(ray_out: ti.template(), b, r, color_r, depth_r, mask_r, variance_r, loss_depth, loss_color,
                  loss_mask, color_weight: ti.template(), mask_weight: ti.template()):
        """The ray's renders and its loss L_depth + lambda_col L_col + lambda_mask L_mask (unweighted)."""
        for a in ti.static(range(3)):
            ray_out[b, r, a] = color_r[a]
        ray_out[b, r, 3] = depth_r
        ray_out[b, r, 4] = mask_r
        ray_out[b, r, 5] = variance_r
        ray_out[b, r, 6] = loss_depth + color_weight * loss_color + mask_weight * loss_mask

    @ti.func
    def clear_ray(ray_out: ti.template(), b, r):
        for q in ti.static(range(RAY_OUTPUTS)):
            ray_out[b, r, q] = 0.0

    return Compositing(begin_step, composite, ray_losses, sample_gradients, store_ray, clear_ray)
