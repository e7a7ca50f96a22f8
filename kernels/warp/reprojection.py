"""Reprojection check (registration validation) in Warp; rule specified in `kernels.reference.reprojection`."""
from __future__ import annotations

import numpy as np
import warp as wp

from kernels.common.inputs import as_depth, as_intrinsics, as_label_image, as_points, as_pose
from kernels.host.reprojection import DEPTH_TOLERANCE, MASK_WINDOW, ReprojectionResult, check_labels
from kernels.warp.camera import intrinsics_argument, nearest_pixel, pose_arguments, world_to_camera

wp.set_module_options({"enable_backward": False})

__all__ = ["reprojection_check", "reprojection_check_labels", "seen_through_counts", "ReprojectionResult"]


@wp.func
def nearest_depth_in_window(depth: wp.array2d(dtype=wp.float32), pixel: wp.vec2i, window: int) -> wp.float64:
    """Smallest valid (> 0) measured depth in the (2 window + 1)^2 pixels around `pixel`, clipped
    to the image; 1e30 where there is none."""
    height = depth.shape[0]
    width = depth.shape[1]
    nearest = wp.float64(1.0e30)
    for dv in range(-window, window + 1):
        for du in range(-window, window + 1):
            uu = pixel[0] + du
            vv = pixel[1] + dv
            if uu >= 0 and uu < width and vv >= 0 and vv < height:
                measured = wp.float64(depth[vv, uu])
                if measured > wp.float64(0.0) and measured < nearest:
                    nearest = measured
    return nearest


@wp.func
def seen_through(camera: wp.vec3d, nearest: wp.float64, tolerance: wp.float64) -> bool:
    """The camera saw past the point: a valid depth lies beyond it by more than the tolerance."""
    return nearest < wp.float64(1.0e30) and camera[2] < nearest - tolerance


@wp.kernel
def count_agreement(
    points: wp.array(dtype=wp.vec3d),
    point_group: wp.array(dtype=wp.int32),
    point_labels: wp.array(dtype=wp.int32),
    labels: wp.array2d(dtype=wp.int32),
    depth: wp.array2d(dtype=wp.float32),
    intrinsics: wp.vec4d,
    rotation: wp.mat33d,
    translation: wp.vec3d,
    tolerance: wp.float64,
    window: int,
    counts: wp.array2d(dtype=wp.int32),
):
    """counts[group] += (points, in mask, not in front)."""
    i = wp.tid()
    group = point_group[i]
    wp.atomic_add(counts, group, 0, 1)
    camera = world_to_camera(points[i], rotation, translation)
    height = depth.shape[0]
    width = depth.shape[1]
    pixel = nearest_pixel(camera, intrinsics, width, height)
    if pixel[0] < 0:
        wp.atomic_add(counts, group, 2, 1)
        return
    label = point_labels[i]
    hit = int(0)
    for dv in range(-window, window + 1):
        for du in range(-window, window + 1):
            uu = pixel[0] + du
            vv = pixel[1] + dv
            if uu >= 0 and uu < width and vv >= 0 and vv < height:
                if labels[vv, uu] == label:
                    hit = 1
    if hit != 0:
        wp.atomic_add(counts, group, 1, 1)
    if not seen_through(camera, nearest_depth_in_window(depth, pixel, window), tolerance):
        wp.atomic_add(counts, group, 2, 1)


@wp.kernel
def count_seen_through(
    points: wp.array(dtype=wp.vec3d),
    depth: wp.array2d(dtype=wp.float32),
    intrinsics: wp.vec4d,
    rotation: wp.mat33d,
    translation: wp.vec3d,
    tolerance: wp.float64,
    window: int,
    counts: wp.array(dtype=wp.int32),
):
    """counts[i] += 1 where this view saw through point i (one thread per point, no atomics)."""
    i = wp.tid()
    camera = world_to_camera(points[i], rotation, translation)
    pixel = nearest_pixel(camera, intrinsics, depth.shape[1], depth.shape[0])
    if pixel[0] >= 0:
        if seen_through(camera, nearest_depth_in_window(depth, pixel, window), tolerance):
            counts[i] = counts[i] + 1


