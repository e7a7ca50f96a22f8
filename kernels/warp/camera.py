"""Warp functions for the camera conventions of `kernels.common.camera` (float64)."""
from __future__ import annotations

import numpy as np
import warp as wp

from kernels.common.camera import MIN_PROJECTION_DEPTH

wp.set_module_options({"enable_backward": False})

MIN_Z = wp.constant(wp.float64(MIN_PROJECTION_DEPTH))


@wp.func
def backproject_pixel(u: int, v: int, z: wp.float64, intrinsics: wp.vec4d, rotation: wp.mat33d,
                      translation: wp.vec3d) -> wp.vec3d:
    """World point of pixel (u, v) at planar depth z; intrinsics = (fx, fy, cx, cy)."""
    camera = wp.vec3d(
        (wp.float64(u) - intrinsics[2]) / intrinsics[0] * z,
        (wp.float64(v) - intrinsics[3]) / intrinsics[1] * z,
        z,
    )
    return rotation * camera + translation


@wp.func
def world_to_camera(point: wp.vec3d, rotation: wp.mat33d, translation: wp.vec3d) -> wp.vec3d:
    """Camera coordinates of a world point for the camera-to-world pose (rotation, translation)."""
    return wp.transpose(rotation) * (point - translation)


@wp.func
def nearest_pixel(camera: wp.vec3d, intrinsics: wp.vec4d, width: int, height: int) -> wp.vec2i:
    """Nearest pixel (u, v) of a camera-frame point, or (-1, -1) if behind the camera or outside."""
    if camera[2] <= MIN_Z:
        return wp.vec2i(-1, -1)
    u = wp.floor(intrinsics[0] * camera[0] / camera[2] + intrinsics[2] + wp.float64(0.5))
    v = wp.floor(intrinsics[1] * camera[1] / camera[2] + intrinsics[3] + wp.float64(0.5))
    # Compare as floats before converting: a point near the camera plane projects far outside int range.
    if u < wp.float64(0.0) or u >= wp.float64(width) or v < wp.float64(0.0) or v >= wp.float64(height):
        return wp.vec2i(-1, -1)
    return wp.vec2i(int(u), int(v))


def pose_arguments(T_wc: np.ndarray) -> tuple[wp.mat33d, wp.vec3d]:
    """Kernel arguments (rotation, translation) of a validated float64 4x4 pose."""
    return wp.mat33d(*T_wc[:3, :3].reshape(-1).tolist()), wp.vec3d(*T_wc[:3, 3].tolist())


def intrinsics_argument(intrinsics) -> wp.vec4d:
    return wp.vec4d(intrinsics.fx, intrinsics.fy, intrinsics.cx, intrinsics.cy)
