"""Visibility culling of GT mesh vertices in Warp; the rule is specified in `kernels.reference.culling`.

`VisibilityAccumulator` streams frames (a running OR on the device), so a long sequence never has
to sit in memory; `seen_vertices` is the one-call form for stacked arrays or any iterable.
"""
from __future__ import annotations

import numpy as np
import warp as wp

from kernels.common.inputs import as_depth, as_intrinsics, as_points, as_pose
from kernels.host.culling import OBJECT_TAU, SCENE_TAU, check_stride
from kernels.warp.camera import intrinsics_argument, nearest_pixel, pose_arguments, world_to_camera

wp.set_module_options({"enable_backward": False})

__all__ = ["VisibilityAccumulator", "seen_vertices", "OBJECT_TAU", "SCENE_TAU"]


@wp.kernel
def mark_seen(
    vertices: wp.array(dtype=wp.vec3d),
    depth: wp.array2d(dtype=wp.float32),
    intrinsics: wp.vec4d,
    rotation: wp.mat33d,
    translation: wp.vec3d,
    tau: wp.float64,
    seen: wp.array(dtype=wp.int32),
):
    i = wp.tid()
    if seen[i] != 0:
        return
    camera = world_to_camera(vertices[i], rotation, translation)
    pixel = nearest_pixel(camera, intrinsics, depth.shape[1], depth.shape[0])
    if pixel[0] < 0:
        return
    measured = wp.float64(depth[pixel[1], pixel[0]])
    if measured > wp.float64(0.0) and camera[2] <= measured + tau:
        seen[i] = 1


class VisibilityAccumulator:
    """Running 'seen' flags of fixed vertices [V, 3] (world) over streamed frames."""

    def __init__(self, vertices, intrinsics, tau: float = OBJECT_TAU, device: str = "cpu"):
        if not tau >= 0:
            raise ValueError(f"tau must be >= 0 metres, got {tau}")
        self.device = device
        self.tau = float(tau)
        self.intrinsics = as_intrinsics(intrinsics)
        vertices = as_points(vertices, "vertices")
        self.vertex_count = len(vertices)
        self._vertices = wp.array(vertices, dtype=wp.vec3d, device=device)
        self._seen = wp.zeros(len(vertices), dtype=wp.int32, device=device)
        self._depth = None
        self.frames = 0

    def add_frame(self, depth, T_wc, frame_index: int | None = None) -> None:
        """OR in the vertices seen from one frame (depth metres [H, W], camera-to-world T_wc).

        frame_index only names the frame in error messages (default: number of frames added).
        """
        name = self.frames if frame_index is None else frame_index
        depth = as_depth(depth, f"depth of frame {name}")
        rotation, translation = pose_arguments(as_pose(T_wc, f"T_wc of frame {name}"))
        if self._depth is None or self._depth.shape != depth.shape:
            self._depth = wp.array(depth, dtype=wp.float32, device=self.device)
        else:
            self._depth.assign(depth)
        if self.vertex_count:
            wp.launch(mark_seen, dim=self.vertex_count, device=self.device,
                      inputs=[self._vertices, self._depth, intrinsics_argument(self.intrinsics), rotation,
                              translation, self.tau, self._seen])
        self.frames += 1

    @property
    def seen(self) -> np.ndarray:
        """[V] bool."""
        return self._seen.numpy().astype(bool)


def seen_vertices(vertices, depths, poses, intrinsics, tau: float = OBJECT_TAU, stride: int = 1,
                  device: str = "cpu") -> np.ndarray:
    """[V] bool: seen in any of every `stride`-th frame of depths [F, H, W] / poses [F, 4, 4].

    depths and poses may be arrays or equally long iterables (e.g. generators reading frames).
    """
    stride = check_stride(stride)
    accumulator = VisibilityAccumulator(vertices, intrinsics, tau, device)
    depth_iter, pose_iter = iter(depths), iter(poses)
    frame = 0
    while True:
        depth, pose = next(depth_iter, None), next(pose_iter, None)
        if depth is None or pose is None:
            if (depth is None) != (pose is None):
                shorter = "depths" if depth is None else "poses"
                raise ValueError(f"{shorter} ended after {frame} frames, before the other sequence")
            break
        if frame % stride == 0:
            accumulator.add_frame(depth, pose, frame_index=frame)
        frame += 1
    return accumulator.seen
