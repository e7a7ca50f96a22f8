"""Object box growth rule (paper supplementary, "Bounding boxes"), float64.

The box of an object is an axis-aligned box in the object's frame (the world frame for objects
started from scratch, the registered rotated frame for library objects). Each frame in which the
object counts (mask >= 100 pixels), the box is compared with the bounds of the object's accepted
points (see `kernels.reference.pointcloud` for which points are accepted):

- the points' bounds are first padded by half a voxel on every side, because each accepted point
  stands for a voxel cell (this also keeps flat objects from getting a zero-thickness box);
- if the object has a box and the padded bounds lie inside it, nothing changes;
- otherwise the new box is the union of the old box (if any) and the padded bounds, enlarged by
  `margin` (10 %) of its extent, half on each side, so that parts discovered over the next frames
  usually fit without another growth; the object is reported as grown.

This host-side rule is shared by the Warp implementation (whose kernels compute the bounds) and
the reference, so there is one implementation of the rule.
"""
from __future__ import annotations

import numpy as np

BOX_MARGIN = 0.10


def grow_boxes(
    box_lower: np.ndarray,
    box_upper: np.ndarray,
    has_box: np.ndarray,
    points_lower: np.ndarray,
    points_upper: np.ndarray,
    has_points: np.ndarray,
    half_voxel: np.ndarray,
    margin: float = BOX_MARGIN,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Apply the growth rule to K objects at once.

    box_lower/upper [K, 3]: current boxes (ignored where has_box [K] is False).
    points_lower/upper [K, 3]: bounds of the accepted points (ignored where has_points is False).
    half_voxel [K]: padding per side in metres.
    Returns (new_lower, new_upper, grew [K] bool).
    """
    padded_lower = points_lower - half_voxel[:, None]
    padded_upper = points_upper + half_voxel[:, None]
    inside = np.all(padded_lower >= box_lower, axis=1) & np.all(padded_upper <= box_upper, axis=1)
    grew = has_points & ~(has_box & inside)
    union_lower = np.where(has_box[:, None], np.minimum(box_lower, padded_lower), padded_lower)
    union_upper = np.where(has_box[:, None], np.maximum(box_upper, padded_upper), padded_upper)
    extent = union_upper - union_lower
    new_lower = np.where(grew[:, None], union_lower - 0.5 * margin * extent, box_lower)
    new_upper = np.where(grew[:, None], union_upper + 0.5 * margin * extent, box_upper)
    return new_lower, new_upper, grew
