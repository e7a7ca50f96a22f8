"""Which ground-truth points the input video saw: the seen-part culling of the evaluation.

Rule (supplementary "Evaluation metrics", ESLAM `src/tools/cull_mesh.py`), implemented once in
`kernels.warp.culling` (float64 twin: `kernels.reference.culling`): a point is seen when, in at
least one used frame, it lies in front of the camera, projects inside the image (nearest pixel),
that pixel has valid depth D > 0 and the point's depth z <= D + tau. ESLAM samples the depth
bilinearly; at tau = 2-3 cm the nearest pixel differs by a fraction of a pixel's depth step.

The evaluation culls the ground truth *and* the reconstruction with this one rule and the same
tau (see `engine.evaluation.metrics`). `first_seen_groups` gives, per point, the first frame that
sees it, so "seen up to frame n" (the grid-interpolation ablation evaluates intermediate meshes
against the frames streamed so far) costs one pass over the video for all n.
"""
from __future__ import annotations

from typing import Iterable, Sequence as SequenceType

import numpy as np

from kernels.warp import runtime
from kernels.warp.culling import VisibilityAccumulator

NEVER = np.iinfo(np.int64).max
"""`first_seen_groups` value of a point that no used frame sees."""


class SeenOracle:
    """Seen-part culling over a whole video: `oracle.seen(points, tau_m)` -> [N] bool.

    Frames come from an `engine.datasets` Sequence or any list/iterable of objects with `.depth`,
    `.T_wc`, `.intrinsics`. Each call streams the frames once through the Warp kernel (a running
    OR on the device); pass every point set of one tolerance in one `seen_many` call.
    """

    def __init__(self, frames: Iterable, *, frame_stride: int = 1, backend: str = "cpu",
                 max_frames: int | None = None):
        if int(frame_stride) != frame_stride or frame_stride < 1:
            raise ValueError(f"frame_stride must be a positive integer, got {frame_stride}")
        if max_frames is not None and (int(max_frames) != max_frames or max_frames < 1):
            raise ValueError(f"max_frames must be a positive integer or None, got {max_frames}")
        self.max_frames = NEVER if max_frames is None else int(max_frames)
        """Only the first `max_frames` frames of the video count (a run made with --frames N saw only those)."""
        self.frames = frames
        self.frame_stride = int(frame_stride)
        self.backend = backend
        self.frames_used = 0
        """Frames looked at by the last call."""

    def _frames(self):
        """(position in the sequence, frame) of every used frame, up to `max_frames`."""
        if hasattr(self.frames, "__len__") and hasattr(self.frames, "__getitem__"):
            for position in range(0, min(len(self.frames), self.max_frames), self.frame_stride):
                yield position, self.frames[position]
        else:
            for position, frame in enumerate(self.frames):
                if position >= self.max_frames:
                    break
                if position % self.frame_stride == 0:
                    yield position, frame

    def seen(self, points: np.ndarray, tau_m: float) -> np.ndarray:
        return self.seen_many([points], tau_m)[0]

    def seen_many(self, point_sets: SequenceType[np.ndarray], tau_m: float) -> list[np.ndarray]:
        """One [N_i] bool mask per point set (world-frame [N_i, 3]), reading the video once."""
        return self.seen_groups([(point_sets, tau_m)])[0]

    def seen_groups(self, groups: SequenceType[tuple[SequenceType[np.ndarray], float]]) -> list[list[np.ndarray]]:
        """Masks for several (point sets, tau) groups (objects at 2 cm, the scene at 3 cm) from one
        pass over the video: reading the frames costs more than the kernel."""
        return self._stream(groups, track_first=False)

    def first_seen_groups(self, groups: SequenceType[tuple[SequenceType[np.ndarray], float]]) -> list[list[np.ndarray]]:
        """Like `seen_groups`, but per point the position (0-based, in the sequence) of the first
        used frame that sees it, int64, `NEVER` for points no frame sees; `first < n` is the mask
        "seen in frames 0..n-1"."""
        return self._stream(groups, track_first=True)

    def _stream(self, groups, track_first: bool) -> list[list[np.ndarray]]:
        prepared = []
        for point_sets, tau_m in groups:
            sizes = [len(p) for p in point_sets]
            points = np.concatenate([np.asarray(p, dtype=np.float64).reshape(-1, 3) for p in point_sets]) \
                if point_sets else np.zeros((0, 3))
            prepared.append((sizes, points, float(tau_m)))
        accumulators: list = [None] * len(prepared)
        first = [np.full(len(points), NEVER, dtype=np.int64) for _, points, _ in prepared]
        self.frames_used = 0
        if any(len(points) for _, points, _ in prepared):
            device = runtime.device(self.backend)
            for position, frame in self._frames():
                for g, (_, points, tau_m) in enumerate(prepared):
                    if not len(points):
                        continue
                    if accumulators[g] is None:
                        accumulators[g] = VisibilityAccumulator(points, frame.intrinsics, tau_m, device)
                    accumulators[g].add_frame(frame.depth, frame.T_wc, frame_index=getattr(frame, "index", position))
                    if track_first:
                        first[g][(first[g] == NEVER) & accumulators[g].seen] = position
                self.frames_used += 1
        result = []
        for g, ((sizes, points, _), accumulator) in enumerate(zip(prepared, accumulators)):
            if track_first:
                values = first[g]
            else:
                values = np.zeros(len(points), dtype=bool) if accumulator is None else accumulator.seen
            result.append(np.split(values, np.cumsum(sizes)[:-1]) if sizes else [])
        return result
