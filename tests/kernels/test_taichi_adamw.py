"""AdamW kernel: hand-computed steps, reference agreement, frozen groups and inactive objects."""
import dataclasses
import math

import numpy as np
import pytest
import taichi as ti

from kernels.reference.adamw import adamw_step_objects
from kernels.host.init import PARAMETER_GROUPS
from kernels.spec import ModelSpec
from kernels.taichi import runtime

runtime.init("cpu")

from kernels.taichi.adamw import AdamWConfig, adamw_step, build_adamw  # noqa: E402
from kernels.taichi.params import ObjectModels  # noqa: E402

SPEC = ModelSpec()
MOMENTS = [f"adam_{kind}_{group}" for group in PARAMETER_GROUPS for kind in "mv"]


def fill_random(models: ObjectModels, rng: np.random.Generator) -> None:
    slots = np.arange(models.capacity)
    for group in PARAMETER_GROUPS:
        shape = (models.capacity, models.group_sizes[group])
        models.write_rows(group, slots, rng.normal(size=shape))
        models.write_rows(f"adam_m_{group}", slots, 1e-2 * rng.normal(size=shape))
        models.write_rows(f"adam_v_{group}", slots, 1e-4 * rng.uniform(size=shape))
    models.steps.from_numpy(rng.integers(0, 50, models.capacity).astype(np.int32))


def fill_grads(models: ObjectModels, rng: np.random.Generator) -> dict:
    grads = {}
    for group in PARAMETER_GROUPS:
        grads[group] = rng.normal(size=(models.capacity, models.group_sizes[group]))
        models.write_rows(f"grad_{group}", np.arange(models.capacity), grads[group])
    return {group: models.array(f"grad_{group}").to_numpy().astype(np.float64) for group in PARAMETER_GROUPS}


def test_two_steps_match_hand_computation():
    b1, b2, eps = 0.9, 0.999, 1e-8
    config = AdamWConfig(lr_grids=0.1, lr_mlps=0.05, weight_decay_grids=0.1, weight_decay_mlps=0.2)
    hyper = {"grid_shape": (0.1, 0.1), "mlp_color": (0.05, 0.2)}
    gradients = (0.5, -0.25)
    hand = {}
    for group, (lr, wd) in hyper.items():
        # Step 1: m = 0.05, v = 2.5e-4, m_hat = 0.5, sqrt(v_hat) = 0.5.
        p1 = (1 - lr * wd) - lr * 0.5 / (0.5 + eps)
        # Step 2: m = 0.9 * 0.05 + 0.1 * -0.25 = 0.02, v = 0.999 * 2.5e-4 + 0.001 * 0.0625 = 3.1225e-4.
        m2, v2 = 0.02, 3.1225e-4
        p2 = p1 * (1 - lr * wd) - lr * (m2 / (1 - b1**2)) / (math.sqrt(v2 / (1 - b2**2)) + eps)
        hand[group] = (p2, m2, v2)
    models = ObjectModels(SPEC, ti.f64, capacity=1)
    for group in PARAMETER_GROUPS:
        models.write_rows(group, [0], np.ones((1, models.group_sizes[group])))
    for g in gradients:
        models.zero_grad()
        for group in hyper:
            grad = np.zeros((1, models.group_sizes[group]))
            grad[0, 0] = g
            models.write_rows(f"grad_{group}", [0], grad)
        adamw_step(models, np.array([1]), config)
    values = models.get_object(0)
    assert values["step"] == 2
    for group, (p, m, v) in hand.items():
        assert values[group][0] == pytest.approx(p, rel=1e-13)
        assert values[f"adam_m_{group}"][0] == pytest.approx(m, rel=1e-13)
        assert values[f"adam_v_{group}"][0] == pytest.approx(v, rel=1e-13)
        # Entries without gradient only decay.
        lr, wd = hyper[group]
        assert values[group][1] == pytest.approx((1 - lr * wd) ** 2, rel=1e-14)
        assert values[f"adam_m_{group}"][1] == 0.0


@pytest.mark.parametrize("dtype, tolerance", [(ti.f64, 1e-10), (ti.f32, 1e-3)])
def test_kernel_matches_reference_with_frozen_and_inactive_objects(dtype, tolerance):
    rng = np.random.default_rng(0)
    config = AdamWConfig()
    models = ObjectModels(SPEC, dtype, capacity=5)
    fill_random(models, rng)
    # slot 0 trains everything, 1 has frozen grids, 2 frozen MLPs, 3 is inactive, 4 fully frozen.
    models.frozen.from_numpy(np.array([[0, 0], [1, 0], [0, 1], [0, 0], [1, 1]], np.int32))
    active = np.array([1, 1, 1, 0, 1], np.int32)
    state = models.state_dict()
    reference = {key: value for key, value in state.items() if not key.startswith("layout")}
    for _ in range(2):
        grads = fill_grads(models, rng)
        reference = adamw_step_objects(reference, grads, active, **dataclasses.asdict(config))
        adamw_step(models, active, config)
    after = models.state_dict()
    np.testing.assert_array_equal(after["steps"], state["steps"] + 2 * active)
    for name in (*PARAMETER_GROUPS, *MOMENTS):
        start = state[name].astype(np.float64)
        change, expected_change = after[name] - start, reference[name] - start
        scale = np.abs(expected_change).max()
        assert scale > 0
        assert np.abs(change - expected_change).max() <= tolerance * scale, name
    frozen_untouched = {1: ("grid_shape", "grid_color"), 2: ("mlp_geometry", "mlp_color"),
                        3: PARAMETER_GROUPS, 4: PARAMETER_GROUPS}
    for slot, groups in frozen_untouched.items():
        for group in groups:
            for name in (group, f"adam_m_{group}", f"adam_v_{group}"):
                np.testing.assert_array_equal(after[name][slot], state[name][slot], err_msg=f"{name}[{slot}]")
    for slot, groups in ((0, PARAMETER_GROUPS), (1, ("mlp_color",)), (2, ("grid_shape",))):
        for group in groups:
            assert not np.array_equal(after[group][slot], state[group][slot])


def test_hyper_parameters_are_runtime_and_active_is_validated():
    models = ObjectModels(SPEC, ti.f64, capacity=2)
    adamw_step(models, np.ones(2))
    count = len(build_adamw(ti.f64)._primal.compiled_kernels)
    adamw_step(models, np.ones(2), AdamWConfig(lr_grids=1e-2, eps=1e-6, beta2=0.99))
    active = ti.ndarray(ti.i32, (2,))
    active.fill(1)
    adamw_step(models, active)
    assert len(build_adamw(ti.f64)._primal.compiled_kernels) == count
    np.testing.assert_array_equal(models.steps.to_numpy(), [3, 3])
    with pytest.raises(ValueError, match="one flag per object slot"):
        adamw_step(models, np.ones(3))
    with pytest.raises(ValueError, match="beta1"):
        AdamWConfig(beta1=1.0)


def test_one_launch_whatever_the_number_of_objects(monkeypatch):
    import kernels.taichi.adamw as adamw_module

    launches = []
    real = adamw_module.build_adamw

    def counting_build(dtype):
        kernel = real(dtype)
        return lambda *args: (launches.append(1), kernel(*args))

    monkeypatch.setattr(adamw_module, "build_adamw", counting_build)
    for capacity in (1, 6):
        launches.clear()
        adamw_step(ObjectModels(SPEC, ti.f32, capacity=capacity), np.ones(capacity))
        assert len(launches) == 1
