"""Renders of a trained object model as RGB-D + mask images (library clouds, keyframe synthesis)."""
import numpy as np

from kernels.common.camera import Intrinsics
from kernels.taichi.field import render_image


def render_model(kernels, models, slot: int, T_wc: np.ndarray, intrinsics: Intrinsics, min_opacity: float = 0.5,
                 window=None, box_cube=None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(rgb float32 [h, w, 3], planar depth float32 [h, w], seen bool [h, w]) of model row `slot`.

    The render accumulates weight x colour and weight x depth, so both are divided by the opacity;
    pixels below `min_opacity` are not the object (rgb and depth 0). window (u0, v0, u1, v1): only
    those pixels; box_cube: only that part of the cube, the object's box
    (kernels.taichi.field.render_image)."""
    rgb, depth, opacity = render_image(kernels, models.grid_shape, models.grid_color, models.mlp_geometry,
                                       models.mlp_color, models.world_to_cube, slot, T_wc, intrinsics.fx,
                                       intrinsics.fy, intrinsics.cx, intrinsics.cy, intrinsics.width,
                                       intrinsics.height, window=window, box_cube=box_cube)
    seen = opacity >= min_opacity
    safe = np.where(seen, opacity, 1.0)
    colour = np.where(seen[..., None], np.clip(rgb / safe[..., None], 0, 1), 0).astype(np.float32)
    return colour, np.where(seen, depth / safe, 0.0).astype(np.float32), seen
