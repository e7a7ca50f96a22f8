"""Float64 reference of occupancy volume rendering (paper supplementary, "Volume rendering details").

w_i = o_i prod_{j<i} (1 - o_j);  C = sum w c,  D = sum w d,  M = sum w,  V = sum w (d - D)^2, with d the
depth each sample's weight stands for (`sample_depths`: t itself, the paper, or the midpoint of t and
the previous sample).
"""
from __future__ import annotations

import numpy as np

from kernels.spec import RENDERED_DEPTHS


def _is_sample(rendered_depth: str) -> bool:
    """True for 'sample', False for 'midpoint' (`ModelSpec.rendered_depth`); anything else is refused."""
    if rendered_depth not in RENDERED_DEPTHS:
        raise ValueError(f"rendered_depth must be one of {RENDERED_DEPTHS}, got {rendered_depth!r}")
    return rendered_depth == "sample"


def sample_depths(t: np.ndarray, rendered_depth: str) -> np.ndarray:
    """d [R,S] of training samples t [R,S] (sorted along each ray) for `ModelSpec.rendered_depth`:
    'sample' d = t; 'midpoint' d_0 = t_0, d_s = (t_{s-1} + t_s) / 2."""
    if _is_sample(rendered_depth):
        return t
    return np.concatenate([t[:, :1], 0.5 * (t[:, :-1] + t[:, 1:])], axis=1)


def composite(occupancy: np.ndarray, rgb: np.ndarray, t: np.ndarray):
    """(C [R,3], D [R], M [R], V [R], w [R,S]) from occupancy [R,S], rgb [R,S,3] and the depth each
    sample's weight stands for, t [R,S] (`sample_depths`)."""
    transmittance = np.cumprod(np.concatenate([np.ones_like(occupancy[:, :1]), 1.0 - occupancy[:, :-1]], axis=1),
                               axis=1)
    weights = occupancy * transmittance
    color = np.sum(weights[:, :, None] * rgb, axis=1)
    depth = np.sum(weights * t, axis=1)
    mask = np.sum(weights, axis=1)
    variance = np.sum(weights * (t - depth[:, None]) ** 2, axis=1)
    return color, depth, mask, variance, weights


def composite_backward(occupancy, rgb, t, d_color, d_depth, d_mask):
    """(d_occupancy [R,S], d_rgb [R,S,3]) for gradients of C, D, M (V is not differentiated); t as
    in `composite`.

    dL/do_i = T_i (g_i - A_{i+1}), g_i = dL/dw_i, A_i = g_i o_i + (1 - o_i) A_{i+1}: no division by 1 - o.
    """
    _, _, _, _, weights = composite(occupancy, rgb, t)
    transmittance = np.cumprod(np.concatenate([np.ones_like(occupancy[:, :1]), 1.0 - occupancy[:, :-1]], axis=1),
                               axis=1)
    g = np.sum(d_color[:, None, :] * rgb, axis=2) + d_depth[:, None] * t + d_mask[:, None]
    d_occupancy = np.zeros_like(occupancy)
    suffix = np.zeros(occupancy.shape[0])
    for i in range(occupancy.shape[1] - 1, -1, -1):
        d_occupancy[:, i] = transmittance[:, i] * (g[:, i] - suffix)
        suffix = g[:, i] * occupancy[:, i] + (1.0 - occupancy[:, i]) * suffix
    d_rgb = weights[:, :, None] * d_color[:, None, :]
    return d_occupancy, d_rgb


def box_interval(origin_cube: np.ndarray, direction_cube: np.ndarray, lower=0.0, upper=1.0):
    """(t_near, t_far, hit) of rays x(t) = o + t d against the box [lower, upper] (default [0,1]^3;
    scalars or per-axis [3]) by the slab test, t_near clamped to >= 0."""
    lower, upper = np.asarray(lower, np.float64), np.asarray(upper, np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):
        inverse = 1.0 / direction_cube
        t0 = (lower - origin_cube) * inverse
        t1 = (upper - origin_cube) * inverse
    parallel = direction_cube == 0.0
    inside_slab = (origin_cube >= lower) & (origin_cube <= upper)
    lo = np.where(parallel, np.where(inside_slab, -np.inf, np.inf), np.minimum(t0, t1))
    hi = np.where(parallel, np.where(inside_slab, np.inf, -np.inf), np.maximum(t0, t1))
    t_near = np.maximum(np.max(lo, axis=-1), 0.0)
    t_far = np.min(hi, axis=-1)
    return t_near, t_far, t_far > t_near


def uniform_samples(t_near: np.ndarray, t_far: np.ndarray, n: int) -> np.ndarray:
    """n midpoints of equal sub-intervals of [t_near, t_far] per ray ([R, n]); no sample sits on a face."""
    return t_near[:, None] + (np.arange(n) + 0.5)[None, :] / n * (t_far - t_near)[:, None]


def uniform_sample_depths(t_near: np.ndarray, t_far: np.ndarray, n: int, rendered_depth: str) -> np.ndarray:
    """d [R, n] of `uniform_samples(t_near, t_far, n)` for `ModelSpec.rendered_depth`: 'sample' the
    samples; 'midpoint' the near face of each sample's cell (the samples' midpoints, with the first
    cell's near face for the first)."""
    t = uniform_samples(t_near, t_far, n)
    if _is_sample(rendered_depth):
        return t
    return t - 0.5 * ((t_far - t_near) / n)[:, None]
