"""Instance ids: 0 is the background, ids are consistent over a whole video and stored as uint16."""
from __future__ import annotations

import numpy as np

BACKGROUND_ID = 0
"""Instance id of everything that is not an object (walls, floor, unannotated pixels)."""
MAX_INSTANCE_ID = 65535
"""Largest instance id: instance images are uint16 PNGs on disk."""


def count_mask_pixels(instance: np.ndarray, min_pixels: int, known=None,
                      min_known_pixels: int | None = None) -> tuple[dict[int, int], np.ndarray]:
    """(pixels per instance id present, background excluded; sorted ids with >= min_pixels).

    known, min_known_pixels: ids for which `min_known_pixels` suffice instead (objects that already
    exist: a partial view may still grow them); `known` is a callable id -> bool."""
    histogram = np.bincount(instance.reshape(-1), minlength=1)
    present = np.flatnonzero(histogram)
    pixel_counts = {int(i): int(histogram[i]) for i in present if i != BACKGROUND_ID}
    low = min_pixels if min_known_pixels is None or known is None else min(min_pixels, min_known_pixels)
    counted = np.array(sorted(i for i, n in pixel_counts.items()
                              if n >= min_pixels or (n >= low and known(i))), dtype=np.int64)
    return pixel_counts, counted
