"""Grid resampling: identity, translation/scale fields, rotations vs reference, seeded fresh values."""
import numpy as np
import pytest
import taichi as ti

from kernels.reference.init import fresh_grid_values
from kernels.reference.resample import (interpolate_level_at_indices, GRID_CHANNELS, MOMENT_CHANNELS, encode_grid, level_vertex_indices,
                                        resample_level, resample_object, trilinear_sample_level)
from kernels.spec import ModelSpec
from kernels.taichi import runtime

runtime.init("cpu")

from kernels.taichi.params import ObjectModels  # noqa: E402
from kernels.taichi.resample import build_resample, resample_grids  # noqa: E402

SPEC = ModelSpec()
CHANNELS = GRID_CHANNELS + MOMENT_CHANNELS


def box_transform(lo, hi, rotation=np.eye(3)) -> np.ndarray:
    """world->cube map of a box with corner `lo` and extent hi - lo, axes rotated by `rotation` (world from box)."""
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    a = np.diag(1.0 / (hi - lo)) @ rotation.T
    return np.hstack([a, -(a @ lo)[:, None]])


def rotation_about(axis, angle) -> np.ndarray:
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(angle) * k + (1 - np.cos(angle)) * k @ k


def to_cube(world_to_cube, points):
    return points @ world_to_cube[:, :3].T + world_to_cube[:, 3]


def random_models(dtype, capacity, seed) -> ObjectModels:
    models = ObjectModels(SPEC, dtype, capacity=capacity)
    models.initialise(np.arange(capacity), seed=seed)
    rng = np.random.default_rng(seed)
    slots = np.arange(capacity)
    # O(1) grids so interpolation errors are visible against the float tolerance.
    for name in CHANNELS:
        models.write_rows(name, slots, rng.uniform(0.1, 1.0, (capacity, SPEC.grid_size)))
    return models


@pytest.mark.parametrize("dtype", [ti.f32, ti.f64])
def test_unchanged_box_reproduces_grids_bit_for_bit(dtype):
    models = random_models(dtype, 2, seed=0)
    transforms = np.stack([box_transform([0, 0, 0], [1, 2, 3]),
                           box_transform([-1, 0, 2], [0.5, 0.7, 2.2], rotation_about([1, 2, 3], 0.7))])
    models.set_transforms([0, 1], transforms)
    before = models.state_dict()
    resample_grids(models, [0, 1], transforms, seed=3)
    after = models.state_dict()
    for key in before:
        np.testing.assert_array_equal(after[key], before[key], err_msg=key)


@pytest.mark.parametrize("dtype, tolerance", [(ti.f32, 1e-5), (ti.f64, 1e-12)])
def test_translation_and_scale_keep_the_field_on_the_overlap(dtype, tolerance):
    """An affine field is exactly representable, so the resampled grid must reproduce it everywhere
    the new cells lie inside the old box (checked at random points, not only at vertices)."""
    models = ObjectModels(SPEC, dtype, capacity=1)
    old_box, new_box = ([0.1, -0.2, 0.3], [0.5, 0.4, 0.6]), ([0.0, -0.3, 0.3], [0.7, 0.45, 0.8])
    old = box_transform(*old_box)
    models.set_transform(0, old)
    rng = np.random.default_rng(1)
    slope, intercept = rng.normal(size=(SPEC.grid_levels, 3)), rng.normal(size=SPEC.grid_levels)
    grid = np.empty(SPEC.grid_size)
    world_to_box = np.linalg.inv(np.vstack([old, [0, 0, 0, 1]]))
    for level, (n, start) in enumerate(zip(SPEC.resolutions, SPEC.level_offsets)):
        cube = level_vertex_indices(n) / (n - 1)
        world = cube @ world_to_box[:3, :3].T + world_to_box[:3, 3]
        grid[start:start + n**3] = world @ slope[level] + intercept[level]
    models.write_rows("grid_shape", [0], grid[None])
    new = box_transform(*new_box)
    resample_grids(models, [0], new[None], seed=0)
    resampled = models.numpy_params(0)["grid_shape"]
    points = rng.uniform(old_box[0], old_box[1], (4000, 3))
    # Keep points whose new cell (every level) has all 8 corners inside the old box.
    new_cube = to_cube(new, points)
    keep = np.ones(len(points), bool)
    for n, start in zip(SPEC.resolutions, SPEC.level_offsets):
        linear = old[:, :3] @ np.linalg.inv(new[:, :3])
        _, inside = resample_level(np.zeros(n**3), n, linear, old[:, 3] - linear @ new[:, 3], None)
        cell = np.minimum(np.floor(new_cube * (n - 1)).astype(int), n - 2)
        for corner in range(8):
            ix, iy, iz = (cell + [(corner >> 0) & 1, (corner >> 1) & 1, (corner >> 2) & 1]).T
            keep &= inside[(iz * n + iy) * n + ix]
    assert keep.sum() > 1000
    old_field = encode_grid(grid, SPEC, to_cube(old, points[keep]))
    new_field = encode_grid(resampled, SPEC, new_cube[keep])
    np.testing.assert_allclose(old_field, points[keep] @ slope.T + intercept, atol=1e-12)
    assert np.abs(new_field - old_field).max() <= tolerance * np.abs(old_field).max()


