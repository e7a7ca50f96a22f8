"""The frequency (vMAP positional-encoding) option of the model kernels, against the float64
reference: embedding, training-step forward, gradients (reference vs central differences, Taichi
vs reference) for every parameter group, render and point queries; its fixed encoding frame
(initialised, frozen for AdamW, re-expressed when the box grows)."""
import numpy as np
import pytest
import taichi as ti

from neural_field_cases import (CONFIG, FREQUENCY_SPEC, GRAD_ORDER, PARAM_ORDER, relative_error, rounded,
                                run_train_step, upload)
from kernels.host import synthetic_batch
from kernels.reference import encoding, training
from kernels.spec import ModelSpec, mlp_layer_offsets
from kernels.taichi.field import as_ndarray, build_kernels
from kernels.taichi.params import FROZEN_GRIDS, FROZEN_MLPS, ObjectModels
from kernels.taichi.resample import resample_grids

SPEC = FREQUENCY_SPEC


def make_case(seed: int, capacity: int, slots, rays: int):
    """Random params with frames near the identity one (u roughly in [-1.5, 1.5]) and rays."""
    rng = np.random.default_rng(seed)
    params = synthetic_batch.random_params(SPEC, capacity, rng)
    for group in ("grid_shape", "grid_color"):
        params[group] = encoding.identity_frame()[None] + rng.uniform(-0.3, 0.3, (capacity, SPEC.grid_size))
    slots = np.asarray(slots, dtype=np.int32)
    return params, slots, synthetic_batch.random_rays(SPEC, params, slots, rays, rng)


def test_spec_sizes():
    assert SPEC.embedding_width == 3 + 6 * 3
    assert SPEC.grid_size == 12 and SPEC.resolutions == ()
    assert SPEC.geometry_widths == (21, 16, 16, 1) and SPEC.color_widths == (21, 12, 3)
    assert ModelSpec().encoding == "grid" and ModelSpec().embedding_width == ModelSpec().grid_levels
    with pytest.raises(ValueError, match="encoding"):
        ModelSpec(encoding="hash")
    with pytest.raises(ValueError, match="frequencies"):
        ModelSpec(encoding="frequency", frequencies=0)


def test_reference_encoding_layout():
    x = np.array([[0.25, 0.5, 1.0]])
    emb = encoding.embedding(SPEC, encoding.identity_frame(), x)[0]
    u = 2 * x[0] - 1
    np.testing.assert_allclose(emb[:3], u)
    for k in range(SPEC.frequencies):
        np.testing.assert_allclose(emb[3 + 6 * k:6 + 6 * k], np.sin(2**k * np.pi * u), atol=1e-15)
        np.testing.assert_allclose(emb[6 + 6 * k:9 + 6 * k], np.cos(2**k * np.pi * u), atol=1e-15)


@pytest.mark.parametrize("dtype, tolerance", [(ti.f64, 1e-12), (ti.f32, 1e-5)])
def test_embedding_matches_reference(dtype, tolerance):
    params, _, _ = make_case(seed=1, capacity=2, slots=[0], rays=1)
    rng = np.random.default_rng(2)
    points = np.concatenate([rng.uniform(0, 1, (40, 3)), [[0.0, 0.0, 0.0], [1.0, 1.0, 1.0]]])
    index = np.arange(len(points), dtype=np.int32) % 2
    host = rounded({"grid": params["grid_shape"], "points": points}, dtype)
    kernels = build_kernels(SPEC, dtype)
    got = kernels.embed(as_ndarray(host["grid"], dtype), as_ndarray(host["points"], dtype),
                        as_ndarray(index, ti.i32)).to_numpy()
    expected = np.stack([encoding.embedding(SPEC, host["grid"][k], host["points"][i:i + 1])[0]
                         for i, k in enumerate(index)])
    assert got.shape == (len(points), SPEC.embedding_width)
    assert relative_error(got, expected) < tolerance


def test_train_step_forward_matches_reference():
    params, slots, rays = make_case(seed=3, capacity=3, slots=[2, 0], rays=24)
    kernels = build_kernels(SPEC, ti.f64)
    terms, rendered, _, _ = run_train_step(kernels, params, slots, rays, CONFIG)
    expected_terms, expected, _ = training.training_step(SPEC, params, slots, rays, CONFIG, with_gradients=False)
    live = rays["ray_weight"] > 0
    assert (~live).any() and live.any() and np.abs(expected_terms).max() > 0
    assert relative_error(terms, expected_terms) < 1e-5
    for name in ("rgb", "depth", "mask", "variance"):
        assert relative_error(rendered[name][live], expected[name][live]) < 1e-5, name
        assert np.all(rendered[name][~live] == 0.0)  # padding rays are skipped


def test_reference_gradients_match_central_differences():
    params, slots, rays = make_case(seed=4, capacity=2, slots=[1, 0], rays=8)
    _, rendered, analytic = training.training_step(SPEC, params, slots, rays, CONFIG)
    frozen_sigma = rendered["sigma"]
    rng = np.random.default_rng(5)
    step = 1e-6

    def loss(values):
        terms, _, _ = training.training_step(SPEC, values, slots, rays, CONFIG, with_gradients=False,
                                             frozen_sigma=frozen_sigma)
        return terms[:, 3].sum()

    for group in ("mlp_geometry", "mlp_color"):
        widths = SPEC.geometry_widths if group == "mlp_geometry" else SPEC.color_widths
        assert np.abs(analytic[group]).max() > 0, group
        for row in range(2):
            for weight_offset, bias_offset, fan_in, fan_out in mlp_layer_offsets(widths):
                picks = list(rng.integers(weight_offset, bias_offset, size=4))
                picks += list(rng.integers(bias_offset, bias_offset + fan_out, size=2))
                for index in picks:
                    plus = {name: value.copy() for name, value in params.items()}
                    minus = {name: value.copy() for name, value in params.items()}
                    plus[group][row, index] += step
                    minus[group][row, index] -= step
                    numeric = (loss(plus) - loss(minus)) / (2 * step)
                    # normwise, as test_taichi_backward: a ReLU kink or L1 sign flip within the
                    # step perturbs one difference without making the gradient wrong
                    scale = np.max(np.abs(analytic[group][row])) + 1e-12
                    assert abs(numeric - analytic[group][row, index]) < 1e-5 * scale + 1e-8, (group, row, index)
    # The frame is a fixed transform: no gradient, by definition (it is frozen for AdamW too).
    for group in ("grid_shape", "grid_color"):
        assert not np.any(analytic[group]), group


