"""Random, reproducible model parameters and ray batches for tests and benchmarks (float64 numpy).

Boxes get random rotations, non-uniform scales and offsets; rays come from cameras around each box
and partly miss it; sample depths straddle the box so some samples fall outside.
"""
from __future__ import annotations

import numpy as np

from kernels.spec import ModelSpec, mlp_layer_offsets


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q *= np.sign(np.diag(r))
    if np.linalg.det(q) < 0:
        q[:, 0] = -q[:, 0]
    return q


def random_mlp(rng: np.random.Generator, widths: tuple[int, ...], gain: float = 1.0) -> np.ndarray:
    """He-scaled weights and small random biases in the flat layout."""
    layers = mlp_layer_offsets(widths)
    flat = np.zeros(layers[-1][1] + layers[-1][3])
    for weight_offset, bias_offset, fan_in, fan_out in layers:
        flat[weight_offset:bias_offset] = rng.normal(size=fan_in * fan_out) * gain * np.sqrt(2.0 / fan_in)
        flat[bias_offset:bias_offset + fan_out] = rng.normal(size=fan_out) * 0.1
    return flat


def random_params(spec: ModelSpec, capacity: int, rng: np.random.Generator) -> dict:
    """Params [capacity, ...]: box k is centred near the origin with extents 0.3-1.2 m."""
    world_to_cube = np.zeros((capacity, 3, 4))
    for k in range(capacity):
        extent = rng.uniform(0.3, 1.2, size=3)
        rotation = random_rotation(rng)
        centre = rng.uniform(-0.2, 0.2, size=3)
        a = np.diag(1.0 / extent) @ rotation.T  # world -> rotated box frame -> unit cube
        world_to_cube[k, :, :3] = a
        world_to_cube[k, :, 3] = 0.5 - a @ centre
    return {
        "grid_shape": rng.uniform(-2.0, 2.0, size=(capacity, spec.grid_size)),
        "grid_color": rng.uniform(-2.0, 2.0, size=(capacity, spec.grid_size)),
        "mlp_geometry": np.stack([random_mlp(rng, spec.geometry_widths) for _ in range(capacity)]),
        "mlp_color": np.stack([random_mlp(rng, spec.color_widths) for _ in range(capacity)]),
        "world_to_cube": world_to_cube,
    }


def cube_to_world(world_to_cube: np.ndarray, x_cube: np.ndarray) -> np.ndarray:
    a, b = world_to_cube[:, :3], world_to_cube[:, 3]
    return np.linalg.solve(a, (x_cube - b).T).T


def random_rays(spec: ModelSpec, params: dict, slots: np.ndarray, rays: int, rng: np.random.Generator,
                padding_fraction: float = 0.1) -> dict:
    """Rays [B, R, ...] from cameras ~2 m from box slots[b], aimed at points in a 1.6x enlarged box."""
    batch = len(slots)
    samples = spec.samples_per_ray
    out = {name: np.zeros(shape) for name, shape in (
        ("ray_origin", (batch, rays, 3)), ("ray_dir", (batch, rays, 3)), ("sample_t", (batch, rays, samples)),
        ("target_rgb", (batch, rays, 3)), ("target_depth", (batch, rays)), ("target_mask", (batch, rays)),
        ("ray_weight", (batch, rays)))}
    for b, slot in enumerate(slots):
        transform = params["world_to_cube"][slot]
        centre = cube_to_world(transform, np.full((1, 3), 0.5))[0]
        direction = rng.normal(size=3)
        camera = centre + 2.0 * direction / np.linalg.norm(direction)
        aims = cube_to_world(transform, rng.uniform(-0.3, 1.3, size=(rays, 3)))
        ray_dir = aims - camera
        ray_dir *= rng.uniform(0.5, 1.5, size=(rays, 1)) / np.linalg.norm(ray_dir, axis=1, keepdims=True)
        # t at which the aim point is reached, samples spread around it (some leave the box)
        t_aim = np.linalg.norm(aims - camera, axis=1) / np.linalg.norm(ray_dir, axis=1)
        spread = rng.uniform(0.05, 0.6, size=(rays, 1)) * t_aim[:, None]
        t = t_aim[:, None] + spread * np.sort(rng.uniform(-1.0, 1.0, size=(rays, samples)), axis=1)
        out["ray_origin"][b] = camera
        out["ray_dir"][b] = ray_dir
        out["sample_t"][b] = t
        out["target_rgb"][b] = rng.uniform(0.0, 1.0, size=(rays, 3))
        out["target_depth"][b] = np.where(rng.uniform(size=rays) < 0.2, 0.0, t_aim * rng.uniform(0.8, 1.2, size=rays))
        out["target_mask"][b] = (rng.uniform(size=rays) < 0.6).astype(np.float64)
        out["ray_weight"][b] = np.where(rng.uniform(size=rays) < padding_fraction, 0.0,
                                        rng.uniform(0.5, 1.5, size=rays))
    return out