@pytest.mark.parametrize("dtype, tolerance", [(ti.f64, 1e-12), (ti.f32, 1e-5)])
def test_rotated_scaled_boxes_match_reference_in_one_batch(dtype, tolerance):
    models = random_models(dtype, 4, seed=2)
    old = np.stack([box_transform([0, 0, 0], [1, 1, 1]),
                    box_transform([0.2, 0.1, 0.0], [0.9, 0.6, 0.4], rotation_about([0, 0, 1], 0.4)),
                    box_transform([-1, -1, -1], [1, 1, 1], rotation_about([1, 1, 0], 1.1)),
                    box_transform([0, 0, 0], [2, 2, 2])])
    new = np.stack([box_transform([-0.1, 0.0, 0.05], [1.2, 0.9, 1.0], rotation_about([1, 0, 0], 0.3)),
                    box_transform([0.1, 0.0, -0.1], [1.0, 0.7, 0.5], rotation_about([0, 0, 1], 0.4)),
                    box_transform([-1.5, -1, -0.8], [1.2, 1.3, 1.1], rotation_about([0, 1, 1], -0.5)),
                    box_transform([0, 0, 0], [2, 2, 2])])
    models.set_transforms(np.arange(4), old)
    before = {slot: models.get_object(slot) for slot in (0, 1, 2, 3)}
    resample_grids(models, [2, 0, 1], new[[2, 0, 1]], seed=9)
    for slot in (0, 1, 2):
        reference = resample_object(before[slot], SPEC, old[slot], new[slot], fresh_grid_values(SPEC, 9, slot))
        after = models.get_object(slot)
        for name in CHANNELS:
            scale = np.abs(reference[name]).max()
            assert np.abs(after[name] - reference[name]).max() <= tolerance * scale, (slot, name)
        np.testing.assert_allclose(after["world_to_cube"], new[slot], rtol=1e-7 if dtype == ti.f32 else 0)
        for name in ("mlp_geometry", "mlp_color", "adam_m_mlp_color", "step"):
            np.testing.assert_array_equal(after[name], before[slot][name])
    for name, value in models.get_object(3).items():
        np.testing.assert_array_equal(value, before[3][name])


@pytest.mark.parametrize("dtype", [ti.f32, ti.f64])
def test_outside_vertices_continue_the_old_border_plus_seeded_values(dtype):
    old = box_transform([0, 0, 0], [1, 1, 1])
    new = box_transform([-0.5, 0, 0], [1, 1.5, 1], rotation_about([0, 0, 1], 0.2))
    runs = []
    for seed in (4, 4, 5):
        models = random_models(dtype, 2, seed=0)
        models.set_transforms([0, 1], np.stack([old, old]))
        before = models.get_object(1)
        resample_grids(models, [1], new[None], seed=seed)
        runs.append(models.get_object(1))
    n, start = SPEC.resolutions[0], SPEC.level_offsets[0]
    linear = old[:, :3] @ np.linalg.inv(new[:, :3])
    offset = old[:, 3] - linear @ new[:, 3]
    _, inside = resample_level(np.zeros(n**3), n, linear, offset, None)
    assert 0.2 < (~inside).mean() < 0.8
    fresh = fresh_grid_values(SPEC, 4, 1)
    tolerance = 1e-5 if dtype == ti.f32 else 1e-12
    for row, name in enumerate(GRID_CHANNELS):
        level = runs[0][name][start:start + n**3]
        border, _ = resample_level(before[name][start:start + n**3], n, linear, offset, None)
        # outside: the old grid at the nearest old-cube point, plus the seeded fresh draw
        u = level_vertex_indices(n) @ linear.T + (n - 1) * offset
        clamped_old = interpolate_level_at_indices(before[name][start:start + n**3], n, u)
        want = clamped_old[~inside] + fresh[row, start:start + n**3][~inside]
        np.testing.assert_allclose(level[~inside], want, rtol=tolerance, atol=tolerance)
        np.testing.assert_array_equal(runs[0][name], runs[1][name])
        assert not np.array_equal(runs[0][name], runs[2][name])
        np.testing.assert_allclose(level[inside], border[inside], rtol=tolerance, atol=tolerance)
    for name in MOMENT_CHANNELS:
        assert not runs[0][name][start:start + n**3][~inside].any()


