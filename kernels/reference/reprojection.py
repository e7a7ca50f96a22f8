"""Reprojection check of a registered point cloud against one RGB-D frame, float64 reference.

For each point (world frame), project it into the camera to its nearest pixel:

- *in mask*: the point is in front of the camera, lands inside the image, and at least one pixel
  of the (2 * window + 1)^2 neighbourhood of its pixel (clipped to the image) carries the expected
  label. Points behind the camera or outside the image fail. The window absorbs the half-pixel
  rounding at silhouettes, where a correct point may land just outside its mask.
- *not in front*: the point fails only if the camera saw through it: it lands inside the image and
  its depth z is smaller than `min(valid measured depth in the window) - tolerance`. Points with no
  valid depth in the window, behind the camera or outside the image carry no evidence against them
  and pass. A shift straight away from the camera therefore passes (hidden behind the surface);
  that is inherent to one view.

Returned per label: (fraction in mask, fraction not in front, number of points).
"""
from __future__ import annotations

import numpy as np

from kernels.common.camera import project_to_pixels
from kernels.common.inputs import as_depth, as_intrinsics, as_label_image, as_points, as_pose
from kernels.host.reprojection import DEPTH_TOLERANCE, MASK_WINDOW, ReprojectionResult, check_labels


def _nearest_depth(depth, u, v, inside, window):
    """Per point, the smallest valid (> 0) measured depth in the (2 * window + 1)^2 pixels around
    (u, v), clipped to the image; inf where there is none. Also the in-image mask of each offset."""
    height, width = depth.shape
    nearest = np.full(len(u), np.inf)
    offsets = []
    for dv in range(-window, window + 1):
        for du in range(-window, window + 1):
            uu, vv = u + du, v + dv
            ok = inside & (uu >= 0) & (uu < width) & (vv >= 0) & (vv < height)
            uu, vv = np.where(ok, uu, 0), np.where(ok, vv, 0)
            measured = depth[vv, uu].astype(np.float64)
            nearest = np.where(ok & (measured > 0), np.minimum(nearest, measured), nearest)
            offsets.append((ok, uu, vv))
    return nearest, offsets


def point_flags(points, point_labels, labels, depth, T_wc, intrinsics, tolerance, window):
    """Per point (in_mask [P] bool, not_in_front [P] bool)."""
    depth = as_depth(depth)
    labels = as_label_image(labels, depth.shape, "mask")
    points = as_points(points)
    point_labels = check_labels(point_labels, len(points))
    z, u, v, inside = project_to_pixels(points, as_intrinsics(intrinsics), as_pose(T_wc), depth.shape)
    nearest_depth, offsets = _nearest_depth(depth, u, v, inside, window)
    in_mask = np.zeros(len(points), bool)
    for ok, uu, vv in offsets:
        in_mask |= ok & (labels[vv, uu] == point_labels)
    in_front = inside & np.isfinite(nearest_depth) & (z < nearest_depth - tolerance)
    return in_mask, ~in_front


def seen_through_counts(points, views, intrinsics, tolerance, window) -> np.ndarray:
    """Per world point [P, 3], in how many views (depth [H, W] in metres, T_wc) the camera saw
    through it: the 'in front' rule of `point_flags` (inside the image, depth below the smallest
    valid measured depth in the window minus `tolerance`). int32 [P]."""
    points = as_points(points)
    camera = as_intrinsics(intrinsics)
    counts = np.zeros(len(points), np.int32)
    for depth, T_wc in views:
        depth = as_depth(depth)
        z, u, v, inside = project_to_pixels(points, camera, as_pose(T_wc), depth.shape)
        nearest_depth, _ = _nearest_depth(depth, u, v, inside, window)
        counts += (inside & np.isfinite(nearest_depth) & (z < nearest_depth - tolerance)).astype(np.int32)
    return counts


def reprojection_check(points, mask, depth, T_wc, intrinsics, tolerance: float = DEPTH_TOLERANCE,
                       window: int = MASK_WINDOW) -> ReprojectionResult:
    """Check world points [P, 3] against a bool mask [H, W] and depth [H, W] seen from T_wc."""
    points = as_points(points)
    in_mask, not_in_front = point_flags(points, np.ones(len(points), np.int32), np.asarray(mask, dtype=bool),
                                        depth, T_wc, intrinsics, tolerance, window)
    count = len(points)
    if count == 0:
        return ReprojectionResult(float("nan"), float("nan"), 0)
    return ReprojectionResult(float(in_mask.mean()), float(not_in_front.mean()), count)


def reprojection_check_labels(points, point_labels, instance, depth, T_wc, intrinsics,
                              tolerance: float = DEPTH_TOLERANCE,
                              window: int = MASK_WINDOW) -> dict[int, ReprojectionResult]:
    """Several objects at once: point i belongs to instance id point_labels[i]; masks from `instance`."""
    points = as_points(points)
    labels = check_labels(point_labels, len(points))
    in_mask, not_in_front = point_flags(points, labels, instance, depth, T_wc, intrinsics, tolerance, window)
    results = {}
    for label in np.unique(labels):
        chosen = labels == label
        results[int(label)] = ReprojectionResult(
            float(in_mask[chosen].mean()), float(not_in_front[chosen].mean()), int(chosen.sum())
        )
    return results
