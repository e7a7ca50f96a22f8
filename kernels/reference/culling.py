"""Visibility culling of GT mesh vertices for evaluation (ESLAM-style), float64 reference.

A vertex is *seen* if in at least one used frame (every `stride`-th, starting at frame 0) it lies
in front of the camera, projects to a pixel inside the image (nearest pixel centre), that pixel
has valid depth d > 0, and the vertex depth z <= d + tau. Missing depth (0) means not seen from
that frame, as in ESLAM: nothing was measured there. tau = 2 cm for objects, 3 cm for scenes.
"""
from __future__ import annotations

import numpy as np

from kernels.common.camera import project_to_pixels
from kernels.common.inputs import as_depth, as_intrinsics, as_points, as_pose
from kernels.host.culling import OBJECT_TAU, check_stride


def frame_visibility(vertices: np.ndarray, depth, T_wc, intrinsics, tau: float) -> np.ndarray:
    """[V] bool: vertices seen from this one frame."""
    depth = as_depth(depth)
    z, u, v, inside = project_to_pixels(vertices, as_intrinsics(intrinsics), as_pose(T_wc), depth.shape)
    measured = depth[v, u].astype(np.float64)
    return inside & (measured > 0) & (z <= measured + tau)


def seen_vertices(vertices, depths, poses, intrinsics, tau: float = OBJECT_TAU, stride: int = 1) -> np.ndarray:
    """[V] bool over frames depths [F, H, W] (metres) with camera-to-world poses [F, 4, 4]."""
    vertices = as_points(vertices, "vertices")
    stride = check_stride(stride)
    if len(depths) != len(poses):
        raise ValueError(f"depths has {len(depths)} frames but poses has {len(poses)}")
    seen = np.zeros(len(vertices), bool)
    for frame in range(0, len(depths), stride):
        seen |= frame_visibility(vertices, depths[frame], poses[frame], intrinsics, tau)
    return seen
