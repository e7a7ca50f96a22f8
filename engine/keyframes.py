"""Keyframes: pixel data stored once per frame and shared by every object that references it.

`FrameStore` (kernels/taichi/frames.py) keeps frames on the compute device in slots with reference
counts: a slot lives while an object's keyframe buffer or the recent-frame window references it.
Memory therefore grows with the number of distinct keyframes, not with objects x keyframes.
`KeyframeBuffers` implements the vMAP policy per object and picks the keyframes each optimisation
step samples rays from.
"""

import dataclasses

import numpy as np
from scipy import ndimage

from engine.config import KeyframeConfig, SamplingConfig
from kernels.taichi.frames import FrameStore

__all__ = ["FrameStore", "KeyframeRef", "KeyframeBuffers", "enlarged_boxes"]


@dataclasses.dataclass
class KeyframeRef:
    slot: int
    frame_index: int
    box: tuple[int, int, int, int]
    """Enlarged 2D box (u0, v0, u1, v1) of the object's mask in that frame, end exclusive."""


def enlarged_boxes(instance: np.ndarray, ids, sampling: SamplingConfig) -> dict[int, tuple[int, int, int, int]]:
    """Enlarged 2D box of each id's mask; ids absent from the image get no entry.

    Id 0 (background) always gets the whole image: its mask term needs no box.
    """
    height, width = instance.shape
    slices = ndimage.find_objects(np.where(instance > 0, instance, 0))
    boxes = {}
    for object_id in ids:
        object_id = int(object_id)
        if object_id == 0:
            boxes[0] = (0, 0, width, height)
            continue
        if object_id > len(slices) or slices[object_id - 1] is None:
            continue
        rows, cols = slices[object_id - 1]
        v0, v1, u0, u1 = rows.start, rows.stop, cols.start, cols.stop
        du = int(round((u1 - u0) * sampling.box_enlarge_frac)) + sampling.box_enlarge_px
        dv = int(round((v1 - v0) * sampling.box_enlarge_frac)) + sampling.box_enlarge_px
        boxes[object_id] = (max(0, u0 - du), max(0, v0 - dv), min(width, u1 + du), min(height, v1 + dv))
    return boxes


