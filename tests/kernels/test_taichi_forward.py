"""Forward numerics of the neural-field kernels vs the float64 numpy reference: embedding, MLPs
(through point queries), compositing, losses and per-object loss terms, in f64 and f32."""
import numpy as np
import pytest
import taichi as ti

from neural_field_cases import MIDPOINT_SPEC, SPEC, make_case, relative_error, rounded, run_train_step, upload
from kernels.reference import encoding, training
from kernels.reference.losses import LossConfig
from kernels.taichi.field import as_ndarray, build_kernels

TOLERANCE = {ti.f64: 1e-5, ti.f32: 1e-3}
DTYPES = [pytest.param(ti.f64, id="f64"), pytest.param(ti.f32, id="f32")]


@pytest.mark.parametrize("dtype", DTYPES)
def test_embedding_matches_reference_including_vertices_and_faces(dtype):
    rng = np.random.default_rng(1)
    grid = rng.normal(size=(2, SPEC.grid_size))
    points = [rng.uniform(0.0, 1.0, size=(300, 3))]
    for n in SPEC.resolutions:  # points on cell borders (vertex coordinates) of every level
        points.append(rng.integers(0, n, size=(40, 3)) / (n - 1))
    points.append(np.array([[0.0, 0.0, 0.0], [1.0, 1.0, 1.0], [1.0, 0.3, 0.0], [0.5, 1.0, 0.25]]))
    points = np.concatenate(points)
    index = rng.integers(0, 2, size=len(points)).astype(np.int32)
    kernels = build_kernels(SPEC, dtype)
    host = rounded({"grid": grid, "points": points}, dtype)
    out = kernels.embed(as_ndarray(host["grid"], dtype), as_ndarray(host["points"], dtype),
                        as_ndarray(index, ti.i32)).to_numpy()
    expected = np.stack([encoding.embedding(SPEC, host["grid"][k], host["points"][i:i + 1])[0]
                         for i, k in enumerate(index)])
    assert relative_error(out, expected) < TOLERANCE[dtype]
    # the vertex value itself comes back at a vertex (guards a wrong corner order or stride)
    n, offset = SPEC.resolutions[1], SPEC.level_offsets[1]
    vertex = np.array([[3, 7, 11]])
    value = host["grid"][0][offset + (11 * n + 7) * n + 3]
    assert encoding.embedding(SPEC, host["grid"][0], vertex / (n - 1))[0, 1] == pytest.approx(value, abs=1e-12)


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("points_are_world", [False, True])
def test_query_matches_reference(dtype, points_are_world):
    params, _, _ = make_case(seed=2, capacity=3, slots=[0, 1], rays=4)
    rng = np.random.default_rng(3)
    if points_are_world:
        points = rng.uniform(-0.8, 0.8, size=(400, 3))
    else:
        points = rng.uniform(-0.1, 1.1, size=(400, 3))
    index = rng.integers(0, 3, size=len(points)).astype(np.int32)
    host = rounded({**params, "points": points}, dtype)
    kernels = build_kernels(SPEC, dtype)
    device = upload(host, dtype)
    occupancy, rgb = kernels.query(*(device[name] for name in
                                     ("grid_shape", "grid_color", "mlp_geometry", "mlp_color", "world_to_cube")),
                                   device["points"], as_ndarray(index, ti.i32), points_are_world)
    expected_occupancy, expected_rgb = training.query(SPEC, host, host["points"], index, points_are_world)
    assert 0.2 < np.mean(expected_occupancy > 0) < 0.95  # both inside and outside points exercised
    assert relative_error(occupancy.to_numpy(), expected_occupancy) < TOLERANCE[dtype]
    assert relative_error(rgb.to_numpy(), expected_rgb) < TOLERANCE[dtype]


@pytest.mark.parametrize("dtype", DTYPES)
def test_train_step_forward_matches_reference(dtype):
    # 3 batch entries on params rows 2, 0, 2 of a capacity-4 container: slots map, shared row
    params, slots, rays = make_case(seed=4, capacity=4, slots=[2, 0, 2], rays=40)
    config = LossConfig(color_weight=4.0, mask_weight=7.0, depth_variance_epsilon=3e-4)
    params, rays = rounded(params, dtype), rounded(rays, dtype)
    kernels = build_kernels(SPEC, dtype)
    terms, rendered, _, _ = run_train_step(kernels, params, slots, rays, config)
    expected_terms, expected, _ = training.training_step(SPEC, params, slots, rays, config, with_gradients=False)
    live = rays["ray_weight"] > 0
    assert (~live).any() and live.any()
    x_cube = training.to_cube(params["world_to_cube"][2],
                              (rays["ray_origin"][0][:, None] + rays["sample_t"][0][..., None]
                               * rays["ray_dir"][0][:, None]).reshape(-1, 3))
    inside = encoding.inside_unit_cube(x_cube)
    assert 0.1 < inside.mean() < 0.9  # samples both inside and outside the box
    for name in ("rgb", "depth", "mask", "variance"):
        assert relative_error(rendered[name][live], expected[name][live]) < TOLERANCE[dtype], name
        assert np.all(rendered[name][~live] == 0.0)  # padding rays are skipped entirely
    assert relative_error(terms, expected_terms) < TOLERANCE[dtype]
    np.testing.assert_allclose(terms[:, 3], terms[:, 0] + 4.0 * terms[:, 1] + 7.0 * terms[:, 2],
                               rtol=TOLERANCE[dtype])


