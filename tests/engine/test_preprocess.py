import numpy as np

from engine.config import PreprocessConfig
from engine.preprocess import clean_frame


def _scene(rng):
    depth = np.full((40, 60), 3.0, np.float32)
    instance = np.zeros((40, 60), np.int32)
    instance[10:30, 10:40] = 1
    depth[10:30, 10:40] = rng.normal(1.0, 0.01, (20, 30))
    depth[12, 12] = 5.5  # a far outlier inside the mask
    depth[20, 20] = 0.2  # a near outlier
    return depth, instance


def test_filters_are_off_by_default_and_leave_input_untouched():
    depth, instance = _scene(np.random.default_rng(0))
    out_depth, out_instance = clean_frame(depth, instance, PreprocessConfig())
    assert out_depth is depth and out_instance is instance


def test_sigma_and_histogram_filters_remove_outliers_only_inside_the_object():
    depth, instance = _scene(np.random.default_rng(0))
    for config in (PreprocessConfig(depth_sigma_filter=True), PreprocessConfig(depth_histogram_filter=True)):
        out, _ = clean_frame(depth, instance, config)
        assert out[12, 12] == 0 and out[20, 20] == 0
        assert np.all(out[instance == 0] == 3.0), "background depth is never filtered"
        kept = np.count_nonzero(out[instance == 1])
        assert kept >= 0.8 * np.count_nonzero(instance == 1)


def test_mask_erosion_shrinks_masks_and_drops_their_depth():
    depth, instance = _scene(np.random.default_rng(0))
    out_depth, out_instance = clean_frame(depth, instance, PreprocessConfig(mask_erosion_px=2))
    assert np.count_nonzero(out_instance == 1) == 16 * 26
    assert np.all(out_depth[(instance == 1) & (out_instance == 0)] == 0)
