"""Float64 reference of one training step's loss and gradients, and of render-only and point queries.

This is the specification of `kernels/taichi/field/` (`build_kernels`). Arrays follow the kernels'
layout (K objects, R rays per object, S samples per ray): params `grid_shape/grid_color [K, G]`,
`mlp_geometry [K, Pg]`, `mlp_color [K, Pc]`, `world_to_cube [K, 3, 4]`; rays `ray_origin,
ray_dir [K, R, 3]`, `sample_t [K, R, S]`, `target_rgb [K, R, 3]`, `target_depth, target_mask,
ray_weight [K, R]`. Sample positions are x = origin + t dir (dir unnormalised), then
x_cube = A x + b; samples outside the closed unit cube have occupancy 0.
"""
from __future__ import annotations

import numpy as np

from kernels.reference import encoding, losses, mlp, rendering
from kernels.spec import ModelSpec

PARAM_NAMES = ("grid_shape", "grid_color", "mlp_geometry", "mlp_color")


def to_cube(world_to_cube: np.ndarray, points: np.ndarray) -> np.ndarray:
    """x_cube = A x + b for points [..., 3] of one object."""
    return points @ world_to_cube[:, :3].T + world_to_cube[:, 3]


def field(spec: ModelSpec, params: dict, k: int, x_cube: np.ndarray, with_cache: bool = False):
    """Occupancy [P] and rgb [P, 3] of object k at cube points [P, 3] (0 outside the cube)."""
    inside = encoding.inside_unit_cube(x_cube)
    emb_shape = encoding.embedding(spec, params["grid_shape"][k], x_cube)
    emb_color = encoding.embedding(spec, params["grid_color"][k], x_cube)
    occupancy, geometry_inputs = mlp.forward(params["mlp_geometry"][k], spec.geometry_widths, emb_shape)
    rgb, color_inputs = mlp.forward(params["mlp_color"][k], spec.color_widths, emb_color)
    occupancy = np.where(inside, occupancy[:, 0], 0.0)
    rgb = np.where(inside[:, None], rgb, 0.0)
    if with_cache:
        return occupancy, rgb, (inside, geometry_inputs, color_inputs)
    return occupancy, rgb


def training_step(spec: ModelSpec, params: dict, slots: np.ndarray, rays: dict, config: losses.LossConfig,
                  with_gradients: bool = True, frozen_sigma: np.ndarray | None = None):
    """(terms [B, 4], rendered dict of C/D/M/V [B, R], gradients dict shaped like params [C, n]).

    Batch entry b trains params row slots[b]; gradients of entries sharing a row add up.
    frozen_sigma [B, R]: depth normalisers to use instead of sqrt(V + eps) (finite differences of
    the stop-gradient loss); rendered["sigma"] gives the ones of this call."""
    num_objects, num_rays, num_samples = rays["sample_t"].shape
    terms = np.zeros((num_objects, 4))
    rendered = {"rgb": np.zeros((num_objects, num_rays, 3)), "depth": np.zeros((num_objects, num_rays)),
                "mask": np.zeros((num_objects, num_rays)), "variance": np.zeros((num_objects, num_rays)),
                "sigma": np.zeros((num_objects, num_rays))}
    grads = {name: np.zeros_like(np.asarray(params[name], dtype=np.float64)) for name in PARAM_NAMES}
    for b in range(num_objects):
        k = int(slots[b])
        t = np.asarray(rays["sample_t"][b], dtype=np.float64)
        points = rays["ray_origin"][b][:, None, :] + t[:, :, None] * rays["ray_dir"][b][:, None, :]
        x_cube = to_cube(np.asarray(params["world_to_cube"][k], dtype=np.float64), points.reshape(-1, 3))
        occupancy, rgb, (inside, geometry_inputs, color_inputs) = field(spec, params, k, x_cube, with_cache=True)
        o = occupancy.reshape(num_rays, num_samples)
        c = rgb.reshape(num_rays, num_samples, 3)
        d = rendering.sample_depths(t, spec.rendered_depth)
        color, depth, mask, variance, _ = rendering.composite(o, c, d)
        for name, value in zip(("rgb", "depth", "mask", "variance"), (color, depth, mask, variance)):
            rendered[name][b] = value
        weight = np.asarray(rays["ray_weight"][b], dtype=np.float64)
        ray_loss, (d_color, d_depth, d_mask) = losses.ray_losses(
            color, depth, mask, variance, rays["target_rgb"][b], rays["target_depth"][b], rays["target_mask"][b],
            config, sigma=None if frozen_sigma is None else frozen_sigma[b])
        rendered["sigma"][b] = losses.depth_normaliser(variance, config) if frozen_sigma is None else frozen_sigma[b]
        terms[b] = losses.object_terms(ray_loss, weight, config)
        if not with_gradients or weight.sum() <= 0.0:
            continue
        scale = weight / weight.sum()
        d_o, d_c = rendering.composite_backward(o, c, d, d_color * scale[:, None], d_depth * scale, d_mask * scale)
        d_o = np.where(inside, d_o.ravel(), 0.0)
        d_c = np.where(inside[:, None], d_c.reshape(-1, 3), 0.0)
        occupancy_mlp, _ = mlp.forward(params["mlp_geometry"][k], spec.geometry_widths, geometry_inputs[0])
        rgb_mlp, _ = mlp.forward(params["mlp_color"][k], spec.color_widths, color_inputs[0])
        d_geometry, d_emb_shape, _ = mlp.backward(
            params["mlp_geometry"][k], spec.geometry_widths, geometry_inputs, occupancy_mlp, d_o[:, None])
        d_color_mlp, d_emb_color, _ = mlp.backward(
            params["mlp_color"][k], spec.color_widths, color_inputs, rgb_mlp, d_c)
        grads["mlp_geometry"][k] += d_geometry
        grads["mlp_color"][k] += d_color_mlp
        grads["grid_shape"][k] += encoding.embedding_backward(spec, x_cube, d_emb_shape * inside[:, None])
        grads["grid_color"][k] += encoding.embedding_backward(spec, x_cube, d_emb_color * inside[:, None])
    return terms, rendered, grads