def test_train_step_with_midpoint_depths_matches_reference():
    """model.rendered_depth 'midpoint': the renders, terms and gradients of the reference's
    midpoint compositing, and really other depths than the paper's."""
    params, slots, rays = make_case(seed=7, capacity=3, slots=[2, 0], rays=60)
    kernels = build_kernels(MIDPOINT_SPEC, ti.f64)
    terms, rendered, grads, _ = run_train_step(kernels, params, slots, rays, LossConfig())
    expected_terms, expected, expected_grads = training.training_step(MIDPOINT_SPEC, params, slots, rays, LossConfig())
    live = rays["ray_weight"] > 0
    for name in ("rgb", "depth", "mask", "variance"):
        assert relative_error(rendered[name][live], expected[name][live]) < 1e-5, name
    assert relative_error(terms, expected_terms) < 1e-5
    for name in ("grid_shape", "grid_color", "mlp_geometry", "mlp_color"):
        assert relative_error(grads[name], expected_grads[name]) < 1e-5, name
    _, paper, _ = training.training_step(SPEC, params, slots, rays, LossConfig(), with_gradients=False)
    assert np.array_equal(paper["mask"], expected["mask"])  # only the depths move
    assert relative_error(rendered["depth"][live], paper["depth"][live]) > 1e-3


def test_object_without_rays_has_zero_terms_and_gradients():
    params, slots, rays = make_case(seed=5, capacity=2, slots=[0, 1], rays=16, faces=False)
    rays["ray_weight"][1] = 0.0
    kernels = build_kernels(SPEC, ti.f64)
    terms, _, grads, _ = run_train_step(kernels, params, slots, rays, LossConfig())
    assert np.all(terms[1] == 0.0) and np.all(terms[0] > 0.0)
    for name, grad in grads.items():
        assert np.all(grad[1] == 0.0) and np.any(grad[0] != 0.0), name


def test_wrong_sample_count_is_a_clear_error():
    params, slots, rays = make_case(seed=6, capacity=1, slots=[0], rays=4, faces=False)
    rays["sample_t"] = rays["sample_t"][:, :, :5]
    with pytest.raises(ValueError, match="samples_per_ray"):
        run_train_step(build_kernels(SPEC, ti.f64), params, slots, rays, LossConfig())


def test_bad_inputs_are_clear_errors():
    params, slots, rays = make_case(seed=7, capacity=2, slots=[0, 1], rays=4, faces=False)
    kernels = build_kernels(SPEC, ti.f64)
    with pytest.raises(ValueError, match="slots must index params rows"):
        run_train_step(kernels, params, np.array([0, 2], np.int32), rays, LossConfig())
    bad = dict(rays)
    bad["target_depth"] = bad["target_depth"][:, :3]
    with pytest.raises(ValueError, match="target_depth must have shape"):
        run_train_step(kernels, params, slots, bad, LossConfig())
    with pytest.raises(ValueError, match="must be a f64 ndarray"):
        run_train_step(kernels, {**params}, slots, rays, LossConfig(), grads={
            name: as_ndarray(np.zeros_like(params[name]), ti.f32) for name in
            ("grid_shape", "grid_color", "mlp_geometry", "mlp_color")})


def test_point_queries_of_any_length_match_the_reference_and_reuse_a_few_work_arrays():
    """`query_points` pads each launch to a power of two: calls with many distinct point counts (a
    mesh's vertices, every lattice) match the reference and keep one set of work arrays per
    padded size, not one per count (each set is up to a GB at full chunks)."""
    import types

    from kernels.taichi.field.interface import MIN_QUERY_BUCKET

    params, _, _ = make_case(seed=2, capacity=3, slots=[0, 1], rays=4)
    host = rounded(params, ti.f64)
    kernels = build_kernels(SPEC, ti.f64)
    device = upload({**host, "points": np.zeros((1, 3))}, ti.f64)
    models = types.SimpleNamespace(**{name: device[name] for name in
                                      ("grid_shape", "grid_color", "mlp_geometry", "mlp_color", "world_to_cube")})
    def query_shapes():  # the kernel set is shared with the other tests of the session
        return {key[1] for key in kernels.buffers._arrays if key[0] == "query_occupancy"}

    before = query_shapes()
    rng = np.random.default_rng(5)
    counts = [1, 7, 700, MIN_QUERY_BUCKET, MIN_QUERY_BUCKET + 1, 1500, 2047, 3000]
    for count in counts:
        points = rng.uniform(-0.1, 1.1, size=(count, 3))
        occupancy, rgb = kernels.query_points(models, points, 1, points_are_world=False)
        expected_occupancy, expected_rgb = training.query(SPEC, host, points, np.ones(count, np.int32), False)
        assert occupancy.shape == (count,) and rgb.shape == (count, 3)
        assert relative_error(occupancy, expected_occupancy) < TOLERANCE[ti.f64]
        assert relative_error(rgb, expected_rgb) < TOLERANCE[ti.f64]
    assert query_shapes() - before <= {(MIN_QUERY_BUCKET,), (2 * MIN_QUERY_BUCKET,), (4 * MIN_QUERY_BUCKET,)}