@pytest.mark.parametrize("dtype, tolerance", [(ti.f64, 1e-10), (ti.f32, 2e-3)])
def test_taichi_gradients_match_reference(dtype, tolerance):
    params, slots, rays = make_case(seed=6, capacity=3, slots=[2, 0], rays=200)
    host = rounded({**params, **rays}, dtype)
    params, rays = {k: host[k] for k in params}, {k: host[k] for k in rays}
    kernels = build_kernels(SPEC, dtype, reduction_tile=1024)
    assert rays["sample_t"].shape[1] * SPEC.samples_per_ray > kernels.reduction_tile  # several tiles
    _, _, got, _ = run_train_step(kernels, params, slots, rays, CONFIG)
    _, _, expected = training.training_step(SPEC, params, slots, rays, CONFIG)
    for group in GRAD_ORDER:
        if group.startswith("grid"):
            assert not np.any(got[group]), group
            continue
        widths = SPEC.geometry_widths if group == "mlp_geometry" else SPEC.color_widths
        for weight_offset, bias_offset, fan_in, fan_out in mlp_layer_offsets(widths):
            for start, stop in ((weight_offset, bias_offset), (bias_offset, bias_offset + fan_out)):
                assert np.abs(expected[group][:, start:stop]).max() > 0
                assert relative_error(got[group][:, start:stop], expected[group][:, start:stop]) < tolerance, (
                    group, start)


def test_render_matches_reference():
    params, slots, rays = make_case(seed=7, capacity=2, slots=[1, 0], rays=30)
    kernels = build_kernels(SPEC, ti.f64, render_samples=24)
    p = upload(params, ti.f64)
    rgb, depth, mask = kernels.render(*(p[name] for name in PARAM_ORDER), as_ndarray(slots, ti.i32),
                                      as_ndarray(rays["ray_origin"], ti.f64), as_ndarray(rays["ray_dir"], ti.f64))
    expected = training.render(SPEC, params, slots, rays["ray_origin"], rays["ray_dir"], 24)
    assert np.abs(expected[2]).max() > 0
    for got, want in zip((rgb, depth, mask), expected):
        assert relative_error(got.to_numpy(), want) < 1e-10


@pytest.mark.parametrize("points_are_world", [False, True])
def test_query_matches_reference(points_are_world):
    params, _, _ = make_case(seed=8, capacity=2, slots=[0], rays=1)
    rng = np.random.default_rng(9)
    points = rng.uniform(-0.2, 1.2, (300, 3))  # some outside the cube: occupancy 0 there
    index = rng.integers(0, 2, len(points)).astype(np.int32)
    kernels = build_kernels(SPEC, ti.f64)
    p = upload(params, ti.f64)
    occupancy, rgb = kernels.query(*(p[name] for name in PARAM_ORDER), as_ndarray(points, ti.f64),
                                   as_ndarray(index, ti.i32), points_are_world)
    expected_occupancy, expected_rgb = training.query(SPEC, params, points, index, points_are_world)
    assert relative_error(occupancy.to_numpy(), expected_occupancy) < 1e-10
    assert relative_error(rgb.to_numpy(), expected_rgb) < 1e-10


def test_initial_frame_is_frozen_and_box_growth_keeps_the_field():
    models = ObjectModels(SPEC, ti.f64, capacity=2)
    models.initialise([0, 1], seed=3)
    frozen = models.frozen.to_numpy()
    assert np.all(frozen[:, FROZEN_GRIDS] == 1) and np.all(frozen[:, FROZEN_MLPS] == 0)
    np.testing.assert_array_equal(models.read_rows("grid_shape", [0])[0], encoding.identity_frame())
    old = np.concatenate([np.diag([0.5, 0.25, 1.0]), [[0.1], [0.2], [0.3]]], axis=1)
    models.set_transforms([0], old[None])
    kernels = build_kernels(SPEC, ti.f64)
    rng = np.random.default_rng(10)
    world = synthetic_batch.cube_to_world(old, rng.uniform(0, 1, (50, 3)))  # inside the old box

    def field_at(points):
        occupancy, rgb = kernels.query(*(getattr(models, name) for name in PARAM_ORDER), as_ndarray(points, ti.f64),
                                       as_ndarray(np.zeros(len(points), np.int32), ti.i32), True)
        return occupancy.to_numpy(), rgb.to_numpy()

    before = field_at(world)
    grown = np.concatenate([np.diag([0.3, 0.2, 0.6]), [[0.2], [0.25], [0.35]]], axis=1)  # contains the old box
    mlps = models.read_rows("mlp_geometry", [0])
    resample_grids(models, [0], grown[None], seed=0)
    np.testing.assert_allclose(models.transforms([0])[0], grown)
    np.testing.assert_array_equal(models.read_rows("mlp_geometry", [0]), mlps)
    after = field_at(world)
    np.testing.assert_allclose(after[0], before[0], rtol=0, atol=1e-12)
    np.testing.assert_allclose(after[1], before[1], rtol=0, atol=1e-12)
