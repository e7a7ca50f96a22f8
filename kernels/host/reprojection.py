"""Reprojection-check settings, result type and input check shared by `kernels.warp.reprojection`
and its float64 twin `kernels.reference.reprojection` (whose docstring specifies the check)."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

DEPTH_TOLERANCE = 0.02
MASK_WINDOW = 1


@dataclass(frozen=True)
class ReprojectionResult:
    """Agreement of a point cloud with one frame."""

    in_mask: float
    """Fraction of points projecting into the object's mask (window-tolerant); NaN without points."""
    not_in_front: float
    """Fraction of points not in front of the measured depth by more than the tolerance."""
    points: int
    """Number of points checked."""


def check_labels(point_labels, count: int) -> np.ndarray:
    labels = np.asarray(point_labels)
    if labels.shape != (count,) or not np.issubdtype(labels.dtype, np.integer):
        raise ValueError(f"point_labels: expected [{count}] integers, got shape {labels.shape} {labels.dtype}")
    return np.ascontiguousarray(labels, dtype=np.int32)
