"""Render-only kernel (uniform samples between cube entry and exit) and render_image vs the reference."""
import numpy as np
import pytest
import taichi as ti

from neural_field_cases import MIDPOINT_SPEC, PARAM_ORDER, SPEC, make_case, relative_error, rounded, upload
from kernels.reference import training
from kernels.taichi.field import as_ndarray, build_kernels, render_image

DTYPES = [pytest.param(ti.f64, 1e-5, id="f64"), pytest.param(ti.f32, 1e-3, id="f32")]


@pytest.mark.parametrize("dtype,tolerance", DTYPES)
def test_render_matches_reference(dtype, tolerance):
    params, slots, rays = make_case(seed=21, capacity=3, slots=[1, 2, 1], rays=60)
    params = rounded(params, dtype)
    rays = rounded(rays, dtype)
    kernels = build_kernels(SPEC, dtype, render_samples=24)
    device = upload(params, dtype)
    rgb, depth, mask = kernels.render(*(device[name] for name in PARAM_ORDER), as_ndarray(slots, ti.i32),
                                      as_ndarray(rays["ray_origin"], dtype), as_ndarray(rays["ray_dir"], dtype))
    expected = training.render(SPEC, params, slots, rays["ray_origin"], rays["ray_dir"], 24)
    missed = expected[2] == 0.0
    assert missed.any() and (~missed).any()  # some rays miss their box
    for actual, reference in zip((rgb, depth, mask), expected):
        assert relative_error(actual.to_numpy(), reference) < tolerance
    assert np.all(mask.to_numpy()[missed] == 0.0) and np.all(depth.to_numpy()[missed] == 0.0)


def test_render_with_midpoint_depths_matches_reference():
    """model.rendered_depth 'midpoint': each uniform sample stands for its cell's near face, so the
    depth is the paper's less half a sample step per unit of mask."""
    params, slots, rays = make_case(seed=25, capacity=2, slots=[1, 0], rays=60)
    kernels = build_kernels(MIDPOINT_SPEC, ti.f64, render_samples=24)
    device = upload(params, ti.f64)
    _, depth, mask = kernels.render(*(device[name] for name in PARAM_ORDER), as_ndarray(slots, ti.i32),
                                    as_ndarray(rays["ray_origin"], ti.f64), as_ndarray(rays["ray_dir"], ti.f64))
    _, expected_depth, expected_mask = training.render(MIDPOINT_SPEC, params, slots, rays["ray_origin"],
                                                       rays["ray_dir"], 24)
    assert relative_error(depth.to_numpy(), expected_depth) < 1e-5
    assert relative_error(mask.to_numpy(), expected_mask) < 1e-5
    _, paper_depth, paper_mask = training.render(SPEC, params, slots, rays["ray_origin"], rays["ray_dir"], 24)
    hit = paper_mask > 1e-3
    shortfall = (paper_depth - expected_depth)[hit] / paper_mask[hit]  # half a step of each ray's box interval
    assert np.all(shortfall > 0) and np.array_equal(paper_mask, expected_mask)


def test_render_inside_a_sub_box_matches_reference():
    params, slots, rays = make_case(seed=24, capacity=2, slots=[1, 0], rays=80)
    box_cube = np.array([[0.1, 0.3, 0.2, 0.9, 0.6, 0.7], [0.0, 0.0, 0.4, 1.0, 1.0, 0.55]])
    kernels = build_kernels(SPEC, ti.f64, render_samples=24)
    device = upload(params, ti.f64)
    args = (*(device[name] for name in PARAM_ORDER), as_ndarray(slots, ti.i32),
            as_ndarray(rays["ray_origin"], ti.f64), as_ndarray(rays["ray_dir"], ti.f64))
    rgb, depth, mask = kernels.render(*args, box_cube=as_ndarray(box_cube, ti.f64))
    expected = training.render(SPEC, params, slots, rays["ray_origin"], rays["ray_dir"], 24, box_cube)
    for actual, reference in zip((rgb, depth, mask), expected):
        assert relative_error(actual.to_numpy(), reference) < 1e-5
    whole_cube = training.render(SPEC, params, slots, rays["ray_origin"], rays["ray_dir"], 24)
    in_cube_only = (whole_cube[2] > 0) & (expected[2] == 0)
    assert in_cube_only.sum() > 5  # rays through the cube that miss the sub-box render nothing
    assert np.all(mask.to_numpy()[in_cube_only] == 0.0)
    # the samples of the other rays stay in the sub-box: every weighted depth lies in its slab
    origin_cube = np.einsum("bij,brj->bri", params["world_to_cube"][slots][:, :, :3], rays["ray_origin"]) \
        + params["world_to_cube"][slots][:, None, :, 3]
    dir_cube = np.einsum("bij,brj->bri", params["world_to_cube"][slots][:, :, :3], rays["ray_dir"])
    hit = expected[2] > 1e-6
    x = origin_cube + (expected[1] / np.where(hit, expected[2], 1.0))[..., None] * dir_cube
    lower, upper = box_cube[:, None, :3], box_cube[:, None, 3:]
    assert np.all(((x >= lower - 1e-9) & (x <= upper + 1e-9)).all(axis=-1)[hit])
    with pytest.raises(ValueError, match="box_cube"):
        kernels.render(*args, box_cube=as_ndarray(box_cube[:1], ti.f64))


