"""Which ground-truth points the input video saw: the seen-part culling of the evaluation.

Rule (supplementary "Evaluation metrics", ESLAM `src/tools/cull_mesh.py`): a point is seen when,
in at least one frame, it projects inside the image, lies in front of the camera, and its depth
is at most the measured depth at that pixel plus a tolerance tau (depth_of_point <= D + tau).
Pixels with invalid depth (0) see nothing. The lookup takes the pixel nearest the projection
(ESLAM interpolates bilinearly; at tau = 2-3 cm the difference is a fraction of a pixel's depth step).
"""
from __future__ import annotations

from typing import Iterable, Sequence as SequenceType

import numpy as np

from engine.camera import Intrinsics


def seen_in_frame(points: np.ndarray, depth: np.ndarray, T_wc: np.ndarray, intrinsics: Intrinsics,
                  tau_m: float) -> np.ndarray:
    """[N] bool: points [N, 3] (world) seen in one depth image (the rule of the module docstring).

    The one call site of the culling kernel: every evaluation path goes through here.
    """
    from engine.camera import project

    uv, z = project(points, intrinsics, T_wc)
    in_front = z > 0
    u = np.full(len(points), -1, dtype=np.int64)
    v = np.full(len(points), -1, dtype=np.int64)
    u[in_front] = np.rint(uv[in_front, 0]).astype(np.int64)
    v[in_front] = np.rint(uv[in_front, 1]).astype(np.int64)
    inside = in_front & (u >= 0) & (u < intrinsics.width) & (v >= 0) & (v < intrinsics.height)
    measured = np.zeros(len(points), dtype=np.float64)
    measured[inside] = depth[v[inside], u[inside]]
    return inside & (measured > 0) & (z <= measured + tau_m)


class SeenOracle:
    """Seen-part culling over a whole video: `oracle.seen(points, tau_m)` -> [N] bool.

    Frames come from any iterable of objects with `.depth`, `.T_wc`, `.intrinsics` (an
    `engine.datasets` Sequence or a list of `Frame`s). Each call streams the frames once; pass
    every point set of one tolerance in one call (`seen_many`) to read the video once per tau.
    """

    def __init__(self, frames: Iterable, *, frame_stride: int = 1):
        if int(frame_stride) != frame_stride or frame_stride < 1:
            raise ValueError(f"frame_stride must be a positive integer, got {frame_stride}")
        self.frames = frames
        self.frame_stride = int(frame_stride)
        self.frames_used = 0
        """Frames looked at by the last call."""

    def _frames(self):
        if hasattr(self.frames, "__len__") and hasattr(self.frames, "__getitem__"):
            for position in range(0, len(self.frames), self.frame_stride):
                yield self.frames[position]
        else:
            for position, frame in enumerate(self.frames):
                if position % self.frame_stride == 0:
                    yield frame

    def seen(self, points: np.ndarray, tau_m: float) -> np.ndarray:
        return self.seen_many([points], tau_m)[0]

    def seen_many(self, point_sets: SequenceType[np.ndarray], tau_m: float) -> list[np.ndarray]:
        """One [N_i] bool mask per point set, reading the video once."""
        sizes = [len(p) for p in point_sets]
        points = np.concatenate([np.asarray(p, dtype=np.float64).reshape(-1, 3) for p in point_sets]) \
            if point_sets else np.zeros((0, 3))
        seen = np.zeros(len(points), dtype=bool)
        self.frames_used = 0
        for frame in self._frames():
            self.frames_used += 1
            unseen = np.flatnonzero(~seen)
            if not len(unseen):
                break
            seen[unseen] = seen_in_frame(points[unseen], frame.depth, frame.T_wc, frame.intrinsics, tau_m)
        return np.split(seen, np.cumsum(sizes)[:-1]) if sizes else []
