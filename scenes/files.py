"""Dataset files of the generator: PNG, PLY and textured OBJ writers, byte-reproducible and atomic
(`kernels.common.atomic_io`, the project's one atomic writer)."""
from __future__ import annotations

import os
from pathlib import Path

import imageio.v3 as iio
import numpy as np
import trimesh

from kernels.common.atomic_io import write_bytes, write_text


PNG_COMPRESS_LEVEL = 6
"""zlib level of every PNG: zlib's default; measured on smoke frames, depth PNGs are 40 % and RGB 15 %
smaller than at level 1 for about the same encoding time (level 9 is 4-8x slower for 5-15 % more)."""
OBJ_VERTEX_DIGITS, OBJ_UV_DIGITS = 9, 10
"""Significant digits of OBJ coordinates: 9 keep positions of a room-sized scene to better than
10 nm (float64's 17 would double the file for nothing a 0.1 mm-scale metric can see), 10 keep UVs
to 1e-10."""


def encode_png(image: np.ndarray) -> bytes:
    """PNG bytes of a uint8 (H,W[,3]) or uint16 (H,W) image; fixed compression so bytes are reproducible."""
    if image.dtype not in (np.uint8, np.uint16):
        raise TypeError(f"PNG images must be uint8 or uint16, got {image.dtype}")
    return iio.imwrite("<bytes>", np.ascontiguousarray(image), extension=".png", compress_level=PNG_COMPRESS_LEVEL)


def write_png(path: str | os.PathLike, image: np.ndarray) -> None:
    write_bytes(path, encode_png(image))


def write_ply(path: str | os.PathLike, mesh: trimesh.Trimesh) -> None:
    """Binary little-endian PLY of vertices and faces (no colours, no timestamps: byte-reproducible)."""
    write_bytes(path, trimesh.exchange.ply.export_ply(mesh, encoding="binary", include_attributes=False))


def write_textured_obj(path: str | os.PathLike, vertices: np.ndarray, faces: np.ndarray, uv: np.ndarray,
                       texture: np.ndarray) -> None:
    """`<stem>.obj` + `<stem>.mtl` + `<stem>.png` beside each other: a mesh with one UV per vertex
    (OBJ convention, v = 0 at the image bottom) and its texture, as trimesh and most tools load it.

    Written by hand, not through trimesh's exporter, so the bytes depend on the inputs only (its
    material and texture file names would be shared between objects of one folder). Vertex order
    and count are kept (seam duplicates stay), so index i of the file is vertex i of the input.
    """
    obj_path = Path(path)
    if obj_path.suffix != ".obj":
        raise ValueError(f"{obj_path}: a textured mesh is written as .obj, got suffix {obj_path.suffix!r}")
    vertices, faces, uv = np.asarray(vertices, np.float64), np.asarray(faces, np.int64), np.asarray(uv, np.float64)
    if vertices.ndim != 2 or vertices.shape[1] != 3 or uv.shape != (len(vertices), 2):
        raise ValueError(f"{obj_path}: need vertices [V, 3] and uv [V, 2], got {vertices.shape} and {uv.shape}")
    if faces.ndim != 2 or faces.shape[1] != 3 or len(faces) == 0 or faces.min() < 0 or faces.max() >= len(vertices):
        raise ValueError(f"{obj_path}: faces must be [F >= 1, 3] indices into the {len(vertices)} vertices")
    texture = np.asarray(texture)
    if texture.dtype != np.uint8 or texture.ndim != 3 or texture.shape[2] != 3:
        raise ValueError(f"{obj_path}: texture must be uint8 [H, W, 3], got {texture.dtype} {texture.shape}")
    stem = obj_path.stem
    material = f"material_{stem}"
    lines = [f"# {stem}: metres, object frame; texture {stem}.png", f"mtllib {stem}.mtl", f"usemtl {material}"]
    v, t = OBJ_VERTEX_DIGITS, OBJ_UV_DIGITS
    lines += [f"v {x:.{v}g} {y:.{v}g} {z:.{v}g}" for x, y, z in vertices]
    lines += [f"vt {a:.{t}g} {b:.{t}g}" for a, b in uv]
    lines += [f"f {a}/{a} {b}/{b} {c}/{c}" for a, b, c in faces + 1]  # OBJ indices start at 1
    mtl = f"newmtl {material}\nKa 1 1 1\nKd 1 1 1\nKs 0 0 0\nd 1\nillum 1\nmap_Kd {stem}.png\n"
    # texture first: a reader that sees the .obj finds its material and image complete
    write_png(obj_path.with_suffix(".png"), np.ascontiguousarray(texture))
    write_text(obj_path.with_suffix(".mtl"), mtl)
    write_text(obj_path, "\n".join(lines) + "\n")