def test_sample_count_is_a_compile_time_parameter():
    params, slots, rays = make_case(seed=22, capacity=1, slots=[0], rays=30, faces=False)
    device = upload(params, ti.f64)
    args = (*(device[name] for name in PARAM_ORDER), as_ndarray(slots, ti.i32),
            as_ndarray(rays["ray_origin"], ti.f64), as_ndarray(rays["ray_dir"], ti.f64))
    coarse = build_kernels(SPEC, ti.f64, render_samples=7).render(*args)[1].to_numpy()
    expected = training.render(SPEC, params, slots, rays["ray_origin"], rays["ray_dir"], 7)[1]
    assert relative_error(coarse, expected) < 1e-5
    fine = build_kernels(SPEC, ti.f64, render_samples=24).render(*args)[1].to_numpy()
    assert relative_error(fine, coarse) > 1e-4  # really a different sampling


def test_render_image_matches_reference_rays():
    params, _, _ = make_case(seed=23, capacity=2, slots=[0], rays=1, faces=False)
    slot = 1
    kernels = build_kernels(SPEC, ti.f64, render_samples=24)
    device = upload(params, ti.f64)
    # camera 2.5 m from the box centre looking at it (OpenCV axes: z forward, y down)
    centre = np.linalg.solve(params["world_to_cube"][slot][:, :3], 0.5 - params["world_to_cube"][slot][:, 3])
    eye = centre + np.array([0.4, -0.6, -2.5])
    forward = (centre - eye) / np.linalg.norm(centre - eye)
    right = np.cross(forward, [0.0, -1.0, 0.0])
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    T_wc = np.eye(4)
    T_wc[:3, :3] = np.stack([right, down, forward], axis=1)
    T_wc[:3, 3] = eye
    width, height, fx, fy, cx, cy = 20, 14, 18.0, 18.0, 9.5, 6.5
    rgb, depth, mask = render_image(kernels, *(device[name] for name in PARAM_ORDER), slot, T_wc,
                                    fx, fy, cx, cy, width, height)
    u, v = np.meshgrid(np.arange(width), np.arange(height))
    dirs = np.stack([(u - cx) / fx, (v - cy) / fy, np.ones_like(u, dtype=float)], -1).reshape(1, -1, 3) @ T_wc[:3, :3].T
    origins = np.broadcast_to(eye, dirs.shape)
    expected = training.render(SPEC, params, np.array([slot]), origins, dirs, 24)
    assert rgb.shape == (height, width, 3) and depth.shape == (height, width)
    assert relative_error(rgb.reshape(1, -1, 3), expected[0]) < 1e-5
    assert relative_error(depth.reshape(1, -1), expected[1]) < 1e-5
    assert relative_error(mask.reshape(1, -1), expected[2]) < 1e-5
    assert 0.05 < np.mean(mask > 0) < 0.95  # the box covers part of the image
    with pytest.raises(ValueError, match="T_wc"):
        render_image(kernels, *(device[name] for name in PARAM_ORDER), slot, np.eye(3), fx, fy, cx, cy, 4, 4)
