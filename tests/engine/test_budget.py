"""engine.budget: the paper's uniform schedule and steps by need at equal total work."""
import dataclasses

import numpy as np
import pytest

from engine.budget import allotments, loss_progress, need_order, step_plan
from engine.config import ConfigError, OptimConfig, load_config
from engine.objects import ObjectRecord


def record(instance_id, trained_steps=500, last_seen=-1, history=(1.0, 1.0), paused=False):
    return ObjectRecord(instance_id, slot=instance_id, created_frame=0, lower=np.zeros(3), upper=np.ones(3),
                        last_seen_frame=last_seen, trained_steps=trained_steps, paused=paused,
                        loss_history=list(history))


def test_uniform_is_the_paper_schedule():
    records = [record(1), record(2), record(3, paused=True)]
    plan = step_plan(records, 10, OptimConfig(steps_per_frame=3))
    assert [[r.instance_id for r in step] for step in plan] == [[1, 2]] * 3


def test_need_keeps_the_total_and_serves_new_then_visible_then_converging_objects():
    optim = OptimConfig(steps_per_frame=2, budget="need")  # at most 4 steps, at least 1
    records = [record(1, history=(1.0, 1.0)),                 # converged, out of view
               record(2, history=(2.0, 1.0)),                 # converging, out of view
               record(3, last_seen=10),                       # in view
               record(4, trained_steps=10),                   # new
               record(5, history=(1.0, 1.0)), record(6, history=(1.0, 1.0))]
    assert [r.instance_id for r in need_order(records, 10, optim)] == [4, 3, 2, 1, 5, 6]
    steps = allotments(records, 10, optim)
    assert sum(steps.values()) == 2 * len(records)  # the uniform schedule's total work
    assert steps == {4: 4, 3: 4, 2: 1, 1: 1, 5: 1, 6: 1}
    plan = step_plan(records, 10, optim)
    assert len(plan) == 4  # launches per frame: the largest allotment, not the object count
    assert [len(step) for step in plan] == [6, 2, 2, 2]
    capped = allotments(records, 10, dataclasses.replace(optim, need_max_steps=3))
    assert capped == {4: 3, 3: 3, 2: 3, 1: 1, 5: 1, 6: 1}


def test_loss_progress_is_the_relative_fall_of_the_loss():
    assert loss_progress([4.0, 4.0, 2.0, 2.0]) == pytest.approx(0.5)
    assert loss_progress([1.0]) == 0.0 and loss_progress([2.0, 3.0]) < 0


def test_budget_fields_are_validated():
    with pytest.raises(ConfigError, match="optim.budget"):
        load_config({"optim": {"budget": "greedy"}})
    with pytest.raises(ConfigError, match="optim.need_max_steps"):
        load_config({"optim": {"budget": "need", "steps_per_frame": 3, "need_max_steps": 2}})
