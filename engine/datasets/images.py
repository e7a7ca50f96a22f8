"""Image files -> engine arrays, with every malformed case turned into a `DatasetError`.

All reads go through imageio v3's pillow plugin: it keeps 16-bit grayscale PNGs as uint16
(checked with pillow 13), decodes by content, and is the same path for PNG and JPEG.
"""
from __future__ import annotations

from pathlib import Path

import imageio.v3 as iio
import numpy as np

from engine.datasets.errors import DatasetError


def _size_text(shape: tuple[int, ...]) -> str:
    return f"{shape[1]}x{shape[0]}"


def read_image(path: Path, frame: int | None) -> np.ndarray:
    """The decoded pixel array of an image file, untouched."""
    if not path.is_file():
        raise DatasetError(path, frame, "file not found")
    try:
        return np.asarray(iio.imread(path, plugin="pillow"))
    except Exception as error:  # imageio/pillow raise OSError, ValueError, SyntaxError, ... by format
        raise DatasetError(path, frame, f"cannot read image ({type(error).__name__}: {error})") from error


def image_size(path: Path, frame: int | None) -> tuple[int, int]:
    """(height, width) of an image file from its header, without decoding the pixels."""
    if not path.is_file():
        raise DatasetError(path, frame, "file not found")
    try:
        shape = iio.improps(path, plugin="pillow").shape
    except Exception as error:
        raise DatasetError(path, frame, f"cannot read image header ({type(error).__name__}: {error})") from error
    return int(shape[0]), int(shape[1])


def _check_shape(path: Path, frame: int | None, array: np.ndarray, shape: tuple[int, int] | None, what: str) -> None:
    if shape is not None and array.shape[:2] != tuple(shape):
        raise DatasetError(path, frame,
                           f"{what} image is {_size_text(array.shape)} (WxH), expected {_size_text(shape)}")


def rgb_to_float(path: Path, frame: int | None, pixels: np.ndarray, shape: tuple[int, int] | None = None) -> np.ndarray:
    """8-bit RGB (or RGBA, whose alpha is dropped) -> float32 [H, W, 3] in [0, 1]."""
    if pixels.ndim != 3 or pixels.shape[2] not in (3, 4):
        raise DatasetError(path, frame, f"colour image must be RGB [H, W, 3], got array of shape {pixels.shape}")
    if pixels.dtype != np.uint8:
        raise DatasetError(path, frame, f"colour image must be 8-bit, got {pixels.dtype}")
    _check_shape(path, frame, pixels, shape, "colour")
    return pixels[..., :3].astype(np.float32) / np.float32(255.0)


def read_rgb(path: Path, frame: int | None, shape: tuple[int, int] | None = None) -> np.ndarray:
    """Read an 8-bit RGB/RGBA image as float32 [H, W, 3] in [0, 1]; RGBA alpha is discarded."""
    return rgb_to_float(path, frame, read_image(path, frame), shape)


def read_depth(path: Path, frame: int | None, depth_scale: float, shape: tuple[int, int] | None = None) -> np.ndarray:
    """Read a uint16 depth PNG (value = metres * depth_scale, 0 = invalid) as float32 metres."""
    pixels = read_image(path, frame)
    if pixels.ndim != 2:
        raise DatasetError(path, frame, f"depth image must be single-channel, got array of shape {pixels.shape}")
    if pixels.dtype != np.uint16:
        kind = "8-bit" if pixels.dtype == np.uint8 else f"{pixels.dtype}"
        raise DatasetError(path, frame, f"depth image is {kind}; expected 16-bit unsigned PNG "
                                        f"(value = metres x {depth_scale:g}, 0 = invalid)")
    _check_shape(path, frame, pixels, shape, "depth")
    return (pixels.astype(np.float64) / depth_scale).astype(np.float32)


def label_to_int(path: Path, frame: int | None, pixels: np.ndarray, what: str,
                 shape: tuple[int, int] | None = None) -> np.ndarray:
    """Single-channel 8/16-bit (or 1-bit) label image -> int32."""
    if pixels.ndim != 2:
        raise DatasetError(path, frame, f"{what} image must be single-channel ids, got array of shape {pixels.shape}"
                                        " (colour-coded label images are not supported)")
    if pixels.dtype not in (np.uint8, np.uint16, np.bool_):
        raise DatasetError(path, frame, f"{what} image must hold 8- or 16-bit unsigned ids, got {pixels.dtype}")
    _check_shape(path, frame, pixels, shape, what)
    return pixels.astype(np.int32)


def read_label(path: Path, frame: int | None, what: str, shape: tuple[int, int] | None = None) -> np.ndarray:
    """Read an 8/16-bit single-channel id image (instance or class ids) as int32 [H, W]."""
    return label_to_int(path, frame, read_image(path, frame), what, shape)
