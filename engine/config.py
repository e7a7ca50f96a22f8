"""Config dataclasses of the mapper, one per component; defaults are the paper's settings.

`MapperConfig` is the resolved config written next to every run as `config.json` and the only
input later tools need. `load_config(path_or_dict)` merges a partial JSON over the defaults and
rejects unknown keys by name, so a typo never silently falls back to a default.
"""
from __future__ import annotations

import dataclasses
import json
import os
import typing
from pathlib import Path
from typing import Any

from kernels.spec import ModelSpec


@dataclasses.dataclass
class ModelConfig:
    """Sizes of each object's model (compile-time constants of the kernels)."""

    grid_levels: int = 3
    """L: grid levels; the embedding has L scalars."""
    grid_base_resolution: int = 16
    """N0: vertices per side of the coarsest level."""
    grid_scale: float = 1.5
    """gamma: growth of the vertices per side between levels (16, 24, 36)."""
    geometry_hidden: tuple[int, ...] = (64,)
    """Hidden widths of the occupancy MLP."""
    color_hidden: tuple[int, ...] = (64, 64)
    """Hidden widths of the colour MLP."""

    def spec(self, samples_per_ray: int) -> ModelSpec:
        return ModelSpec(grid_levels=self.grid_levels, grid_base_resolution=self.grid_base_resolution,
                         grid_scale=self.grid_scale, geometry_hidden=tuple(self.geometry_hidden),
                         color_hidden=tuple(self.color_hidden), samples_per_ray=samples_per_ray)


@dataclasses.dataclass
class SamplingConfig:
    """Which pixels and depths supervise each object at each step."""

    rays_per_object: int = 9600
    """Rays per object per optimisation step."""
    keyframes_per_step: int = 6
    """Keyframes (incl. the latest frame) the rays of one object are drawn from at one step."""
    samples_per_ray: int = 14
    """Samples per ray: samples_per_ray - 1 near the surface, 1 in front of it."""
    surface_band_m: float = 0.05
    """3 sigma of the Gaussian around the measured depth, metres (0.10 for noisy real data)."""
    box_enlarge_frac: float = 0.1
    """The object's 2D box in a keyframe is enlarged by this fraction of its size on each side,
    so non-mask pixels around the object supervise the mask term."""
    box_enlarge_px: int = 4
    """Pixels added on each side of the 2D box on top of `box_enlarge_frac`."""
    near_limit_m: float = 0.01
    """No sample closer to the camera than this, metres."""


@dataclasses.dataclass
class KeyframeConfig:
    """vMAP keyframe policy."""

    object_interval: int = 25
    """Every n-th frame in which an object is visible becomes one of its keyframes."""
    background_interval: int = 50
    """Keyframe interval of the background model."""
    buffer_size: int = 20
    """Keyframes kept per object; when full, a random one other than the first is replaced."""
    recent_frames: int = 2
    """Latest frames always available to an object's sampler, besides its keyframes."""


@dataclasses.dataclass
class LossConfig:
    """Weights of the per-ray losses (supplementary, volume rendering details)."""

    color_weight: float = 5.0
    """lambda_col."""
    mask_weight: float = 10.0
    """lambda_mask."""
    depth_variance_eps_m2: float = 1e-4
    """Added to the rendered depth variance before the square root of the depth loss, m^2."""


@dataclasses.dataclass
class OptimConfig:
    """AdamW settings and the number of steps per frame."""

    steps_per_frame: int = 3
    """Optimisation steps of all objects together per input frame."""
    grid_lr: float = 5e-3
    """Learning rate of the feature grids."""
    mlp_lr: float = 3.5e-4
    """Learning rate of the MLPs."""
    weight_decay: float = 0.1
    """Decoupled weight decay of both groups."""
    beta1: float = 0.9
    """Adam first-moment decay."""
    beta2: float = 0.999
    """Adam second-moment decay."""
    eps: float = 1e-8
    """Adam epsilon."""


