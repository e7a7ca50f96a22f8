"""Gradients: the reference's analytic backward vs central finite differences of the reference
loss (float64, depth normaliser frozen = stop-gradient), and the Taichi backward vs the reference
backward for every parameter of both grids and every MLP layer; launch count independent of K."""
import numpy as np
import pytest
import taichi as ti

from neural_field_cases import (CONFIG, FUSED_VARIANT, GRAD_ORDER, MIDPOINT_SPEC, PARAM_ORDER, SPEC, STAGED_VARIANT,
                                make_case, relative_error, rounded, run_train_step, upload)
from kernels.reference import encoding, training
from kernels.spec import mlp_layer_offsets
from kernels.taichi.field import as_ndarray, build_kernels


def total_loss(params, slots, rays, frozen_sigma, spec=SPEC):
    terms, _, _ = training.training_step(spec, params, slots, rays, CONFIG, with_gradients=False,
                                         frozen_sigma=frozen_sigma)
    return terms[:, 3].sum()


def probe_indices(group: str, analytic_row: np.ndarray, rng) -> list[int]:
    """Parameters to finite-difference: for MLPs a few weights and biases of every layer; for grids
    the largest-gradient vertices (touched by samples) plus random ones."""
    if group.startswith("mlp"):
        widths = SPEC.geometry_widths if group == "mlp_geometry" else SPEC.color_widths
        picks = []
        for weight_offset, bias_offset, fan_in, fan_out in mlp_layer_offsets(widths):
            picks += list(rng.integers(weight_offset, bias_offset, size=4))
            picks += list(rng.integers(bias_offset, bias_offset + fan_out, size=2))
        return picks
    top = np.argsort(-np.abs(analytic_row))[:10]
    return list(top) + list(rng.integers(0, SPEC.grid_size, size=4))


@pytest.mark.parametrize("spec", [pytest.param(SPEC, id="sample-depths"), pytest.param(MIDPOINT_SPEC, id="midpoint-depths")])
def test_reference_gradients_match_central_differences(spec):
    params, slots, rays = make_case(seed=11, capacity=2, slots=[1, 0], rays=10)
    _, rendered, analytic = training.training_step(spec, params, slots, rays, CONFIG)
    frozen_sigma = rendered["sigma"]
    rng = np.random.default_rng(12)
    step = 1e-6
    checked_face_vertex = False
    face_slot = int(slots[0])
    face_x = training.to_cube(params["world_to_cube"][face_slot],
                              (rays["ray_origin"][0, :2, None] + rays["sample_t"][0, :2, :, None]
                               * rays["ray_dir"][0, :2, None]).reshape(-1, 3))
    face_vertices = set(encoding.cell_corners(SPEC, face_x)[0].ravel().tolist())
    for group in GRAD_ORDER:
        for row in range(2):
            picks = probe_indices(group, analytic[group][row], rng)
            if group.startswith("grid") and row == face_slot:
                face_touched = [v for v in face_vertices if analytic[group][row][v] != 0.0][:4]
                picks += face_touched
                checked_face_vertex |= bool(face_touched)
            for index in picks:
                plus = {name: value.copy() for name, value in params.items()}
                minus = {name: value.copy() for name, value in params.items()}
                plus[group][row, index] += step
                minus[group][row, index] -= step
                numeric = (total_loss(plus, slots, rays, frozen_sigma, spec)
                           - total_loss(minus, slots, rays, frozen_sigma, spec)) / (2 * step)
                scale = np.max(np.abs(analytic[group][row])) + 1e-12
                assert abs(numeric - analytic[group][row, index]) < 1e-5 * scale + 1e-8, (group, row, index)
    assert checked_face_vertex  # vertices reached only by samples on box faces were probed


def test_depth_normaliser_is_a_stop_gradient():
    """Unfrozen finite differences of a depth-dominated loss differ from the gradient: the
    variance path is deliberately not differentiated (vMAP's detach)."""
    params, slots, rays = make_case(seed=13, capacity=1, slots=[0], rays=12, faces=False)
    rays["target_rgb"][:] = 0.5
    _, rendered, analytic = training.training_step(SPEC, params, slots, rays, CONFIG)
    index = int(np.argmax(np.abs(analytic["mlp_geometry"][0])))
    step = 1e-6
    values = []
    for frozen in (rendered["sigma"], None):
        plus = {name: value.copy() for name, value in params.items()}
        minus = {name: value.copy() for name, value in params.items()}
        plus["mlp_geometry"][0, index] += step
        minus["mlp_geometry"][0, index] -= step
        values.append((total_loss(plus, slots, rays, frozen) - total_loss(minus, slots, rays, frozen)) / (2 * step))
    assert values[0] == pytest.approx(analytic["mlp_geometry"][0, index], rel=1e-5)
    assert abs(values[1] - values[0]) > 1e-3 * abs(values[0])