def _check(points, point_labels, labels, depth, T_wc, intrinsics, tolerance, window, device):
    if window < 0:
        raise ValueError(f"window must be >= 0 pixels, got {window}")
    depth = as_depth(depth)
    labels = as_label_image(labels, depth.shape, "mask")
    points = as_points(points)
    point_labels = check_labels(point_labels, len(points))
    camera = as_intrinsics(intrinsics)
    rotation, translation = pose_arguments(as_pose(T_wc))
    unique, group = np.unique(point_labels, return_inverse=True)
    counts = wp.zeros((max(len(unique), 1), 3), dtype=wp.int32, device=device)
    if len(points):
        wp.launch(
            count_agreement, dim=len(points), device=device,
            inputs=[wp.array(points, dtype=wp.vec3d, device=device),
                    wp.array(group.reshape(-1).astype(np.int32), dtype=wp.int32, device=device),
                    wp.array(point_labels, dtype=wp.int32, device=device),
                    wp.array(labels, dtype=wp.int32, device=device),
                    wp.array(depth, dtype=wp.float32, device=device),
                    intrinsics_argument(camera), rotation, translation, float(tolerance), int(window), counts],
        )
    totals = counts.numpy()
    return {int(label): ReprojectionResult(totals[g, 1] / totals[g, 0], totals[g, 2] / totals[g, 0], int(totals[g, 0]))
            for g, label in enumerate(unique)}


def reprojection_check(points, mask, depth, T_wc, intrinsics, tolerance: float = DEPTH_TOLERANCE,
                       window: int = MASK_WINDOW, device: str = "cpu") -> ReprojectionResult:
    """World points [P, 3] against a bool mask [H, W] and depth [H, W] (metres) seen from T_wc.

    tolerance: metres a point may lie in front of the measured depth; window: mask tolerance in pixels.
    """
    points = as_points(points)
    results = _check(points, np.ones(len(points), np.int32), np.asarray(mask, dtype=bool), depth, T_wc,
                     intrinsics, tolerance, window, device)
    return results.get(1, ReprojectionResult(float("nan"), float("nan"), 0))


def reprojection_check_labels(points, point_labels, instance, depth, T_wc, intrinsics,
                              tolerance: float = DEPTH_TOLERANCE, window: int = MASK_WINDOW,
                              device: str = "cpu") -> dict[int, ReprojectionResult]:
    """Several objects in one launch: point i is checked against the mask instance == point_labels[i]."""
    return _check(points, point_labels, instance, depth, T_wc, intrinsics, tolerance, window, device)


def seen_through_counts(points, views, intrinsics, tolerance: float = DEPTH_TOLERANCE, window: int = MASK_WINDOW,
                        device: str = "cpu") -> np.ndarray:
    """Per world point [P, 3], in how many of `views` ((depth [H, W] metres, T_wc) pairs) the
    camera saw through it (int32 [P]): free-space evidence against a surface there. The rule is
    `kernels.reference.reprojection.seen_through_counts`'; one launch per view."""
    if window < 0:
        raise ValueError(f"window must be >= 0 pixels, got {window}")
    points = as_points(points)
    camera = intrinsics_argument(as_intrinsics(intrinsics))
    counts = wp.zeros(len(points), dtype=wp.int32, device=device)
    if len(points) == 0:
        return counts.numpy()
    device_points = wp.array(points, dtype=wp.vec3d, device=device)
    for view, (depth, T_wc) in enumerate(views):
        try:
            depth = as_depth(depth)
            rotation, translation = pose_arguments(as_pose(T_wc))
        except ValueError as error:
            raise ValueError(f"view {view}: {error}") from None
        wp.launch(count_seen_through, dim=len(points), device=device,
                  inputs=[device_points, wp.array(depth, dtype=wp.float32, device=device), camera, rotation,
                          translation, float(tolerance), int(window), counts])
    return counts.numpy()