@dataclasses.dataclass
class ObjectConfig:
    """Object lifecycle and bounding boxes (supplementary, "Bounding boxes")."""

    min_mask_pixels: int = 100
    """A frame counts for an object only if its mask has at least this many pixels."""
    box_margin_frac: float = 0.1
    """A grown box covers the new points plus this fraction of its extent."""
    voxel_size_m: float = 0.01
    """Voxel size of each object's low-resolution point cloud, metres."""
    reinitialise_on_growth: bool = False
    """Ablation: re-initialise grids when a box grows instead of resampling them."""
    pause_converged: bool = False
    """Stop optimising objects that are out of view and whose loss has converged."""
    pause_patience_frames: int = 20
    """Frames out of view with a stable loss before an object is paused."""


@dataclasses.dataclass
class BackgroundConfig:
    """The model of instance 0 (walls, floor, everything not an object)."""

    enabled: bool = True
    """Reconstruct the background at all."""
    grid_base_resolution: int = 32
    """Coarsest grid level of the (room-sized) background grid."""
    grid_levels: int = 4
    """Levels of the background grid."""
    rays: int = 9600
    """Rays per step of the background model."""


@dataclasses.dataclass
class PreprocessConfig:
    """Depth and mask clean-up for noisy data (supplementary, ScanNet); off for synthetic data."""

    depth_sigma_filter: bool = False
    """Drop object depths outside mean +- alpha * std of the object's depths in the frame."""
    depth_sigma_alpha: float = 1.5
    """alpha of the filter above."""
    depth_histogram_filter: bool = False
    """Keep only depth histogram bins holding at least `histogram_min_frac` of an object's points."""
    histogram_bins: int = 15
    """Bins of the depth histogram over [0, histogram_max_depth_m]."""
    histogram_max_depth_m: float = 6.0
    """Upper end of the depth histogram, metres."""
    histogram_min_frac: float = 0.05
    """Minimum fraction of an object's points for a bin to be kept."""
    mask_erosion_px: int = 0
    """Erode every object mask by this many pixels (0 = off)."""


@dataclasses.dataclass
class MeshingConfig:
    """Mesh extraction."""

    voxel_size_m: float = 0.005
    """Lattice spacing of marching cubes, metres."""
    every_n_frames: int = 0
    """Also extract meshes every n frames during the run (0 = only at the end)."""
    max_lattice_side: int = 256
    """Cap on lattice vertices per side per object (coarser spacing for big objects)."""
    background_voxel_size_m: float = 0.02
    """Lattice spacing of the background (room-sized) mesh, metres."""
    background_max_lattice_side: int = 128
    """Cap on background lattice vertices per side (128^3 = 2 M occupancy queries)."""


@dataclasses.dataclass
class CheckpointConfig:
    """Periodic state snapshots, so a killed run can resume."""

    every_n_frames: int = 50
    """Write a checkpoint every n frames (0 = never)."""


@dataclasses.dataclass
class MapperConfig:
    """Everything a run needs besides its input; saved as the run's config.json."""

    model: ModelConfig = dataclasses.field(default_factory=ModelConfig)
    sampling: SamplingConfig = dataclasses.field(default_factory=SamplingConfig)
    keyframes: KeyframeConfig = dataclasses.field(default_factory=KeyframeConfig)
    loss: LossConfig = dataclasses.field(default_factory=LossConfig)
    optim: OptimConfig = dataclasses.field(default_factory=OptimConfig)
    objects: ObjectConfig = dataclasses.field(default_factory=ObjectConfig)
    background: BackgroundConfig = dataclasses.field(default_factory=BackgroundConfig)
    preprocess: PreprocessConfig = dataclasses.field(default_factory=PreprocessConfig)
    meshing: MeshingConfig = dataclasses.field(default_factory=MeshingConfig)
    checkpoint: CheckpointConfig = dataclasses.field(default_factory=CheckpointConfig)
    seed: int = 0
    """Seed of every random draw of the run."""
    backend: str = "cpu"
    """'cpu' (Taichi x64, Warp cpu) or 'gpu' (Taichi CUDA, Warp cuda:0)."""
    dtype: str = "f32"
    """Float type of the model kernels: 'f32' (production) or 'f64' (tests)."""


