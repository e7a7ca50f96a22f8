"""Optional sensor realism for depth and instance masks (all off by default; seeded per frame).

Depth: Gaussian noise with sigma = a + b z^2 (metres), missing depth (0) in a band along depth
discontinuities and where the surface is seen at a grazing angle. Masks: labels flip to a neighbour's
along instance boundaries, each visible object's mask is eroded or dilated by a random radius, and
spurious blobs of object labels appear. Class images follow the noisy instance masks.
"""
from __future__ import annotations

import dataclasses
import math

import numpy as np

from kernels.common.camera import image_rays
from kernels.common.inputs import as_intrinsics


@dataclasses.dataclass(frozen=True)
class NoiseConfig:
    depth_sigma_a: float = 0.0
    """Constant part of the depth noise standard deviation, metres."""
    depth_sigma_b: float = 0.0
    """Quadratic part of the depth noise standard deviation, 1/metre (sigma = a + b z^2)."""
    edge_dropout: float = 0.0
    """Probability that a pixel in the band along a depth discontinuity loses its depth."""
    edge_threshold: float = 0.04
    """Depth jump to a neighbour, as a fraction of the depth, that marks a discontinuity."""
    edge_width: int = 2
    """Width of the discontinuity band, pixels."""
    grazing_angle_deg: float = 90.0
    """Pixels whose surface normal is further than this from the viewing ray lose depth, degrees (90 = off)."""
    mask_boundary_flip: float = 0.0
    """Probability that a pixel on an instance boundary takes its neighbour's label."""
    mask_morph_px: int = 0
    """Each visible object's mask is eroded or dilated by a random radius in [-this, this], pixels per frame."""
    blob_rate: float = 0.0
    """Mean number of spurious mask blobs (random object labels) per frame."""
    blob_radius_px: tuple[int, int] = (3, 12)
    """Range of spurious blob radii, pixels."""

    @classmethod
    def realistic(cls) -> "NoiseConfig":
        """Values in the range of a structured-light RGB-D sensor with a learned instance segmenter."""
        return cls(depth_sigma_a=0.0012, depth_sigma_b=0.0019, edge_dropout=0.6, grazing_angle_deg=78.0,
                   mask_boundary_flip=0.3, mask_morph_px=2, blob_rate=0.5)

    @property
    def enabled(self) -> bool:
        return self.depth_enabled or self.mask_enabled

    @property
    def depth_enabled(self) -> bool:
        return (self.depth_sigma_a > 0 or self.depth_sigma_b > 0 or self.edge_dropout > 0
                or self.grazing_angle_deg < 90.0)

    @property
    def mask_enabled(self) -> bool:
        return self.mask_boundary_flip > 0 or self.mask_morph_px > 0 or self.blob_rate > 0

    def validate(self) -> None:
        for name in ("depth_sigma_a", "depth_sigma_b", "edge_threshold", "blob_rate"):
            if getattr(self, name) < 0:
                raise ValueError(f"noise.{name} must be >= 0, got {getattr(self, name)}")
        for name in ("edge_dropout", "mask_boundary_flip"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"noise.{name} must lie in [0, 1], got {getattr(self, name)}")
        if not 0.0 < self.grazing_angle_deg <= 90.0:
            raise ValueError(f"noise.grazing_angle_deg must lie in (0, 90], got {self.grazing_angle_deg}")
        if self.edge_width < 1 or self.mask_morph_px < 0:
            raise ValueError("noise.edge_width must be >= 1 and noise.mask_morph_px >= 0")
        lo, hi = self.blob_radius_px
        if not 1 <= lo <= hi:
            raise ValueError(f"noise.blob_radius_px must be 1 <= lo <= hi, got {self.blob_radius_px}")


def _shift(image: np.ndarray, dy: int, dx: int, fill) -> np.ndarray:
    out = np.full_like(image, fill)
    h, w = image.shape[:2]
    out[max(dy, 0):h + min(dy, 0), max(dx, 0):w + min(dx, 0)] = \
        image[max(-dy, 0):h + min(-dy, 0), max(-dx, 0):w + min(-dx, 0)]
    return out


def dilate(mask: np.ndarray, radius: int) -> np.ndarray:
    """Binary dilation by a (2r+1) square, separable."""
    out = mask.copy()
    for d in range(1, radius + 1):
        out |= _shift(mask, 0, d, False) | _shift(mask, 0, -d, False)
    rows = out.copy()
    for d in range(1, radius + 1):
        out |= _shift(rows, d, 0, False) | _shift(rows, -d, 0, False)
    return out


