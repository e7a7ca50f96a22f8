"""Depth and mask clean-up for noisy sensors (supplementary, ScanNet and real-world sequences)."""
import numpy as np
from scipy import ndimage

from engine.config import PreprocessConfig


def background_by_class(instance: np.ndarray, semantic: np.ndarray | None, background_classes) -> np.ndarray:
    """`instance` with every instance whose (majority) class is a background class relabelled 0:
    vMAP's Replica labels give floor and walls instance ids, and the class decides they are
    background. Unchanged (the same array) when there is nothing to relabel."""
    if semantic is None or not background_classes:
        return instance
    background_classes = np.fromiter((int(c) for c in background_classes), np.int64)
    relabelled = None
    for instance_id in np.unique(instance):
        if instance_id == 0:
            continue
        mask = instance == instance_id
        if np.isin(np.bincount(semantic[mask].astype(np.int64)).argmax(), background_classes):
            if relabelled is None:
                relabelled = instance.copy()
            relabelled[mask] = 0
    return instance if relabelled is None else relabelled


def clean_frame(depth: np.ndarray, instance: np.ndarray, config: PreprocessConfig):
    """Return (depth, instance) with outlier depths of each object zeroed and masks eroded.

    Each filter runs per object and only touches that object's pixels; the background (id 0) is
    left as it is. Erosion relabels removed pixels as background so they stop supervising the
    object's mask term, and zeroes their depth so they stop growing its box.
    """
    if not (config.depth_sigma_filter or config.depth_histogram_filter or config.mask_erosion_px > 0):
        return depth, instance
    depth = depth.copy()
    instance = instance.copy()
    ids = np.unique(instance)
    ids = ids[ids > 0]
    if config.mask_erosion_px > 0:
        structure = ndimage.generate_binary_structure(2, 1)
        for object_id in ids:
            mask = instance == object_id
            kept = ndimage.binary_erosion(mask, structure, iterations=config.mask_erosion_px)
            removed = mask & ~kept
            instance[removed] = 0
            depth[removed] = 0.0
    for object_id in ids:
        mask = (instance == object_id) & (depth > 0)
        values = depth[mask]
        if values.size == 0:
            continue
        keep = np.ones(values.shape, bool)
        if config.depth_sigma_filter:
            mean, std = values.mean(), values.std()
            keep &= np.abs(values - mean) <= config.depth_sigma_alpha * std
        if config.depth_histogram_filter:
            edges = np.linspace(0.0, config.histogram_max_depth_m, config.histogram_bins + 1)
            bins = np.clip(np.digitize(values, edges) - 1, 0, config.histogram_bins - 1)
            counts = np.bincount(bins, minlength=config.histogram_bins)
            keep &= counts[bins] >= config.histogram_min_frac * values.size
        rows, cols = np.nonzero(mask)
        depth[rows[~keep], cols[~keep]] = 0.0
    return depth, instance
