"""ObjectModels: seeded initialisation, growth without recompiles, slot access, checkpoints."""
import numpy as np
import pytest
import taichi as ti

from kernels.host.init import GRID_INIT_BOUND, PARAMETER_GROUPS, initial_parameters, mlp_layers
from kernels.spec import ModelSpec
from kernels.taichi import runtime

runtime.init("cpu")

from kernels.taichi import params as params_module  # noqa: E402
from kernels.taichi.adamw import adamw_step, build_adamw  # noqa: E402
from kernels.taichi.params import ObjectModels  # noqa: E402

SPEC = ModelSpec()


def compiled_instances(kernel) -> int:
    """Compiled specialisations of a Taichi kernel (one per distinct argument signature)."""
    return len(kernel._primal.compiled_kernels)


def random_state(models: ObjectModels, seed: int) -> None:
    rng = np.random.default_rng(seed)
    slots = np.arange(models.capacity)
    for name in models.state_names:
        if name in ("steps", "frozen", "world_to_cube"):
            continue
        models.write_rows(name, slots, rng.normal(size=(models.capacity, models.array(name).shape[1])))
    models.steps.from_numpy(rng.integers(0, 100, models.capacity).astype(np.int32))
    models.frozen.from_numpy(rng.integers(0, 2, (models.capacity, 2)).astype(np.int32))
    models.set_transforms(slots, np.concatenate(
        [np.eye(3)[None].repeat(models.capacity, 0) * rng.uniform(0.5, 2, (models.capacity, 1, 1)),
         rng.normal(size=(models.capacity, 3, 1))], axis=2))


@pytest.mark.parametrize("dtype", [ti.f32, ti.f64])
def test_initialise_depends_only_on_seed_and_slot(dtype):
    alone = ObjectModels(SPEC, dtype, capacity=4)
    alone.initialise([2], seed=11)
    together = ObjectModels(SPEC, dtype, capacity=4)
    together.initialise([0, 3, 2, 1], seed=11)
    for group in PARAMETER_GROUPS:
        np.testing.assert_array_equal(alone.get_object(2)[group], together.get_object(2)[group])
    expected = initial_parameters(SPEC, 11, 2)
    for group in PARAMETER_GROUPS:
        np.testing.assert_array_equal(together.get_object(2)[group], expected[group].astype(alone.np_dtype))
    assert not np.array_equal(together.get_object(1)["grid_shape"], together.get_object(2)["grid_shape"])
    other_seed = ObjectModels(SPEC, dtype, capacity=4)
    other_seed.initialise([2], seed=12)
    assert not np.array_equal(other_seed.get_object(2)["mlp_color"], together.get_object(2)["mlp_color"])


def test_initial_distributions_match_tcnn_grids_and_torch_linear():
    values = initial_parameters(SPEC, seed=0, slot=0)
    for grid in ("grid_shape", "grid_color"):
        assert np.abs(values[grid]).max() <= GRID_INIT_BOUND
        assert np.abs(values[grid]).max() > 0.99 * GRID_INIT_BOUND
        assert abs(values[grid].mean()) < 0.02 * GRID_INIT_BOUND
    for group, widths in (("mlp_geometry", SPEC.geometry_widths), ("mlp_color", SPEC.color_widths)):
        for weight, bias in mlp_layers(values[group], widths):
            bound = 1.0 / np.sqrt(weight.shape[1])
            assert np.abs(weight).max() <= bound and np.abs(bias).max() <= bound
            assert np.abs(weight).max() > 0.9 * bound
            # Uniform(-a, a) has std a / sqrt(3).
            assert abs(weight.std() / (bound / np.sqrt(3)) - 1) < 0.15


def test_initialise_resets_optimiser_state_of_those_slots_only():
    models = ObjectModels(SPEC, ti.f64, capacity=3)
    random_state(models, seed=1)
    before = models.get_object(1)
    models.initialise([0, 2], seed=5)
    for slot in (0, 2):
        values = models.get_object(slot)
        assert values["step"] == 0 and not values["frozen"].any()
        for group in PARAMETER_GROUPS:
            assert not values[f"adam_m_{group}"].any() and not values[f"adam_v_{group}"].any()
    after = models.get_object(1)
    for key in before:
        np.testing.assert_array_equal(before[key], after[key])
    with pytest.raises(IndexError, match="outside"):
        models.initialise([3], seed=0)
    with pytest.raises(ValueError, match="distinct"):
        models.initialise([1, 1], seed=0)


