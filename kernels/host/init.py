"""Seeded initial values of object models: the one implementation, used by `kernels.taichi.params`.

Initialisation runs on the host in numpy by design (it is rare and must give the same numbers on
every backend), so this module is both the production code and the specification.

* Grids: every vertex ~ U(-1e-4, 1e-4), tiny-cuda-nn's grid-encoding initialisation. A
  frequency-encoded model's "grids" are its encoding frame, u = 2 x_cube - 1 (no draw).
* MLP layers: torch.nn.Linear's default (Kaiming-uniform with a = sqrt(5)): W ~ U(-1/sqrt(fan_in),
  1/sqrt(fan_in)) and b ~ U(-1/sqrt(fan_in), 1/sqrt(fan_in)).

Every object slot draws from its own generator `np.random.default_rng([seed, slot, stream])`, so
an object's values depend only on (seed, slot) and never on which other slots are initialised.
Draw order follows the flat layout of `kernels.spec`: shape grid, colour grid, then each layer of
the geometry MLP (W row-major, then b), then each layer of the colour MLP. Values are float64;
containers round them to their own dtype. The fresh values that box growth gives grid vertices
outside the old box are a counter-based hash of (seed, slot, grid, vertex) instead, drawn by the
resampling kernel on the device (`kernels.taichi.resample`; its reference is
`kernels.reference.init.fresh_grid_values`); `fresh_seed` and `FRESH_SCALE` fix its key and scale.
"""
from __future__ import annotations

import numpy as np

from kernels.spec import ModelSpec, mlp_layer_offsets

GRID_INIT_BOUND = 1e-4
"""Half-width of the uniform distribution of fresh grid features (tiny-cuda-nn's default)."""

PARAMETER_GROUPS = ("grid_shape", "grid_color", "mlp_geometry", "mlp_color")
"""Parameter groups of one object model, in the order they are drawn and stored."""

_STREAM_INITIALISE = 0


def _generator(seed: int, slot: int, stream: int) -> np.random.Generator:
    if int(seed) < 0 or int(slot) < 0:
        raise ValueError(f"seed and slot must be non-negative integers, got seed={seed}, slot={slot}")
    return np.random.default_rng([int(seed), int(slot), stream])


def identity_frame() -> np.ndarray:
    """The encoding frame of a new frequency model, flat [12]: u = 2 x - 1, the cube onto [-1, 1]^3."""
    return np.concatenate([2.0 * np.eye(3), -np.ones((3, 1))], axis=1).ravel()


def kaiming_uniform_mlp(rng: np.random.Generator, widths: tuple[int, ...]) -> np.ndarray:
    """Flat MLP vector (layout of `kernels.spec.mlp_layer_offsets`) with torch.nn.Linear's init."""
    layers = mlp_layer_offsets(widths)
    flat = np.empty(layers[-1][1] + layers[-1][3], dtype=np.float64)
    for weight_offset, bias_offset, fan_in, fan_out in layers:
        bound = 1.0 / np.sqrt(fan_in)
        flat[weight_offset:bias_offset] = rng.uniform(-bound, bound, fan_in * fan_out)
        flat[bias_offset:bias_offset + fan_out] = rng.uniform(-bound, bound, fan_out)
    return flat


def initial_parameters(spec: ModelSpec, seed: int, slot: int) -> dict[str, np.ndarray]:
    """Float64 initial parameters of object `slot`: one flat vector per group of PARAMETER_GROUPS."""
    rng = _generator(seed, slot, _STREAM_INITIALISE)
    if spec.encoding == "frequency":
        grid_shape, grid_color = identity_frame(), identity_frame()
    else:
        grid_shape = rng.uniform(-GRID_INIT_BOUND, GRID_INIT_BOUND, spec.grid_size)
        grid_color = rng.uniform(-GRID_INIT_BOUND, GRID_INIT_BOUND, spec.grid_size)
    return {
        "grid_shape": grid_shape,
        "grid_color": grid_color,
        "mlp_geometry": kaiming_uniform_mlp(rng, spec.geometry_widths),
        "mlp_color": kaiming_uniform_mlp(rng, spec.color_widths),
    }


def fresh_seed(seed: int) -> int:
    """The 32-bit key of a resampling seed (a non-negative int; seeds below 2^32 map to themselves)."""
    seed = int(seed)
    if seed < 0:
        raise ValueError(f"seed must be a non-negative integer, got {seed}")
    return (seed ^ (seed >> 32)) & 0xFFFFFFFF


FRESH_SCALE = GRID_INIT_BOUND / 2.0**23
"""A fresh value is (h >> 8) - 2^23 times this: 2^24 equally spaced values in [-1e-4, 1e-4)."""


def mlp_layers(flat: np.ndarray, widths: tuple[int, ...]) -> list[tuple[np.ndarray, np.ndarray]]:
    """Unpack a flat MLP vector into [(W [out, in], b [out]), ...] views, one per layer."""
    flat = np.asarray(flat)
    layers = mlp_layer_offsets(widths)
    expected = layers[-1][1] + layers[-1][3]
    if flat.shape != (expected,):
        raise ValueError(f"flat MLP vector for widths {widths} must have shape ({expected},), got {flat.shape}")
    return [(flat[w:b].reshape(fan_out, fan_in), flat[b:b + fan_out]) for w, b, fan_in, fan_out in layers]