def render(spec: ModelSpec, params: dict, slots: np.ndarray, ray_origin: np.ndarray, ray_dir: np.ndarray,
           num_samples: int, box_cube: np.ndarray | None = None):
    """(rgb [B,R,3], depth [B,R], mask [B,R]) of params rows slots[b], n uniform samples (midpoints)
    between the rays' entry (clamped to t >= 0) and exit of box_cube[b] = (lower xyz, upper xyz) in
    cube coordinates (default the unit cube); rays missing it give zeros."""
    num_objects, num_rays, _ = ray_origin.shape
    rgb_out = np.zeros((num_objects, num_rays, 3))
    depth_out = np.zeros((num_objects, num_rays))
    mask_out = np.zeros((num_objects, num_rays))
    for b in range(num_objects):
        k = int(slots[b])
        transform = np.asarray(params["world_to_cube"][k], dtype=np.float64)
        origin_cube = to_cube(transform, ray_origin[b])
        dir_cube = ray_dir[b] @ transform[:, :3].T
        box = np.array([0, 0, 0, 1, 1, 1], np.float64) if box_cube is None else np.asarray(box_cube[b], np.float64)
        t_near, t_far, hit = rendering.box_interval(origin_cube, dir_cube, box[:3], box[3:])
        # a missed ray's interval may be infinite; it is sampled at t = 0 with zero occupancy
        t_near, t_far = np.where(hit, t_near, 0.0), np.where(hit, t_far, 0.0)
        t = rendering.uniform_samples(t_near, t_far, num_samples)
        d = rendering.uniform_sample_depths(t_near, t_far, num_samples, spec.rendered_depth)
        x_cube = origin_cube[:, None, :] + t[:, :, None] * dir_cube[:, None, :]
        x_cube = np.where(hit[:, None, None], x_cube, 0.5)
        occupancy, rgb = field(spec, params, k, x_cube.reshape(-1, 3))
        occupancy = np.where(np.repeat(hit, num_samples), occupancy, 0.0)
        color, depth, mask, _, _ = rendering.composite(occupancy.reshape(num_rays, num_samples),
                                                       rgb.reshape(num_rays, num_samples, 3), d)
        rgb_out[b], depth_out[b], mask_out[b] = color, depth, mask
    return rgb_out, depth_out, mask_out


def query(spec: ModelSpec, params: dict, points: np.ndarray, object_index: np.ndarray, points_are_world: bool):
    """(occupancy [P], rgb [P, 3]) of object object_index[p] at points[p] (cube or world coordinates)."""
    occupancy = np.zeros(points.shape[0])
    rgb = np.zeros((points.shape[0], 3))
    for k in np.unique(object_index):
        selected = object_index == k
        x = points[selected].astype(np.float64)
        if points_are_world:
            x = to_cube(np.asarray(params["world_to_cube"][k], dtype=np.float64), x)
        occupancy[selected], rgb[selected] = field(spec, params, int(k), x)
    return occupancy, rgb