PRESETS: dict[str, dict[str, Any]] = {
    # Reduced settings for the 2-core CPU demo. Fewer rays and steps per frame, so the learning
    # rates are raised (x4 grids, x6 MLPs) to converge in the frames a short demo has; every other
    # value stays the paper's.
    "fast": {
        "sampling": {"rays_per_object": 1024, "keyframes_per_step": 4},
        "keyframes": {"object_interval": 10, "background_interval": 20},
        "optim": {"steps_per_frame": 2, "grid_lr": 0.02, "mlp_lr": 0.002},
        "background": {"rays": 1024, "grid_base_resolution": 16, "grid_levels": 3},
        "meshing": {"voxel_size_m": 0.01},
    },
    "paper": {},
}


class ConfigError(ValueError):
    """A config file or dict names an unknown field or holds a value of the wrong type."""


def to_dict(config) -> dict[str, Any]:
    return dataclasses.asdict(config)


def _merge(cls, base, overrides: dict[str, Any], where: str):
    if not isinstance(overrides, dict):
        raise ConfigError(f"{where}: expected an object, got {type(overrides).__name__}")
    hints = typing.get_type_hints(cls)
    fields = {field.name for field in dataclasses.fields(cls)}
    values = {}
    for key, value in overrides.items():
        if key not in fields:
            raise ConfigError(f"{where}.{key}: unknown field (valid: {', '.join(sorted(fields))})")
        current = getattr(base, key)
        if dataclasses.is_dataclass(current):
            values[key] = _merge(type(current), current, value, f"{where}.{key}")
        else:
            values[key] = _coerce(hints[key], value, f"{where}.{key}")
    return dataclasses.replace(base, **values)


def _coerce(hint, value, where: str):
    origin = typing.get_origin(hint)
    if origin is tuple:
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{where}: expected a list, got {value!r}")
        return tuple(int(v) for v in value)
    if hint is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{where}: expected true/false, got {value!r}")
        return value
    if hint in (int, float):
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{where}: expected a number, got {value!r}")
        if hint is int and float(value) != int(value):
            raise ConfigError(f"{where}: expected an integer, got {value!r}")
        return hint(value)
    if hint is str and not isinstance(value, str):
        raise ConfigError(f"{where}: expected a string, got {value!r}")
    return value


def load_config(source: str | os.PathLike | dict | None = None, preset: str | None = None,
                **overrides) -> MapperConfig:
    """Defaults, then a named preset, then a JSON file or dict, then keyword overrides."""
    config = MapperConfig()
    if preset is not None:
        if preset not in PRESETS:
            raise ConfigError(f"unknown preset {preset!r} (valid: {', '.join(PRESETS)})")
        config = _merge(MapperConfig, config, PRESETS[preset], f"preset {preset}")
    if source is not None:
        where = "config"
        if not isinstance(source, dict):
            where = str(source)
            try:
                source = json.loads(Path(source).read_text())
            except FileNotFoundError as error:
                raise ConfigError(f"{where}: file not found") from error
            except json.JSONDecodeError as error:
                raise ConfigError(f"{where}: not valid JSON ({error})") from error
            source = source.get("mapper", source)
        config = _merge(MapperConfig, config, source, where)
    if overrides:
        config = _merge(MapperConfig, config, overrides, "overrides")
    validate(config)
    return config


def validate(config: MapperConfig) -> None:
    if config.backend not in ("cpu", "gpu"):
        raise ConfigError(f"backend: must be 'cpu' or 'gpu', got {config.backend!r}")
    if config.dtype not in ("f32", "f64"):
        raise ConfigError(f"dtype: must be 'f32' or 'f64', got {config.dtype!r}")
    positive = {
        "sampling.rays_per_object": config.sampling.rays_per_object,
        "sampling.keyframes_per_step": config.sampling.keyframes_per_step,
        "sampling.samples_per_ray": config.sampling.samples_per_ray - 1,
        "sampling.surface_band_m": config.sampling.surface_band_m,
        "keyframes.object_interval": config.keyframes.object_interval,
        "keyframes.background_interval": config.keyframes.background_interval,
        "keyframes.buffer_size": config.keyframes.buffer_size,
        "optim.steps_per_frame": config.optim.steps_per_frame,
        "objects.min_mask_pixels": config.objects.min_mask_pixels,
        "objects.voxel_size_m": config.objects.voxel_size_m,
        "meshing.voxel_size_m": config.meshing.voxel_size_m,
    }
    for name, value in positive.items():
        if value <= 0:
            raise ConfigError(f"{name}: must be positive, got {value}")