def erode(mask: np.ndarray, radius: int) -> np.ndarray:
    return ~dilate(~mask, radius)


def edge_band(depth: np.ndarray, threshold: float, width: int) -> np.ndarray:
    """Valid pixels within `width` px of a relative depth jump > threshold or of missing depth."""
    depth = depth.astype(np.float64)
    valid = depth > 0
    jump = np.zeros_like(valid)
    for dy, dx in ((0, 1), (0, -1), (1, 0), (-1, 0)):
        neighbour = _shift(depth, dy, dx, np.nan)  # beyond the image border: no neighbour, no edge
        with np.errstate(invalid="ignore"):
            jump |= valid & ((neighbour <= 0) | (np.abs(neighbour - depth) > threshold * depth))
    return dilate(jump, width - 1) & valid


def grazing(depth: np.ndarray, intrinsics, max_angle_deg: float) -> np.ndarray:
    """Valid pixels whose depth-derived normal is more than `max_angle_deg` from the viewing ray
    (`intrinsics`: anything `kernels.common.inputs.as_intrinsics` takes)."""
    rays = image_rays(as_intrinsics(intrinsics), *depth.shape)
    points = rays * depth[..., None]
    dx = _shift(points, 0, -1, 0.0) - _shift(points, 0, 1, 0.0)
    dy = _shift(points, -1, 0, 0.0) - _shift(points, 1, 0, 0.0)
    normal = np.cross(dx, dy)
    cosine = np.abs((normal * rays).sum(-1)) / (np.linalg.norm(normal, axis=-1) * np.linalg.norm(rays, axis=-1) + 1e-30)
    valid = depth > 0
    for dy_, dx_ in ((0, 1), (0, -1), (1, 0), (-1, 0)):
        valid &= _shift(depth, dy_, dx_, 0.0) > 0
    return valid & (cosine < math.cos(math.radians(max_angle_deg)))


def apply_depth_noise(depth: np.ndarray, intrinsics, config: NoiseConfig,
                      rng: np.random.Generator) -> np.ndarray:
    out = depth.astype(np.float64).copy()
    valid = out > 0
    if config.depth_sigma_a > 0 or config.depth_sigma_b > 0:
        sigma = config.depth_sigma_a + config.depth_sigma_b * out ** 2
        out = np.where(valid, out + sigma * rng.standard_normal(out.shape), 0.0)
        out[valid & (out <= 0)] = 0.0
    missing = np.zeros_like(valid)
    if config.edge_dropout > 0:
        missing |= edge_band(depth, config.edge_threshold, config.edge_width) & (rng.random(depth.shape) < config.edge_dropout)
    if config.grazing_angle_deg < 90.0:
        missing |= grazing(depth, intrinsics, config.grazing_angle_deg)
    out[missing] = 0.0
    return out.astype(np.float32)


def apply_mask_noise(instance: np.ndarray, config: NoiseConfig, rng: np.random.Generator,
                     instance_ids: np.ndarray) -> np.ndarray:
    """Noisy copy of an instance image; `instance_ids` are the labels spurious blobs may take."""
    out = instance.copy()
    if config.mask_boundary_flip > 0:
        directions = ((0, 1), (0, -1), (1, 0), (-1, 0))
        choice = rng.integers(0, 4, instance.shape)
        flip = rng.random(instance.shape) < config.mask_boundary_flip
        for index, (dy, dx) in enumerate(directions):
            neighbour = _shift(instance, dy, dx, 0)
            has_neighbour = _shift(np.ones(instance.shape, bool), dy, dx, False)  # not across the border
            take = flip & (choice == index) & has_neighbour & (neighbour != instance)
            out[take] = neighbour[take]
    if config.mask_morph_px > 0:
        for label in np.unique(out):
            if label == 0:
                continue
            radius = int(rng.integers(-config.mask_morph_px, config.mask_morph_px + 1))
            mask = out == label
            if radius < 0:
                out[mask & ~erode(mask, -radius)] = 0
            elif radius > 0:
                out[dilate(mask, radius) & (out == 0)] = label
    if config.blob_rate > 0 and len(instance_ids):
        h, w = instance.shape
        v, u = np.mgrid[0:h, 0:w]
        for _ in range(rng.poisson(config.blob_rate)):
            cy, cx = rng.uniform(0, h), rng.uniform(0, w)
            ry, rx = rng.uniform(*config.blob_radius_px, size=2)
            out[((v - cy) / ry) ** 2 + ((u - cx) / rx) ** 2 <= 1.0] = rng.choice(instance_ids)
    return out
