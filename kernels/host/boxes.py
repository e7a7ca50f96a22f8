"""Object box growth rule (paper supplementary, "Bounding boxes"), float64.

The box of an object is an axis-aligned box in the object's frame (the world frame for objects
started from scratch, the registered rotated frame for library objects). Each frame in which the
object counts (mask >= 100 pixels), the bounds of the object's accepted points (see
`kernels.host.pointcloud` for which points are accepted) update two boxes:

- the points' bounds are first padded by half a voxel on every side, because each accepted point
  stands for a voxel cell (this also keeps flat objects from getting a zero-thickness box);
- if the object has a box and the padded bounds lie inside it, nothing changes;
- otherwise the *tight* box becomes the union of the previous tight box and the padded bounds, and
  the box becomes the tight box enlarged by `margin` (10 %) of its extent, half on each side, so
  that parts discovered over the next frames usually fit without another growth; the object is
  reported as grown.

The bounds are those of all accepted voxels of the object's cloud (not only this frame's).

The margin is taken on the tight box, not on the previous (already enlarged) box: a box that grows
n times stays within 10 % of its points instead of compounding to 1.05^n. It still never shrinks
(the tight box only grows). This host-side rule is shared by the Warp implementation (whose
kernels compute the bounds) and the reference, so there is one implementation of the rule.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

BOX_MARGIN = 0.10


@dataclass
class BoxUpdate:
    """Result of `grow_boxes` for K objects."""

    lower: np.ndarray
    """[K, 3] box minimum."""
    upper: np.ndarray
    """[K, 3] box maximum."""
    tight_lower: np.ndarray
    """[K, 3] minimum of the padded accepted points at the growths so far."""
    tight_upper: np.ndarray
    """[K, 3] maximum of the padded accepted points at the growths so far."""
    grew: np.ndarray
    """[K] bool: the box changed (a new box counts)."""


def grow_boxes(
    box_lower: np.ndarray,
    box_upper: np.ndarray,
    tight_lower: np.ndarray,
    tight_upper: np.ndarray,
    has_box: np.ndarray,
    points_lower: np.ndarray,
    points_upper: np.ndarray,
    has_points: np.ndarray,
    half_voxel: np.ndarray,
    margin: float = BOX_MARGIN,
) -> BoxUpdate:
    """Apply the growth rule to K objects at once.

    box_lower/upper, tight_lower/upper [K, 3]: current boxes (ignored where has_box [K] is False).
    points_lower/upper [K, 3]: bounds of the accepted points (ignored where has_points is False).
    half_voxel [K]: padding per side in metres.
    """
    padded_lower = points_lower - half_voxel[:, None]
    padded_upper = points_upper + half_voxel[:, None]
    inside = np.all(padded_lower >= box_lower, axis=1) & np.all(padded_upper <= box_upper, axis=1)
    grew = has_points & ~(has_box & inside)
    new_tight_lower = np.where(has_box[:, None], np.minimum(tight_lower, padded_lower), padded_lower)
    new_tight_upper = np.where(has_box[:, None], np.maximum(tight_upper, padded_upper), padded_upper)
    new_tight_lower = np.where(grew[:, None], new_tight_lower, tight_lower)
    new_tight_upper = np.where(grew[:, None], new_tight_upper, tight_upper)
    extent = new_tight_upper - new_tight_lower
    return BoxUpdate(
        np.where(grew[:, None], new_tight_lower - 0.5 * margin * extent, box_lower),
        np.where(grew[:, None], new_tight_upper + 0.5 * margin * extent, box_upper),
        new_tight_lower, new_tight_upper, grew,
    )