@pytest.mark.parametrize("dtype,tolerance,options", [
    pytest.param(ti.f64, 1e-5, {}, id="f64-default"),
    pytest.param(ti.f32, 1e-3, {}, id="f32-default"),
    # the staged pass (the CUDA default), then with both scratch layouts, the CUDA reduction order
    # and 16-wide MLP blocks (one option set: each option changes separate code)
    pytest.param(ti.f64, 1e-5, {"fused_training": False}, id="f64-staged"),
    pytest.param(ti.f32, 1e-3, {"fused_training": False}, id="f32-staged"),
    pytest.param(ti.f64, 1e-5, STAGED_VARIANT, id="f64-staged-sample-major-interleaved-mlp-block-16"),
    pytest.param(ti.f64, 1e-5, FUSED_VARIANT, id="f64-fused-32-threads-3-rays")])
def test_taichi_gradients_match_reference(dtype, tolerance, options):
    # 2800 samples per object: several reduction tiles (staged) or block passes (fused), the last
    # one partial, are summed
    params, slots, rays = make_case(seed=14, capacity=3, slots=[2, 0], rays=200)
    params, rays = rounded(params, dtype), rounded(rays, dtype)
    kernels = build_kernels(SPEC, dtype, **options)
    assert rays["sample_t"].shape[1] * SPEC.samples_per_ray > max(kernels.reduction_tile, kernels.chunk_samples)
    _, _, grads, _ = run_train_step(kernels, params, slots, rays, CONFIG)
    _, _, expected = training.training_step(SPEC, params, slots, rays, CONFIG)
    for group in GRAD_ORDER:
        assert np.all(grads[group][1] == 0.0), group  # row 1 has no rays
        widths = {"mlp_geometry": SPEC.geometry_widths, "mlp_color": SPEC.color_widths}.get(group)
        pieces = ([(0, SPEC.grid_size)] if widths is None else
                  [(w, b) for w, b, _, _ in mlp_layer_offsets(widths)] +
                  [(b, b + fan_out) for _, b, _, fan_out in mlp_layer_offsets(widths)])
        for start, stop in pieces:  # each layer's W and b separately: a small layer can't hide
            for row in (0, 2):
                assert relative_error(grads[group][row, start:stop], expected[group][row, start:stop]) < tolerance, \
                    (group, row, start, stop)


def test_gradients_accumulate_when_not_zeroed():
    params, slots, rays = make_case(seed=15, capacity=1, slots=[0], rays=24, faces=False)
    kernels = build_kernels(SPEC, ti.f64)
    _, _, first, handles = run_train_step(kernels, params, slots, rays, CONFIG)
    _, _, second, _ = run_train_step(kernels, params, slots, rays, CONFIG, zero_gradients=False, grads=handles)
    for group in GRAD_ORDER:
        np.testing.assert_allclose(second[group], 2.0 * first[group], rtol=1e-12, atol=1e-300)
    _, _, third, _ = run_train_step(kernels, params, slots, rays, CONFIG, zero_gradients=True, grads=handles)
    for group in GRAD_ORDER:
        np.testing.assert_allclose(third[group], first[group], rtol=1e-12, atol=1e-300)


def test_launch_count_does_not_depend_on_object_count():
    kernels = build_kernels(SPEC, ti.f64)
    counts = []
    for batch in (1, 5):
        params, slots, rays = make_case(seed=16, capacity=batch, slots=list(range(batch)), rays=8, faces=False)
        before = kernels.launches
        run_train_step(kernels, params, slots, rays, CONFIG)
        device = upload(params, ti.f64)
        kernels.render(*(device[name] for name in PARAM_ORDER), as_ndarray(slots, ti.i32),
                       as_ndarray(rays["ray_origin"], ti.f64), as_ndarray(rays["ray_dir"], ti.f64))
        counts.append(kernels.launches - before)
    assert counts[0] == counts[1] == 2  # one training launch + one render launch, any K
