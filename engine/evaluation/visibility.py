"""Which ground-truth points the input video saw: the seen-part culling of the evaluation.

Rule (supplementary "Evaluation metrics", ESLAM `src/tools/cull_mesh.py`), implemented once in
`kernels.warp.culling` (float64 twin: `kernels.reference.culling`): a point is seen when, in at
least one used frame, it lies in front of the camera, projects inside the image (nearest pixel),
that pixel has valid depth D > 0 and the point's depth z <= D + tau. ESLAM samples the depth
bilinearly; at tau = 2-3 cm the nearest pixel differs by a fraction of a pixel's depth step.
"""
from __future__ import annotations

from typing import Iterable, Sequence as SequenceType

import numpy as np


class SeenOracle:
    """Seen-part culling over a whole video: `oracle.seen(points, tau_m)` -> [N] bool.

    Frames come from an `engine.datasets` Sequence or any list/iterable of objects with `.depth`,
    `.T_wc`, `.intrinsics`. Each call streams the frames once through the Warp kernel (a running
    OR on the device); pass every point set of one tolerance in one `seen_many` call.
    """

    def __init__(self, frames: Iterable, *, frame_stride: int = 1, backend: str = "cpu"):
        if int(frame_stride) != frame_stride or frame_stride < 1:
            raise ValueError(f"frame_stride must be a positive integer, got {frame_stride}")
        self.frames = frames
        self.frame_stride = int(frame_stride)
        self.backend = backend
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
        """One [N_i] bool mask per point set (world-frame [N_i, 3]), reading the video once."""
        return self.seen_groups([(point_sets, tau_m)])[0]

    def seen_groups(self, groups: SequenceType[tuple[SequenceType[np.ndarray], float]]) -> list[list[np.ndarray]]:
        """Masks for several (point sets, tau) groups (objects at 2 cm, the scene at 3 cm) from one
        pass over the video: reading the frames costs more than the kernel."""
        from kernels.warp import runtime
        from kernels.warp.culling import VisibilityAccumulator

        prepared = []
        for point_sets, tau_m in groups:
            sizes = [len(p) for p in point_sets]
            points = np.concatenate([np.asarray(p, dtype=np.float64).reshape(-1, 3) for p in point_sets]) \
                if point_sets else np.zeros((0, 3))
            prepared.append((sizes, points, float(tau_m)))
        accumulators: list = [None] * len(prepared)
        self.frames_used = 0
        if any(len(points) for _, points, _ in prepared):
            device = runtime.device(self.backend)
            for frame in self._frames():
                for g, (_, points, tau_m) in enumerate(prepared):
                    if not len(points):
                        continue
                    if accumulators[g] is None:
                        accumulators[g] = VisibilityAccumulator(points, frame.intrinsics, tau_m, device)
                    accumulators[g].add_frame(frame.depth, frame.T_wc, frame_index=getattr(frame, "index", None))
                self.frames_used += 1
        result = []
        for (sizes, points, _), accumulator in zip(prepared, accumulators):
            seen = np.zeros(len(points), dtype=bool) if accumulator is None else accumulator.seen
            result.append(np.split(seen, np.cumsum(sizes)[:-1]) if sizes else [])
        return result
