"""The float64 compositing reference on its own: the depths each sample's weight stands for, and
the bias of the rendered depth at a surface, the reason for `model.rendered_depth`."""
import numpy as np
import pytest

from kernels.reference import rendering

SIGMA = 0.05 / 3.0
"""The sampler's Gaussian around the measured depth (sampling.surface_band_m = 3 sigma)."""


def test_sample_depths_are_the_samples_or_the_midpoints_with_the_previous_sample():
    t = np.array([[1.0, 2.0, 4.0, 4.5]])
    np.testing.assert_array_equal(rendering.sample_depths(t, "sample"), t)
    np.testing.assert_array_equal(rendering.sample_depths(t, "midpoint"), [[1.0, 1.5, 3.0, 4.25]])
    near, far = np.array([1.0]), np.array([3.0])
    np.testing.assert_allclose(rendering.uniform_sample_depths(near, far, 4, "midpoint"), [[1.0, 1.5, 2.0, 2.5]])
    np.testing.assert_allclose(rendering.uniform_sample_depths(near, far, 4, "sample"), [[1.25, 1.75, 2.25, 2.75]])
    with pytest.raises(ValueError, match="rendered_depth"):
        rendering.sample_depths(t, "centre")


def test_midpoint_depth_is_unbiased_where_occupancy_steps_and_the_paper_overshoots():
    """Occupancy 0 before a surface at D and 1 from it, samples drawn as the sampler draws them (13
    from N(D, sigma), one uniform in front): the paper's depth ends past the surface (the first
    sample behind it), the midpoint's is centred on it."""
    rng = np.random.default_rng(0)
    rays, surface = 20000, 1.0
    t = np.sort(np.concatenate([rng.uniform(0.3, surface - 3 * SIGMA, (rays, 1)),
                                surface + SIGMA * rng.normal(size=(rays, 13))], axis=1), axis=1)
    occupancy = (t >= surface).astype(np.float64)
    rgb = np.zeros(t.shape + (3,))
    errors = {}
    for mode in ("sample", "midpoint"):
        _, depth, mask, _, _ = rendering.composite(occupancy, rgb, rendering.sample_depths(t, mode))
        errors[mode] = np.median((depth - surface)[mask > 0]) / SIGMA
    assert errors["sample"] > 0.08, errors
    assert abs(errors["midpoint"]) < 0.02, errors
