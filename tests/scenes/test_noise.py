"""Sensor noise models do what NoiseConfig documents (on synthetic images, seeded)."""
import dataclasses

import numpy as np
import pytest

from scenes.noise import NoiseConfig, apply_depth_noise, apply_mask_noise, edge_band

K = {"fx": 100.0, "fy": 100.0, "cx": 63.5, "cy": 47.5}


def step_depth():
    """A fronto-parallel plane at 1 m with a box at 0.6 m in the middle and 4 m far wall on the right."""
    depth = np.full((96, 128), 1.0)
    depth[30:60, 40:80] = 0.6
    depth[:, 110:] = 4.0
    return depth.astype(np.float32)


def test_defaults_are_off_and_change_nothing():
    config = NoiseConfig()
    assert not config.enabled and not config.depth_enabled and not config.mask_enabled
    depth = step_depth()
    np.testing.assert_array_equal(apply_depth_noise(depth, K, config, np.random.default_rng(0)), depth)
    labels = np.zeros((96, 128), np.uint16)
    labels[30:60, 40:80] = 3
    np.testing.assert_array_equal(apply_mask_noise(labels, config, np.random.default_rng(0), np.array([3])), labels)


def test_depth_noise_std_follows_a_plus_b_z_squared():
    config = NoiseConfig(depth_sigma_a=0.002, depth_sigma_b=0.004)
    for z in (0.5, 2.0, 5.0):
        depth = np.full((200, 200), z, np.float32)
        noisy = apply_depth_noise(depth, K, config, np.random.default_rng(1))
        assert np.std(noisy - depth) == pytest.approx(0.002 + 0.004 * z * z, rel=0.03)
        assert abs(np.mean(noisy - depth)) < 0.1 * (0.002 + 0.004 * z * z)


def test_edge_dropout_only_removes_depth_along_discontinuities():
    depth = step_depth()
    config = NoiseConfig(edge_dropout=1.0, edge_width=2)
    noisy = apply_depth_noise(depth, K, config, np.random.default_rng(0))
    dropped = (noisy == 0) & (depth > 0)
    band = edge_band(depth, config.edge_threshold, config.edge_width)
    assert dropped.any() and np.all(band[dropped])
    assert np.all(dropped == band)  # probability 1: the whole band
    assert noisy[5, 5] == depth[5, 5] and noisy[45, 60] == depth[45, 60]  # interiors untouched
    assert np.all(noisy[0, :100] > 0) and np.all(noisy[:, 0] > 0)  # the image border is no depth edge
    half = apply_depth_noise(depth, K, dataclasses.replace(config, edge_dropout=0.5), np.random.default_rng(0))
    assert 0.3 < ((half == 0) & band).sum() / band.sum() < 0.7


def test_grazing_angle_dropout_hits_oblique_surfaces_only():
    h, w = 96, 128
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    # a floor-like plane y = 0.5 m below the camera: depth z = 0.5 fy / (v - cy), grazing near the horizon
    with np.errstate(divide="ignore"):
        depth = np.where(v > K["cy"] + 1, 0.5 * K["fy"] / (v - K["cy"]), 0.0).astype(np.float32)
    noisy = apply_depth_noise(depth, K, NoiseConfig(grazing_angle_deg=75.0), np.random.default_rng(0))
    x, y = (u - K["cx"]) / K["fx"], (v - K["cy"]) / K["fy"]
    angle = np.degrees(np.arccos(np.abs(y) / np.sqrt(x * x + y * y + 1)))  # ray vs the floor normal (0, 1, 0)
    dropped = (noisy == 0) & (depth > 0)
    assert dropped.any()
    assert np.all(angle[dropped] > 74.9)
    interior = (depth > 0) & (v > K["cy"] + 3) & (v < h - 2) & (u > 1) & (u < w - 2)
    assert np.all(dropped[interior & (angle > 75.1)])
    assert noisy[h - 3, w // 2] == depth[h - 3, w // 2]  # steep view of the floor keeps its depth


def test_mask_noise_acts_near_boundaries_and_adds_blobs():
    labels = np.zeros((96, 128), np.uint16)
    labels[30:60, 40:80] = 3
    labels[10:25, 90:120] = 5
    boundary_only = NoiseConfig(mask_boundary_flip=0.5)
    noisy = apply_mask_noise(labels, boundary_only, np.random.default_rng(0), np.array([3, 5]))
    changed = noisy != labels
    assert changed.any()
    near = np.zeros_like(changed)
    for dy, dx in ((0, 1), (0, -1), (1, 0), (-1, 0)):
        near |= np.roll(labels, (dy, dx), axis=(0, 1)) != labels
    assert np.all(near[changed])
    grown = apply_mask_noise(labels, NoiseConfig(mask_morph_px=3), np.random.default_rng(2), np.array([3, 5]))
    assert (grown != labels).any()
    for label in (3, 5):  # each mask eroded or dilated by at most 3 px: changes stay within 3 px of its edge
        diff = (grown == label) != (labels == label)
        ys, xs = np.nonzero(diff)
        inside_box = (labels == label)
        if len(ys):
            rows, cols = np.nonzero(inside_box)
            assert ys.min() >= rows.min() - 3 and ys.max() <= rows.max() + 3
    blobs = apply_mask_noise(np.zeros((96, 128), np.uint16), NoiseConfig(blob_rate=5.0), np.random.default_rng(0),
                             np.array([7]))
    assert set(np.unique(blobs)) == {0, 7}


def test_bad_noise_values_are_rejected():
    with pytest.raises(ValueError, match="edge_dropout"):
        NoiseConfig(edge_dropout=1.5).validate()
    with pytest.raises(ValueError, match="grazing_angle_deg"):
        NoiseConfig(grazing_angle_deg=0).validate()
