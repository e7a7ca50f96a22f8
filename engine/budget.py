"""Which objects each optimisation step of a frame trains (issue 13, direction 3).

`uniform` is the paper's schedule: every active object takes `optim.steps_per_frame` steps.
`need` keeps the same total work, `steps_per_frame` x the active objects, but hands it out by
need: every active object takes `optim.need_min_steps`, and the steps left over go, in order of
need, to the objects that are new, in view or still converging, up to `optim.need_max_steps`
each. A step trains all its objects in one launch per model group, so the number of launches
per frame is the largest allotment, whatever the number of objects.

Need, highest first: an object with fewer than `optim.need_young_steps` steps so far; then one in
view in this frame; within each tier, the faster its loss fell over its recent frames (relative
drop over `loss_history`), the more it needs: a converged object's loss no longer moves.
"""
from __future__ import annotations

import numpy as np

from engine.config import OptimConfig
from engine.objects import ObjectRecord

def loss_progress(history: list) -> float:
    """Relative fall of the loss over the recorded frames (first half's mean vs second half's);
    0 with fewer than 2 frames."""
    if len(history) < 2:
        return 0.0
    half = len(history) // 2
    earlier, later = float(np.mean(history[:half])), float(np.mean(history[half:]))
    return (earlier - later) / max(abs(earlier), 1e-12)


def need_order(records: list[ObjectRecord], frame_index: int, optim: OptimConfig) -> list[ObjectRecord]:
    """The records, most in need first (ties by instance id, so the order is reproducible)."""
    def key(record: ObjectRecord):
        young = record.trained_steps < optim.need_young_steps
        in_view = record.last_seen_frame == frame_index
        return (not young, not in_view, -loss_progress(record.loss_history), record.instance_id)
    return sorted(records, key=key)


def allotments(records: list[ObjectRecord], frame_index: int, optim: OptimConfig) -> dict[int, int]:
    """instance id -> optimisation steps this frame."""
    if optim.budget == "uniform":
        return {record.instance_id: optim.steps_per_frame for record in records}
    most = optim.need_max_steps or 2 * optim.steps_per_frame
    least = min(optim.need_min_steps, optim.steps_per_frame)
    steps = {record.instance_id: least for record in records}
    spare = (optim.steps_per_frame - least) * len(records)
    for record in need_order(records, frame_index, optim):
        extra = min(most - least, spare)
        steps[record.instance_id] += extra
        spare -= extra
    return steps


def step_plan(records: list[ObjectRecord], frame_index: int, optim: OptimConfig) -> list[list[ObjectRecord]]:
    """The records each step of this frame trains, in order (records as given, unpaused only)."""
    active = [record for record in records if not record.paused]
    if not active:
        return [[] for _ in range(optim.steps_per_frame)]
    steps = allotments(active, frame_index, optim)
    return [[record for record in active if steps[record.instance_id] > step] for step in range(max(steps.values()))]