def test_reinitialise_and_reset_moments():
    old = box_transform([0, 0, 0], [1, 1, 1])
    models = random_models(ti.f64, 2, seed=6)
    models.set_transforms([0, 1], np.stack([old, old]))
    before = models.get_object(1)
    resample_grids(models, [0], old[None], seed=8, reinitialise=True)
    fresh = fresh_grid_values(SPEC, 8, 0)
    values = models.get_object(0)
    for row, name in enumerate(GRID_CHANNELS):
        np.testing.assert_array_equal(values[name], fresh[row])
    for name in MOMENT_CHANNELS:
        assert not values[name].any()
    resample_grids(models, [1], old[None], seed=8, carry_moments=False)
    values = models.get_object(1)
    for name in GRID_CHANNELS:
        np.testing.assert_array_equal(values[name], before[name])
    for name in MOMENT_CHANNELS:
        assert not values[name].any()


def test_trilinear_reference_interpolates_vertices_and_is_multilinear():
    rng = np.random.default_rng(3)
    n = 5
    level = rng.normal(size=n**3)
    vertices = level_vertex_indices(n)
    np.testing.assert_allclose(trilinear_sample_level(level, n, vertices / (n - 1)), level, atol=1e-14)
    # Along an x edge of a cell the value is the linear blend of its two vertices.
    point = np.array([[1.3, 2.0, 3.0]]) / (n - 1)
    left, right = level[(3 * n + 2) * n + 1], level[(3 * n + 2) * n + 2]
    assert trilinear_sample_level(level, n, point)[0] == pytest.approx(0.7 * left + 0.3 * right, rel=1e-12)
    # At a cell centre it is the mean of the 8 corners.
    centre = np.array([[1.5, 2.5, 3.5]]) / (n - 1)
    corners = [level[((3 + dz) * n + 2 + dy) * n + 1 + dx] for dx in (0, 1) for dy in (0, 1) for dz in (0, 1)]
    assert trilinear_sample_level(level, n, centre)[0] == pytest.approx(np.mean(corners), rel=1e-12)


def test_grow_reuses_the_resample_kernels_and_bad_input_is_named():
    models = random_models(ti.f64, 1, seed=0)
    models.set_transform(0, box_transform([0, 0, 0], [1, 1, 1]))
    gather, resample = build_resample(SPEC, ti.f64)
    resample_grids(models, [0], box_transform([0, 0, 0], [1.2, 1, 1])[None], seed=0)
    counts = (len(gather._primal.compiled_kernels), len(resample._primal.compiled_kernels))
    models.grow(3)
    models.set_transforms([1, 2], np.stack([box_transform([0, 0, 0], [1, 1, 1])] * 2))
    resample_grids(models, [2, 1], np.stack([box_transform([0, 0, 0], [1, 1, 2])] * 2), seed=0)
    assert (len(gather._primal.compiled_kernels), len(resample._primal.compiled_kernels)) == counts
    with pytest.raises(ValueError, match="new_world_to_cube"):
        resample_grids(models, [0], np.zeros((1, 3, 4)), seed=0)
    with pytest.raises(ValueError, match=r"shape \(2, 3, 4\)"):
        resample_grids(models, [0, 1], np.zeros((1, 3, 4)), seed=0)