class KeyframeBuffers:
    """Per-object keyframe buffers (vMAP policy) over a shared `FrameStore`."""

    def __init__(self, store: FrameStore, config: KeyframeConfig, seed: int):
        self.store = store
        self.config = config
        self.seed = seed
        self.buffers: dict[int, list[KeyframeRef]] = {}
        self.visible_frames: dict[int, int] = {}
        self.recent: list[tuple[int, int, dict[int, tuple[int, int, int, int]]]] = []
        """(slot, frame_index, boxes of objects visible in it) of the latest frames."""
        self.synthetic: dict[int, list[tuple[int, tuple[int, int, int, int]]]] = {}
        """object id -> (slot, box) of views rendered from its library prior (keyframe synthesis)."""
        self.synthetic_fraction = 0.5
        """Share of an object's scheduled keyframes (hence rays) taken from its synthetic views."""

    def interval(self, object_id: int) -> int:
        return self.config.background_interval if object_id == 0 else self.config.object_interval

    def add_frame(self, frame_index: int, slot: int, boxes: dict[int, tuple[int, int, int, int]]) -> list[int]:
        """Register a stored frame for the objects visible in it; returns the ids that took it as a keyframe."""
        self.store.retain(slot)
        self.recent.append((slot, frame_index, boxes))
        while len(self.recent) > self.config.recent_frames:
            old_slot, _, _ = self.recent.pop(0)
            self.store.release(old_slot)
        taken = []
        rng = np.random.default_rng([self.seed, frame_index, 17])
        for object_id, box in sorted(boxes.items()):
            count = self.visible_frames.get(object_id, 0)
            self.visible_frames[object_id] = count + 1
            if count % self.interval(object_id) != 0:
                continue
            buffer = self.buffers.setdefault(object_id, [])
            ref = KeyframeRef(slot, frame_index, box)
            self.store.retain(slot)
            if len(buffer) < self.config.buffer_size:
                buffer.append(ref)
            else:
                # Keep the first view; a random other one makes room so the buffer spans the video.
                victim = 1 + int(rng.integers(len(buffer) - 1)) if len(buffer) > 1 else 0
                self.store.release(buffer[victim].slot)
                buffer[victim] = ref
            taken.append(object_id)
        return taken

    def candidates(self, object_id: int) -> list[tuple[int, tuple[int, int, int, int]]]:
        """(slot, box) of every frame the object may be sampled from now, the latest frame first."""
        result, seen = [], set()
        for slot, frame_index, boxes in reversed(self.recent):
            if object_id in boxes:
                result.append((slot, boxes[object_id]))
                seen.add(frame_index)
        for ref in self.buffers.get(object_id, []):
            if ref.frame_index not in seen:
                result.append((ref.slot, ref.box))
                seen.add(ref.frame_index)
        return result

    def add_synthetic(self, object_id: int, slot: int, box: tuple[int, int, int, int]) -> None:
        """Register a stored synthetic view of `object_id` (kept for the rest of the run)."""
        self.store.retain(slot)
        self.synthetic.setdefault(int(object_id), []).append((int(slot), tuple(int(x) for x in box)))

    def _split(self, object_id: int, per_step: int, real_available: int) -> tuple[int, int]:
        """(real, synthetic) keyframes of one step: synthetic ones take `synthetic_fraction` of the
        keyframes used, so rays (spread evenly over the keyframes used) split the same way."""
        synthetic = len(self.synthetic.get(object_id, ()))
        if synthetic == 0 or self.synthetic_fraction <= 0:
            return min(per_step, real_available), 0
        real = min(per_step - int(round(per_step * self.synthetic_fraction)), real_available)
        real = max(real, min(1, real_available))
        ratio = self.synthetic_fraction / (1.0 - self.synthetic_fraction)
        wanted = max(1, int(round(real * ratio))) if real else per_step
        return real, min(synthetic, per_step - real, wanted)

    def schedule(self, object_ids: list[int], per_step: int, frame_index: int, step: int):
        """Keyframe slots [K, per_step] (-1 = unused) and boxes [K, per_step, 4] for one step.

        The latest frame in which an object is visible is always used (it carries the newest
        information); the rest are drawn without replacement from its buffer, and for objects
        with a library prior a share from its synthetic views (`synthetic_fraction`).
        """
        slots = np.full((len(object_ids), per_step), -1, np.int32)
        boxes = np.zeros((len(object_ids), per_step, 4), np.int32)
        rng = np.random.default_rng([self.seed, frame_index, step, 29])
        for row, object_id in enumerate(object_ids):
            options = self.candidates(object_id)
            real, synthetic = self._split(object_id, per_step, len(options))
            chosen = options[:1] if real else []
            rest = options[1:]
            if rest and real > 1:
                picks = rng.choice(len(rest), size=min(real - 1, len(rest)), replace=False)
                chosen += [rest[int(i)] for i in sorted(picks)]
            if synthetic:
                views = self.synthetic[object_id]
                picks = rng.choice(len(views), size=synthetic, replace=False)
                chosen += [views[int(i)] for i in sorted(picks)]
            for column, (slot, box) in enumerate(chosen):
                slots[row, column] = slot
                boxes[row, column] = box
        return slots, boxes

    def keyframe_count(self, object_id: int) -> int:
        return len(self.buffers.get(object_id, []))

    def state(self) -> dict:
        return {
            "buffers": {str(k): [dataclasses.astuple(ref) for ref in refs] for k, refs in self.buffers.items()},
            "visible_frames": {str(k): v for k, v in self.visible_frames.items()},
            "recent": [(slot, index, {str(k): list(v) for k, v in boxes.items()}) for slot, index, boxes in self.recent],
            "synthetic": {str(k): [[slot, list(box)] for slot, box in views] for k, views in self.synthetic.items()},
        }

    def load_state(self, state: dict) -> None:
        self.buffers = {int(k): [KeyframeRef(int(s), int(f), tuple(int(x) for x in b)) for s, f, b in refs]
                        for k, refs in state["buffers"].items()}
        self.visible_frames = {int(k): int(v) for k, v in state["visible_frames"].items()}
        self.recent = [(int(slot), int(index), {int(k): tuple(int(x) for x in v) for k, v in boxes.items()})
                       for slot, index, boxes in state["recent"]]
        self.synthetic = {int(k): [(int(slot), tuple(int(x) for x in box)) for slot, box in views]
                          for k, views in state.get("synthetic", {}).items()}
