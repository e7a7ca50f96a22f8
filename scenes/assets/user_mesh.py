"""Users' own meshes (OBJ / PLY / STL / GLB / GLTF / OFF) turned into Assets.

Re-centring convention (the same as procedural assets): after scaling, the mesh is translated so
its axis-aligned bounding box has its bottom face centred at the origin — the object rests on
z = 0 with z up. The mesh is *not* rotated: author it z-up (a y-up GLB needs rotating first).

Colour, in order of preference: ``texture_path`` (an image mapped by the mesh's own UVs), the
file's UVs + texture, its per-vertex or per-face colours (baked into a small palette texture,
one flat colour per face), else a plain light-grey texture.
"""
from __future__ import annotations

import os

import imageio.v3 as iio
import numpy as np
import trimesh

from .asset import Asset, make_trimesh
from .categories import BACKGROUND_CATEGORIES, CATEGORY_CLASS_IDS
from .geometry import place_on_ground

SUPPORTED_SUFFIXES = (".obj", ".ply", ".stl", ".glb", ".gltf", ".off")
_DEFAULT_RGB = (180, 180, 180)
_MAX_UV_TILES = 8  # UVs spanning more texture repeats than this are wrapped instead of baked


def _as_rgb(image, where: str) -> np.ndarray:
    array = np.asarray(image)
    if array.ndim == 2:
        array = np.repeat(array[..., None], 3, axis=2)
    if array.ndim != 3 or array.shape[2] < 3 or array.shape[0] == 0 or array.shape[1] == 0:
        raise ValueError(f"{where}: texture image has unusable shape {array.shape}")
    array = array[..., :3]
    if array.dtype != np.uint8:
        scale = 255.0 if np.issubdtype(array.dtype, np.floating) and array.max() <= 1.0 else 1.0
        if array.dtype == np.uint16:
            scale = 1.0 / 257.0
        array = np.clip(np.round(array.astype(np.float64) * scale), 0, 255).astype(np.uint8)
    return np.ascontiguousarray(array)


def _material_image(material):
    for attribute in ("image", "baseColorTexture"):
        image = getattr(material, attribute, None)
        if image is not None:
            return image
    return None


def _material_colour(material) -> tuple[int, int, int]:
    for attribute in ("main_color", "baseColorFactor", "diffuse"):
        colour = getattr(material, attribute, None)
        if colour is not None:
            colour = np.asarray(colour, float).ravel()[:3]
            return tuple(int(c) for c in (colour * 255 if colour.max() <= 1.0 else colour))
    return _DEFAULT_RGB


def _fit_uv_into_unit_square(uv: np.ndarray, texture: np.ndarray):
    """UVs outside [0, 1] mean a repeating texture: bake the repeats so every UV lies in [0, 1]."""
    lo, hi = np.floor(uv.min(axis=0)), np.ceil(uv.max(axis=0))
    tiles = (hi - lo).astype(int)
    if (uv.min() >= 0.0 and uv.max() <= 1.0) or (tiles <= 0).any():
        return np.clip(uv, 0.0, 1.0), texture
    if (tiles > _MAX_UV_TILES).any():
        return np.mod(uv, 1.0), texture
    tiled = np.tile(texture, (tiles[1], tiles[0], 1))
    return (uv - lo) / tiles, tiled


def _palette_texture(face_rgb: np.ndarray):
    """A texture of flat colour blocks and a per-face-corner UV into them (faces become flat colours)."""
    colours, index = np.unique(face_rgb[:, :3].astype(np.uint8), axis=0, return_inverse=True)
    block = 4
    cols = int(np.ceil(np.sqrt(len(colours))))
    rows = int(np.ceil(len(colours) / cols))
    texture = np.zeros((rows * block, cols * block, 3), np.uint8)
    r, c = np.divmod(np.arange(len(colours)), cols)
    for k in range(len(colours)):
        texture[r[k] * block:(r[k] + 1) * block, c[k] * block:(c[k] + 1) * block] = colours[k]
    u = (c[index.ravel()] * block + 0.5 * block) / texture.shape[1]
    v = 1.0 - (r[index.ravel()] * block + 0.5 * block) / texture.shape[0]
    return np.stack([u, v], axis=1), texture