def test_launch_count_does_not_depend_on_the_number_of_objects(monkeypatch):
    import kernels.taichi.resample as resample_module

    launches = []
    real = resample_module.build_resample

    def counting_build(spec, dtype):
        return tuple((lambda kernel: lambda *args: (launches.append(1), kernel(*args)))(k) for k in real(spec, dtype))

    monkeypatch.setattr(resample_module, "build_resample", counting_build)
    for count in (1, 4):
        models = random_models(ti.f32, count, seed=0)
        models.set_transforms(np.arange(count), np.stack([box_transform([0, 0, 0], [1, 1, 1])] * count))
        launches.clear()
        resample_grids(models, np.arange(count), np.stack([box_transform([0, 0, 0], [1, 1.5, 1])] * count), seed=0)
        assert len(launches) == 2


def test_fresh_values_are_a_uniform_hash_of_seed_slot_grid_and_vertex():
    from kernels.host.init import GRID_INIT_BOUND, fresh_seed

    values = fresh_grid_values(SPEC, 3, 2)
    assert values.shape == (2, SPEC.grid_size)
    assert values.min() >= -GRID_INIT_BOUND and values.max() < GRID_INIT_BOUND
    # U(-B, B): mean 0, standard deviation B / sqrt(3), no repeats between the two grids.
    assert abs(values.mean()) < 0.01 * GRID_INIT_BOUND
    assert values.std() == pytest.approx(GRID_INIT_BOUND / np.sqrt(3), rel=0.01)
    assert np.corrcoef(values[0], values[1])[0, 1] < 0.02
    np.testing.assert_array_equal(values, fresh_grid_values(SPEC, 3, 2))
    for other in (fresh_grid_values(SPEC, 4, 2), fresh_grid_values(SPEC, 3, 1)):
        assert np.mean(other == values) < 1e-3
    assert fresh_seed(5) == 5 and fresh_seed((7 << 32) | 5) == 2
    with pytest.raises(ValueError, match="non-negative"):
        fresh_grid_values(SPEC, -1, 0)


# Size classes (engine/size_classes.py): layouts of as many levels, other resolutions. Small ones
# keep the compiles short: 4, 6, 9 -> 8, 12, 18 vertices per side.
SMALL_CLASS, LARGE_CLASS = ModelSpec(grid_base_resolution=4), ModelSpec(grid_base_resolution=8)


def random_class_models(spec, dtype, capacity, seed) -> ObjectModels:
    models = ObjectModels(spec, dtype, capacity=capacity)
    models.initialise(np.arange(capacity), seed=seed)
    rng = np.random.default_rng(seed)
    for name in (*CHANNELS, "adam_m_mlp_geometry", "adam_v_mlp_color"):
        models.write_rows(name, np.arange(capacity), rng.uniform(0.1, 1.0, (capacity, models.group_sizes[
            name.removeprefix("adam_m_").removeprefix("adam_v_")])))
    return models


@pytest.mark.parametrize("dtype, tolerance", [(ti.f64, 1e-12), (ti.f32, 1e-5)])
@pytest.mark.parametrize("carry_moments", [True, False])
def test_resampling_into_another_layout_matches_reference(dtype, tolerance, carry_moments):
    """Rows of a small-grid container resampled into other rows of a larger-grid one, boxes rotated,
    scaled and grown (outside vertices: fresh values of the destination layout and row)."""
    source = random_class_models(SMALL_CLASS, dtype, 3, seed=11)
    dest = random_class_models(LARGE_CLASS, dtype, 4, seed=12)
    old = np.stack([box_transform([0, 0, 0], [1, 1, 1]),
                    box_transform([0.2, 0.1, 0.0], [0.9, 0.6, 0.4], rotation_about([0, 0, 1], 0.4)),
                    box_transform([-1, -1, -1], [1, 1, 1], rotation_about([1, 1, 0], 1.1))])
    new = np.stack([box_transform([0, 0, 0], [1, 1, 1]),
                    box_transform([0.1, 0.0, -0.1], [1.0, 0.7, 0.5], rotation_about([0, 0, 1], 0.4)),
                    box_transform([-1.5, -1, -0.8], [1.2, 1.3, 1.1], rotation_about([0, 1, 1], -0.5))])
    source.set_transforms(np.arange(3), old)
    before = {slot: source.get_object(slot) for slot in range(3)}
    untouched = dest.get_object(1)
    source_slots, dest_slots = [2, 0, 1], [3, 0, 2]
    resample_grids(dest, dest_slots, new[source_slots], seed=9, carry_moments=carry_moments, source=source,
                   source_slots=source_slots)
    for source_slot, dest_slot in zip(source_slots, dest_slots):
        reference = resample_object(before[source_slot], SMALL_CLASS, old[source_slot], new[source_slot],
                                    fresh_grid_values(LARGE_CLASS, 9, dest_slot), carry_moments=carry_moments,
                                    new_spec=LARGE_CLASS)
        after = dest.get_object(dest_slot)
        for name in CHANNELS:
            scale = max(np.abs(reference[name]).max(), 1.0)
            assert np.abs(after[name] - reference[name]).max() <= tolerance * scale, (dest_slot, name)
        np.testing.assert_allclose(after["world_to_cube"], new[source_slot], rtol=1e-7 if dtype == ti.f32 else 0)
    for name, value in dest.get_object(1).items():
        np.testing.assert_array_equal(value, untouched[name])
    for slot in range(3):
        for name, value in source.get_object(slot).items():
            np.testing.assert_array_equal(value, before[slot][name])


