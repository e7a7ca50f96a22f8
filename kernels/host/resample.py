"""Host-side pieces of re-expressing an object's parameters when its box changes (resampling),
shared by `kernels.taichi.resample` and its reference `kernels.reference.resample` (whose
docstring specifies the rule)."""
from __future__ import annotations

import numpy as np

INSIDE_TOLERANCE_CELLS = 1e-3
"""How far (in cells of the level) outside the old grid a vertex may fall and still count as
inside; absorbs rounding when old and new boxes share a face, so every backend and precision
makes the same inside/outside decision."""

GRID_CHANNELS = ("grid_shape", "grid_color")
MOMENT_CHANNELS = ("adam_m_grid_shape", "adam_v_grid_shape", "adam_m_grid_color", "adam_v_grid_color")


def relative_transform(old_world_to_cube: np.ndarray, new_world_to_cube: np.ndarray):
    """(M [3, 3], t [3]) with x_old_cube = M x_new_cube + t, from two 3x4 maps [A | b].

    Equal A give M = I exactly (not up to rounding), so an unchanged or translated box keeps
    vertex-aligned samples exact.
    """
    old = np.asarray(old_world_to_cube, np.float64)
    new = np.asarray(new_world_to_cube, np.float64)
    a_old, b_old, a_new, b_new = old[:, :3], old[:, 3], new[:, :3], new[:, 3]
    if np.array_equal(a_old, a_new):
        linear = np.eye(3)
    else:
        linear = a_old @ np.linalg.inv(a_new)
    return linear, b_old - linear @ b_new


def reframe(frame: np.ndarray, old_world_to_cube: np.ndarray, new_world_to_cube: np.ndarray) -> np.ndarray:
    """The frame [12] giving every world point the encoding coordinates u it had before the box
    moved from `old_world_to_cube` to `new_world_to_cube` ([3, 4] each)."""
    def homogeneous(affine):
        return np.vstack([np.asarray(affine, np.float64).reshape(3, 4), [0.0, 0.0, 0.0, 1.0]])

    cube_to_u = homogeneous(frame) @ homogeneous(old_world_to_cube) @ np.linalg.inv(homogeneous(new_world_to_cube))
    return cube_to_u[:3].ravel()
