"""The surface an object rests on, and its mesh cut there (beyond the paper).

An object standing on a table (or a floor, or a book) shows no camera its underside: its model
holds whatever occupancy training left there, often reaching below the table top into space that
the table's own depth hides, and the mesh either stops open at the clip region's floor or closes
in a cap centimetres under the table. Where the object rests is measured, though: the support's
pixels around the object's foot, in the same keyframes.

`support_height` finds it. Its evidence is the depth points of other labels (other objects and the
background) that touch the object: within `contact_m` of one of the object's own points, in a
height band around the object's lowest points (`band_m`). A horizontal support puts those points
at one height, to the depth noise; side contacts (a neighbour the object leans on) spread over
heights, and an occluder whose edge lies next to the object's in the image but at another depth
has no point within `contact_m` of it. The support is the median of the densest window of heights
(2 `peak_half_width_m` wide) if that window holds at least `min_points` points and `min_peak_frac`
of the touching points.

`cut_below` then intersects the object's occupancy with the half-space above the support:
occupancy' = min(occupancy, 0.5 + (h - h_support) * slope), h the height along `up`. Below the
plane every lattice node is empty, so marching cubes closes the surface there; the 0.5 crossing of
the half-space term lies on the plane, and with `slope` at SLOPE_PER_SPACING per lattice spacing it
governs both ends of the lattice edges that cross the plane wherever the model is solid (occupancy
above 0.95), so the cap lies on the measured support; where the model's occupancy falls towards its
side walls the term rounds the cap's rim, inwards by less than a lattice spacing.
"""
import dataclasses

import numpy as np
from scipy.spatial import cKDTree

from kernels.common.camera import Intrinsics, backproject_with_pixels
from kernels.host.marching_cubes import OCCUPANCY_LEVEL

SLOPE_PER_SPACING = 0.45
"""Rise of the half-space term per lattice spacing above the support: it must stay under a solid
model's occupancy at the first node above the plane (0.5 + 0.45 = 0.95) for the cap to lie on the
plane, and the steeper it is, the less it rounds the model's edge at the cap."""


@dataclasses.dataclass
class SupportEvidence:
    """Keyframes of one object from which the surface it rests on is measured."""

    views: list
    """(depth [H, W] metres, instance ids [H, W], T_wc 4x4) of the object's keyframes."""
    intrinsics: Intrinsics
    """Camera intrinsics of the views."""
    instance_id: int
    """The object's label in the instance images."""
    up: np.ndarray
    """World up, unit [3] (supports are horizontal: their normal is `up`)."""
    band_m: float
    """The support must lie within this height of the object's lowest own points, metres."""
    contact_m: float
    """A point of another label counts as touching the object within this distance of one of the
    object's own points, metres."""
    min_points: int
    """Fewest touching points in the height peak for a support."""
    min_peak_frac: float
    """Smallest share of the touching points (in the band) that the peak must hold."""
    lowest_rank: int = 20
    """The object's lowest own height is that of its this-many-th lowest own point (a thin leg
    shows few pixels, so a quantile would miss the foot; a stray pixel or two must not set it)."""
    peak_half_width_m: float = 0.005
    """Half the height window that must hold the support's points, metres (depth noise)."""


def _points(evidence: SupportEvidence, footprint_lower: np.ndarray, footprint_upper: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(own points [N, 3], other labels' points [M, 3]) of every view whose position lies inside the
    world-axis box [footprint_lower, footprint_upper], world frame."""
    own, other = [], []
    for depth, instance, T_wc in evidence.views:
        points, pixels = backproject_with_pixels(depth, evidence.intrinsics, T_wc)
        inside = np.all((points >= footprint_lower) & (points <= footprint_upper), axis=1)
        is_own = instance.reshape(-1)[pixels] == evidence.instance_id
        own.append(points[inside & is_own])
        other.append(points[inside & ~is_own])
    return np.concatenate(own) if own else np.zeros((0, 3)), np.concatenate(other) if other else np.zeros((0, 3))


def support_height(evidence: SupportEvidence, lower_world: np.ndarray, upper_world: np.ndarray) -> float | None:
    """Height along `evidence.up` of the horizontal surface the object in the world-axis box
    [lower_world, upper_world] rests on, metres; None when the keyframes show no such surface
    (too few touching points, or no sharp peak among their heights)."""
    margin = evidence.contact_m + evidence.band_m
    own, other = _points(evidence, np.asarray(lower_world) - margin, np.asarray(upper_world) + margin)
    if len(own) == 0 or len(other) < evidence.min_points:
        return None
    up = np.asarray(evidence.up, np.float64)
    own_height = own @ up
    lowest = float(np.partition(own_height, min(evidence.lowest_rank, len(own_height)) - 1)[
        min(evidence.lowest_rank, len(own_height)) - 1])
    near_foot = own[own_height <= lowest + evidence.band_m]
    other_height = other @ up
    in_band = np.abs(other_height - lowest) <= evidence.band_m
    candidates = other[in_band]
    if len(candidates) < evidence.min_points:
        return None
    distance, _ = cKDTree(near_foot).query(candidates, distance_upper_bound=evidence.contact_m)
    touching = candidates[np.isfinite(distance)] @ up
    if len(touching) < evidence.min_points:
        return None
    # the densest window of heights: the support's points, spread by depth noise
    heights = np.sort(touching)
    ends = np.searchsorted(heights, heights + 2.0 * evidence.peak_half_width_m, side="right")
    start = int(np.argmax(ends - np.arange(len(heights))))
    in_peak = heights[start:ends[start]]
    if len(in_peak) < evidence.min_points or len(in_peak) < evidence.min_peak_frac * len(heights):
        return None
    return float(np.median(in_peak))


def cut_below(occupancy: np.ndarray, heights: np.ndarray, support_m: float, spacing_m: float) -> np.ndarray:
    """`occupancy` at lattice nodes of heights `heights` (same shape, metres along up) intersected
    with the half-space above `support_m`: empty below it, the 0.5 crossing on it (module docstring)."""
    slope = SLOPE_PER_SPACING / spacing_m
    half_space = OCCUPANCY_LEVEL + (heights - support_m) * slope
    return np.minimum(occupancy, half_space.astype(occupancy.dtype))
