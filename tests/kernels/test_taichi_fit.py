"""Tiny fitting test (issue 3): one object, an analytically rendered sphere, rays sampled as the
mapper does (13 normal samples around the depth with 3 sigma = 5 cm + 1 uniform in front; box
sampled uniformly for rays missing the sphere), AdamW at the paper's learning rates. The loss must
fall > 10x and the 0.5-occupancy surface, found by point queries, must sit on the sphere."""
import numpy as np
import taichi as ti

from neural_field_cases import SPEC
from kernels.reference import rendering
from kernels.taichi.adamw import AdamWConfig, adamw_step
from kernels.taichi.field import (LossConfig, as_ndarray, build_kernels, gradient_arrays,
                                         param_arrays)
from kernels.taichi.params import ObjectModels

RADIUS = 0.2
"""Sphere radius (m), centred at the world origin inside the box [-0.3, 0.3]^3."""
HALF_BOX = 0.3
SIGMA = 0.05 / 3.0
STEPS = 300
RAYS = 1024


def sphere_colour(points: np.ndarray) -> np.ndarray:
    return 0.5 + 0.4 * points / RADIUS


def make_rays(rng: np.random.Generator, count: int) -> dict:
    """Rays from cameras 0.9-1.3 m away, dir = R_wc (x, y, 1) so t is planar depth."""
    centres = rng.normal(size=(count, 3))
    centres *= rng.uniform(0.9, 1.3, size=(count, 1)) / np.linalg.norm(centres, axis=1, keepdims=True)
    forward = -centres / np.linalg.norm(centres, axis=1, keepdims=True)
    helper = np.where(np.abs(forward[:, 2:3]) < 0.9, [[0.0, 0.0, 1.0]], [[1.0, 0.0, 0.0]])
    right = np.cross(forward, helper)
    right /= np.linalg.norm(right, axis=1, keepdims=True)
    down = np.cross(forward, right)
    xy = rng.uniform(-0.25, 0.25, size=(count, 2))
    dirs = xy[:, :1] * right + xy[:, 1:] * down + forward
    # sphere hit
    b = np.sum(centres * dirs, axis=1)
    a = np.sum(dirs * dirs, axis=1)
    c = np.sum(centres * centres, axis=1) - RADIUS**2
    disc = b * b - a * c
    hit = disc > 0
    t_hit = np.where(hit, (-b - np.sqrt(np.maximum(disc, 0))) / a, 0.0)
    # box interval (cube = (x + 0.3) / 0.6)
    t_near, t_far, in_box = rendering.box_interval((centres + HALF_BOX) / (2 * HALF_BOX),
                                                         dirs / (2 * HALF_BOX))
    keep = in_box
    centres, dirs, hit, t_hit, t_near, t_far = (x[keep] for x in (centres, dirs, hit, t_hit, t_near, t_far))
    n = len(centres)
    samples = SPEC.samples_per_ray
    near_surface = t_hit[:, None] + SIGMA * rng.normal(size=(n, samples - 1))
    in_front = rng.uniform(t_near, np.maximum(t_near, t_hit - 3 * SIGMA))[:, None]
    surface_t = np.sort(np.concatenate([in_front, near_surface], axis=1), axis=1)
    uniform_t = np.sort(rng.uniform(t_near[:, None], t_far[:, None], size=(n, samples)), axis=1)
    points = centres + t_hit[:, None] * dirs
    return {
        "ray_origin": centres, "ray_dir": dirs,
        "sample_t": np.where(hit[:, None], surface_t, uniform_t),
        "target_rgb": np.where(hit[:, None], sphere_colour(points), 0.0),
        "target_depth": t_hit, "target_mask": hit.astype(np.float64), "ray_weight": np.ones(n),
    }


def surface_radii(kernels, models, directions: np.ndarray) -> np.ndarray:
    """Radius of the first 0.5-occupancy crossing marching inwards from r = 0.29 m, per direction."""
    radii = np.arange(0.29, 0.02, -0.001)
    points = (directions[:, None, :] * radii[None, :, None]).reshape(-1, 3)
    occupancy, _ = kernels.query(*param_arrays(models), as_ndarray(points, ti.f32),
                                 as_ndarray(np.zeros(len(points), np.int32), ti.i32), True)
    solid = occupancy.to_numpy().reshape(len(directions), len(radii)) > 0.5
    first = np.argmax(solid, axis=1)
    return np.where(solid.any(axis=1), radii[first], np.nan)


def test_fit_sphere():
    rng = np.random.default_rng(0)
    kernels = build_kernels(SPEC, ti.f32)
    models = ObjectModels(SPEC, ti.f32, capacity=1)
    models.initialise([0], seed=0)
    transform = np.concatenate([np.eye(3) / (2 * HALF_BOX), np.full((3, 1), 0.5)], axis=1)
    models.set_transforms([0], transform[None])
    pool = make_rays(rng, 40 * RAYS)
    assert 0.25 < pool["target_mask"].mean() < 0.9
    slots = as_ndarray(np.zeros(1, np.int32), ti.i32)
    names = ("ray_origin", "ray_dir", "sample_t", "target_rgb", "target_depth", "target_mask", "ray_weight")
    device = {name: ti.ndarray(ti.f32, (1, RAYS) + pool[name].shape[1:]) for name in names}
    active = np.ones(1, np.int32)
    adam, config = AdamWConfig(), LossConfig()
    losses = []
    for _ in range(STEPS):
        pick = rng.choice(len(pool["ray_weight"]), RAYS, replace=False)
        for name in names:
            device[name].from_numpy(pool[name][pick][None].astype(np.float32))
        terms = kernels.train_step(*param_arrays(models), *gradient_arrays(models), slots,
                                   *(device[name] for name in names), config)
        adamw_step(models, active, adam)
        losses.append(terms.to_numpy()[0, 3])
    first, last = np.mean(losses[:5]), np.mean(losses[-10:])
    assert last < first / 10.0, (first, last)
    directions = rng.normal(size=(150, 3))
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    radii = surface_radii(kernels, models, directions)
    assert np.isfinite(radii).mean() > 0.95
    assert np.nanmean(np.abs(radii - RADIUS)) < 0.005, np.nanmean(np.abs(radii - RADIUS))