def test_reference_across_layouts_keeps_an_affine_field_and_samples_the_old_grid():
    """Same box, finer layout: an affine field (exact for trilinear grids) is reproduced at every
    new vertex; and each new vertex holds the old grid's trilinear value at its cube position."""
    rng = np.random.default_rng(5)
    box = box_transform([0.1, -0.2, 0.3], [0.6, 0.3, 0.8])
    slope, intercept = rng.normal(size=(3, 3)), rng.normal(size=3)
    grid = np.concatenate([level_vertex_indices(n) / (n - 1) @ slope[level] + intercept[level]
                           for level, n in enumerate(SMALL_CLASS.resolutions)])
    random_grid = rng.normal(size=SMALL_CLASS.grid_size)
    values = {name: grid if name == "grid_shape" else random_grid for name in CHANNELS}
    out = resample_object(values, SMALL_CLASS, box, box, np.zeros((2, LARGE_CLASS.grid_size)),
                          new_spec=LARGE_CLASS)
    for level, (n, start, m, old_start) in enumerate(zip(LARGE_CLASS.resolutions, LARGE_CLASS.level_offsets,
                                                         SMALL_CLASS.resolutions, SMALL_CLASS.level_offsets)):
        cube = level_vertex_indices(n) / (n - 1)
        np.testing.assert_allclose(out["grid_shape"][start:start + n**3], cube @ slope[level] + intercept[level],
                                   atol=1e-12)
        np.testing.assert_allclose(out["grid_color"][start:start + n**3],
                                   trilinear_sample_level(random_grid[old_start:old_start + m**3], m, cube),
                                   atol=1e-12)
    with pytest.raises(ValueError, match="as many levels"):
        resample_object(values, SMALL_CLASS, box, box, np.zeros((2, 1)), new_spec=ModelSpec(grid_levels=2))


def test_transfer_objects_carries_mlps_and_their_moments_and_restarts_grid_moments():
    from kernels.taichi.resample import transfer_objects

    source = random_class_models(SMALL_CLASS, ti.f64, 2, seed=3)
    dest = random_class_models(LARGE_CLASS, ti.f64, 3, seed=4)
    box = box_transform([0, 0, 0], [1, 1, 1])
    grown = box_transform([-0.1, 0, 0], [1.2, 1, 1])
    source.set_transforms([0, 1], np.stack([box, box]))
    source.set_frozen(1, grids=False, mlps=True)
    source._write_small("steps", np.array([1]), 17)
    before = source.get_object(1)
    transfer_objects(source, [1], dest, [2], grown[None], seed=6)
    after = dest.get_object(2)
    for name in ("mlp_geometry", "mlp_color", "adam_m_mlp_geometry", "adam_v_mlp_geometry", "adam_m_mlp_color",
                 "adam_v_mlp_color", "step", "frozen"):
        np.testing.assert_array_equal(after[name], before[name], err_msg=name)
    reference = resample_object(before, SMALL_CLASS, box, grown, fresh_grid_values(LARGE_CLASS, 6, 2),
                                carry_moments=False, new_spec=LARGE_CLASS)
    for name in GRID_CHANNELS:
        np.testing.assert_allclose(after[name], reference[name], atol=1e-12)
    for name in MOMENT_CHANNELS:
        assert not after[name].any()
    with pytest.raises(ValueError, match="MLP widths"):
        ObjectModels(ModelSpec(grid_base_resolution=4, geometry_hidden=(32,)), ti.f64, 1).take_mlps(source, [0], [0])
