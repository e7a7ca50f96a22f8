"""Weights of the training loss and the columns of its per-object terms (the kernels' runtime
arguments; the loss itself is specified in `kernels.reference.losses`)."""
from __future__ import annotations

import dataclasses


@dataclasses.dataclass(frozen=True)
class LossConfig:
    """Runtime weights of the training loss (kernel arguments, not compile-time constants)."""

    color_weight: float = 5.0
    """lambda_col: weight of the L1 colour term (paper / vMAP)."""
    mask_weight: float = 10.0
    """lambda_mask: weight of the L1 mask (weight sum) term (paper / vMAP)."""
    depth_variance_epsilon: float = 1e-4
    """eps_v in m^2 added to the rendered depth variance before the square root. Once a ray's
    weight collapses on one sample V -> 0 and 1/sqrt(V) would blow the depth term up; 1e-4 m^2
    floors the normaliser at a 1 cm standard deviation (the near-surface samples' sigma is
    5 cm / 3 = 1.7 cm), so a 1 cm depth error costs at most ~1, the scale of the colour term."""


TERM_NAMES = ("depth", "color", "mask", "total")
"""Columns of the per-object loss terms [K, 4]: weighted ray means of L_depth, L_col, L_mask
(unscaled) and total = depth + lambda_col color + lambda_mask mask."""