def load_user_mesh(path, texture_path=None, scale: float = 1.0, category: str = "user") -> Asset:
    """Load a user's mesh file as an Asset (metres after ``scale``; see the module docstring).

    Raises FileNotFoundError for a missing file and ValueError, naming the file, for an unsupported
    suffix, a file that is not a readable triangle mesh, an empty mesh, or a bad texture.
    """
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise FileNotFoundError(f"user mesh {path!r} does not exist")
    suffix = os.path.splitext(path)[1].lower()
    if suffix not in SUPPORTED_SUFFIXES:
        raise ValueError(f"user mesh {path!r}: unsupported format {suffix!r}; use one of {SUPPORTED_SUFFIXES}")
    if category not in CATEGORY_CLASS_IDS or category in BACKGROUND_CATEGORIES:
        raise ValueError(f"user mesh {path!r}: category {category!r} is not an object category")
    if not (np.isfinite(scale) and scale > 0):
        raise ValueError(f"user mesh {path!r}: scale must be a positive number, got {scale}")
    try:
        mesh = trimesh.load(path, force="mesh", process=False)
    except Exception as error:  # trimesh raises many types for malformed files
        raise ValueError(f"user mesh {path!r}: cannot read it as a mesh ({type(error).__name__}: {error})") from error
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0 or len(mesh.vertices) == 0:
        raise ValueError(f"user mesh {path!r}: contains no triangles")
    if mesh.visual.kind is None:
        # STL (and any mesh without UVs or colours) stores three vertices per face: merge them by
        # position, or the object carries 3x the vertices and a 3x larger canonical OBJ
        mesh.merge_vertices(merge_tex=True, merge_norm=True)
    vertices = np.asarray(mesh.vertices, np.float64) * float(scale)
    faces = np.asarray(mesh.faces, np.int64)
    if not np.isfinite(vertices).all():
        raise ValueError(f"user mesh {path!r}: has non-finite vertex coordinates")

    visual = mesh.visual
    uv = getattr(visual, "uv", None) if visual.kind == "texture" else None
    has_uv = uv is not None and len(uv) == len(vertices)
    if texture_path is not None:
        if not has_uv:
            raise ValueError(f"user mesh {path!r}: has no UV coordinates to map texture {texture_path!r}")
        try:
            texture = _as_rgb(iio.imread(os.fspath(texture_path)), f"texture {texture_path!r}")
        except (OSError, ValueError) as error:
            raise ValueError(f"user mesh {path!r}: cannot read texture {texture_path!r} ({error})") from error
        uv, texture = _fit_uv_into_unit_square(np.asarray(uv, float), texture)
    elif has_uv:
        image = _material_image(visual.material)
        if image is not None:
            texture = _as_rgb(image, f"user mesh {path!r}")
        else:
            texture = np.full((4, 4, 3), _material_colour(visual.material), np.uint8)
        uv, texture = _fit_uv_into_unit_square(np.asarray(uv, float), texture)
    elif visual.kind in ("vertex", "face"):
        face_rgb = (visual.face_colors if visual.kind == "face"
                    else visual.vertex_colors[faces].astype(np.float64).mean(axis=1).round())
        corner_uv, texture = _palette_texture(np.asarray(face_rgb))
        vertices, faces = vertices[faces].reshape(-1, 3), np.arange(3 * len(faces)).reshape(-1, 3)
        uv = np.repeat(corner_uv, 3, axis=0)
    else:
        texture = np.full((4, 4, 3), _DEFAULT_RGB, np.uint8)
        uv = np.full((len(vertices), 2), 0.5)

    # Drop degenerate triangles (zero area) and the vertices only they used.
    area2 = np.linalg.norm(np.cross(vertices[faces[:, 1]] - vertices[faces[:, 0]],
                                    vertices[faces[:, 2]] - vertices[faces[:, 0]]), axis=1)
    faces = faces[area2 > 1e-18]
    if len(faces) == 0:
        raise ValueError(f"user mesh {path!r}: all triangles are degenerate")
    used, faces = np.unique(faces, return_inverse=True)
    faces = faces.reshape(-1, 3)
    vertices, uv = vertices[used], np.asarray(uv, float)[used]

    stem = os.path.splitext(os.path.basename(path))[0]
    return Asset(category, f"{category}_{stem}", make_trimesh(place_on_ground(vertices), faces), uv, texture)
