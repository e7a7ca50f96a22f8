"""Instance ids: 0 is the background, ids are consistent over a whole video and stored as uint16."""
from __future__ import annotations

import numpy as np

BACKGROUND_ID = 0
"""Instance id of everything that is not an object (walls, floor, unannotated pixels)."""
MAX_INSTANCE_ID = 65535
"""Largest instance id: instance images are uint16 PNGs on disk."""


def mask_pixel_counts(instance: np.ndarray) -> dict[int, int]:
    """Pixels per instance id present in a label image, the background excluded."""
    histogram = np.bincount(instance.reshape(-1), minlength=1)
    return {int(i): int(histogram[i]) for i in np.flatnonzero(histogram) if i != BACKGROUND_ID}
