"""Atomic output files: a reader never sees a half-written file, a killed run never leaves one.

scenes/ may not import engine, so this is scenes' own copy of the temp-file + os.replace idea.
"""
from __future__ import annotations

import contextlib
import json
import os
import tempfile
from pathlib import Path
from typing import Any, Iterator

import imageio.v3 as iio
import numpy as np
import trimesh


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike) -> Iterator[Path]:
    """Yield a temporary path beside `path` (same suffix); rename it onto `path` on success."""
    target = Path(path)
    target.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp_name = tempfile.mkstemp(prefix=f".{target.name}.", suffix=target.suffix or ".tmp", dir=target.parent)
    os.close(fd)
    tmp = Path(tmp_name)
    try:
        yield tmp
        os.replace(tmp, target)
    finally:
        if tmp.exists():
            tmp.unlink()


def write_bytes(path: str | os.PathLike, data: bytes) -> None:
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)


def write_text(path: str | os.PathLike, text: str) -> None:
    write_bytes(path, text.encode("utf-8"))


def write_json(path: str | os.PathLike, obj: Any) -> None:
    write_text(path, json.dumps(obj, indent=2) + "\n")


def encode_png(image: np.ndarray) -> bytes:
    """PNG bytes of a uint8 (H,W[,3]) or uint16 (H,W) image; fixed compression so bytes are reproducible."""
    if image.dtype not in (np.uint8, np.uint16):
        raise TypeError(f"PNG images must be uint8 or uint16, got {image.dtype}")
    return iio.imwrite("<bytes>", np.ascontiguousarray(image), extension=".png", compress_level=1)


def write_png(path: str | os.PathLike, image: np.ndarray) -> None:
    write_bytes(path, encode_png(image))


def write_ply(path: str | os.PathLike, mesh: trimesh.Trimesh) -> None:
    """Binary little-endian PLY of vertices and faces (no colours, no timestamps: byte-reproducible)."""
    write_bytes(path, trimesh.exchange.ply.export_ply(mesh, encoding="binary", include_attributes=False))


def read_png(path: str | os.PathLike) -> np.ndarray:
    return iio.imread(path)
