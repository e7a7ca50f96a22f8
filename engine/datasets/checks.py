"""Up-front input checks: a bad frame is reported before the run starts, not hours into it.

`check_inputs(sequence, frames, mode)`, called by engine.run before anything is written:

- intrinsics plausible: fx, fy positive and below 100 image widths, the principal point inside
  the image;
- mode 'headers' (default): every frame's image files opened without decoding the pixels (PIL
  reads only the header): present, the expected size, the expected pixel type (8-bit colour,
  16-bit depth, single-channel labels), and a PNG's IEND chunk / a JPEG's end marker is among its
  last bytes (a truncated file has none); cheap (milliseconds per frame);
- mode 'full': every frame decoded and run through every check of the reader (instance/class
  consistency included): `Sequence.validate()` for the frames used;
- every mode but 'none': a few frames' depth decoded: all-zero depth or a median depth outside
  0.01–100 m (a depth scale off by 1000) is an error naming depth_scale.

Everything raises `DatasetError` naming the file and frame.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
from PIL import Image

from engine.datasets.errors import DatasetError
from engine.datasets.images import read_depth

CHECK_MODES = ("headers", "full", "none")
PLAUSIBLE_DEPTH_M = (0.01, 100.0)
"""Median valid depth of a frame outside this range (metres) means a wrong depth scale."""
DEPTH_SAMPLES = 3
"""Frames whose depth is decoded to check the depth scale (first, middle, last)."""
_PNG_END = b"\x00\x00\x00\x00IEND\xaeB`\x82"
_JPEG_END = b"\xff\xd9"
_SINGLE_CHANNEL = {"1", "L", "P", "I", "I;16", "I;16B", "I;16L", "I;16N", "F"}
_DEPTH_MODES = {"I;16", "I;16B", "I;16L", "I;16N", "I"}
"""Pillow's modes of a 16-bit grayscale PNG (older Pillow opens it as 'I'; the reader checks the rest)."""
_END_WINDOW = 1024
"""The end marker must lie in a file's last bytes (some writers append a little after it)."""


def check_intrinsics(sequence) -> None:
    K = sequence.intrinsics
    where = sequence.path / "scene.json" if (sequence.path / "scene.json").is_file() else sequence.path
    width, height = K.width, K.height
    for name, value in (("fx", K.fx), ("fy", K.fy)):
        if not (np.isfinite(value) and value > 0) or (width is not None and value > 100 * width):
            raise DatasetError(where, None, f"intrinsics {name} = {value:g} pixels is implausible for a "
                                            f"{width}-pixel-wide image")
    if width is None:
        return
    for name, value, side in (("cx", K.cx, width), ("cy", K.cy, height)):
        if not (np.isfinite(value) and -0.5 <= value <= side - 0.5):
            raise DatasetError(where, None, f"intrinsics {name} = {value:g} pixels lies outside the "
                                            f"{width}x{height} image (expected 0..{side - 1})")


def _check_header(kind: str, path: Path, frame: int, shape: tuple[int, int] | None) -> None:
    if not path.is_file():
        raise DatasetError(path, frame, f"{kind} image: file not found")
    try:
        with Image.open(path) as image:
            mode, (width, height), image_format = image.mode, image.size, image.format
    except Exception as error:  # pillow raises several types for unreadable headers
        raise DatasetError(path, frame, f"{kind} image: cannot read the header ({type(error).__name__}: "
                                        f"{error})") from None
    if shape is not None and (height, width) != tuple(shape):
        raise DatasetError(path, frame, f"{kind} image is {width}x{height} (WxH), expected {shape[1]}x{shape[0]}")
    if kind == "colour" and mode in _SINGLE_CHANNEL - {"P"}:  # a palette image decodes to RGB
        raise DatasetError(path, frame, f"colour image is single-channel (mode {mode}); expected 8-bit RGB")
    if kind == "depth" and mode not in _DEPTH_MODES:
        pixel = "8-bit" if mode in ("L", "P", "1") else f"mode {mode}"
        raise DatasetError(path, frame, f"depth image is {pixel}; expected a 16-bit unsigned PNG")
    if kind in ("instance", "class") and mode not in _SINGLE_CHANNEL - {"F"}:
        raise DatasetError(path, frame, f"{kind} image has mode {mode}; expected single-channel 8/16-bit ids")
    end = _PNG_END if image_format == "PNG" else _JPEG_END if image_format == "JPEG" else None
    if end is not None:
        with open(path, "rb") as handle:
            handle.seek(max(0, path.stat().st_size - _END_WINDOW))
            if end not in handle.read():
                raise DatasetError(path, frame, f"{kind} image is truncated (no {image_format} end marker)")


def check_headers(sequence, frames: int) -> int:
    """Header check of every image of the first `frames` frames; the number of files checked."""
    checked = 0
    for position in range(frames):
        frame = sequence.frame_ids[position]
        for kind, path, shape in sequence.image_files(position):
            _check_header(kind, Path(path), frame, shape)
            checked += 1
    return checked


def check_depth_scale(sequence, frames: int) -> None:
    positions = sorted({0, frames // 2, frames - 1})[:DEPTH_SAMPLES]
    medians = {}
    depth_files = {}
    for position in positions:
        files = {kind: path for kind, path, _ in sequence.image_files(position)}
        if "depth" not in files:
            return
        frame = sequence.frame_ids[position]
        depth = read_depth(Path(files["depth"]), frame, sequence.depth_scale)
        depth_files[frame] = files["depth"]
        valid = depth[depth > 0]
        if valid.size:
            medians[frame] = float(np.median(valid))
    if not medians:
        raise DatasetError(depth_files[sequence.frame_ids[positions[0]]], None,
                           f"depth is 0 (invalid) at every pixel of frames {sorted(depth_files)}; nothing can "
                           f"be reconstructed")
    low, high = PLAUSIBLE_DEPTH_M
    for frame, median in medians.items():
        if not low <= median <= high:
            raise DatasetError(depth_files[frame], frame,
                               f"median depth {median:.4g} m is implausible (expected {low:g}-{high:g} m): is "
                               f"depth_scale {sequence.depth_scale:g} (PNG value per metre) right?")


def check_inputs(sequence, frames: int, mode: str = "headers") -> None:
    """Check the first `frames` frames of `sequence` as `mode` says (module docstring)."""
    if mode not in CHECK_MODES:
        raise ValueError(f"check mode must be one of {CHECK_MODES}, got {mode!r}")
    if mode == "none":
        return
    check_intrinsics(sequence)
    if mode == "full":
        for position in range(frames):
            sequence[position]
    else:
        check_headers(sequence, frames)
    check_depth_scale(sequence, frames)