def test_grow_keeps_contents_and_compiles_nothing_new():
    models = ObjectModels(SPEC, ti.f64, capacity=2)
    random_state(models, seed=2)
    models.zero_grad()
    adamw_step(models, np.ones(2))
    adamw = build_adamw(ti.f64)
    counts = (compiled_instances(adamw), compiled_instances(params_module._zero_four),
              compiled_instances(params_module._gather_rows))
    before = models.state_dict()
    models.grow(3)
    assert models.capacity == 4  # geometric growth
    after = models.state_dict()
    for name in models.state_names:
        np.testing.assert_array_equal(after[name][:2], before[name])
        assert not after[name][2:].any()
    models.zero_grad()
    adamw_step(models, np.ones(4))
    models.get_object(3)
    assert (compiled_instances(adamw), compiled_instances(params_module._zero_four),
            compiled_instances(params_module._gather_rows)) == counts
    models.grow(2)
    assert models.capacity == 4


@pytest.mark.parametrize("dtype", [ti.f32, ti.f64])
def test_state_dict_round_trip_is_bit_exact(dtype):
    models = ObjectModels(SPEC, dtype, capacity=3)
    random_state(models, seed=3)
    state = models.state_dict()
    restored = ObjectModels(SPEC, dtype, capacity=1)
    restored.load_state_dict(state)
    assert restored.capacity == 3
    again = restored.state_dict()
    assert set(again) == set(state)
    for key in state:
        assert again[key].dtype == state[key].dtype
        np.testing.assert_array_equal(again[key], state[key])


def test_load_state_dict_rejects_other_dtype_layout_and_missing_keys():
    state = ObjectModels(SPEC, ti.f32, capacity=2).state_dict()
    with pytest.raises(ValueError, match="dtype"):
        ObjectModels(SPEC, ti.f64, capacity=2).load_state_dict(state)
    small = ModelSpec(grid_base_resolution=8)
    with pytest.raises(ValueError, match="layout_resolutions"):
        ObjectModels(small, ti.f32, capacity=2).load_state_dict(state)
    del state["adam_v_mlp_color"]
    with pytest.raises(KeyError, match="adam_v_mlp_color"):
        ObjectModels(SPEC, ti.f32, capacity=2).load_state_dict(state)


def test_get_set_copy_object_and_numpy_params():
    models = ObjectModels(SPEC, ti.f64, capacity=3)
    random_state(models, seed=4)
    source = models.get_object(0)
    untouched = models.get_object(2)
    models.copy_object(0, 1)
    copied = models.get_object(1)
    for key in source:
        np.testing.assert_array_equal(copied[key], source[key])
    for key in untouched:
        np.testing.assert_array_equal(models.get_object(2)[key], untouched[key])
    # A library-style dict with only parameters: fresh optimiser state, transform kept.
    transform_before = models.transforms([2])[0]
    models.set_object(2, {group: source[group] for group in PARAMETER_GROUPS})
    values = models.get_object(2)
    assert values["step"] == 0 and not values["adam_v_grid_color"].any()
    np.testing.assert_array_equal(values["world_to_cube"], transform_before)
    reference_view = models.numpy_params(2)
    assert set(reference_view) == {*PARAMETER_GROUPS, "world_to_cube"}
    assert all(v.dtype == np.float64 for v in reference_view.values())
    np.testing.assert_array_equal(reference_view["mlp_color"], source["mlp_color"])
    with pytest.raises(ValueError, match="grid_shape"):
        models.set_object(2, {**{g: source[g] for g in PARAMETER_GROUPS}, "grid_shape": np.zeros(5)})
    with pytest.raises(KeyError, match="bogus"):
        models.set_object(2, {**{g: source[g] for g in PARAMETER_GROUPS}, "bogus": 1})


def test_set_transform_validates_and_zero_grad_clears_every_group():
    models = ObjectModels(SPEC, ti.f32, capacity=2)
    transform = np.hstack([np.diag([2.0, 3.0, 4.0]), np.ones((3, 1))])
    models.set_transform(1, transform)
    np.testing.assert_array_equal(models.transforms([1])[0], transform)
    with pytest.raises(ValueError, match="singular"):
        models.set_transform(0, np.hstack([np.diag([1.0, 0.0, 1.0]), np.zeros((3, 1))]))
    with pytest.raises(ValueError, match="shape"):
        models.set_transform(0, np.eye(3))
    for group in PARAMETER_GROUPS:
        models.write_rows(f"grad_{group}", [0, 1], np.ones((2, models.group_sizes[group])))
    models.zero_grad()
    for group in PARAMETER_GROUPS:
        assert not models.array(f"grad_{group}").to_numpy().any()
    models.set_frozen(1, grids=True, mlps=False)
    np.testing.assert_array_equal(models.frozen.to_numpy(), [[0, 0], [1, 0]])
