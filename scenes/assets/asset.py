"""The Asset record shared by procedural and user-supplied objects."""
from __future__ import annotations

import dataclasses

import numpy as np
import trimesh
from PIL import Image


@dataclasses.dataclass
class Asset:
    """One textured object in its own frame: z up, resting on z = 0, xy bounding-box centre at the origin.

    The mesh keeps duplicated vertices along UV seams (one UV per vertex, as MuJoCo's
    ``usertexcoord`` needs), so ``mesh.is_watertight`` is False for seamed meshes even when the
    surface is closed; :meth:`solid` merges them by position and is what GT geometry should use.
    """

    category: str
    """Semantic category, a key of CATEGORY_CLASS_IDS (e.g. 'mug')."""
    name: str
    """Unique-ish name, e.g. 'mug_0413'."""
    mesh: trimesh.Trimesh
    """Metres, object frame, float64 vertices; faces wound counter-clockwise seen from outside."""
    uv: np.ndarray
    """[V, 2] float in [0, 1], OpenGL/OBJ convention (v = 0 at the image bottom)."""
    texture: np.ndarray
    """[H, W, 3] uint8."""

    def __post_init__(self):
        where = f"asset {self.name!r}"
        if self.mesh.vertices.dtype != np.float64 or len(self.mesh.faces) == 0:
            raise ValueError(f"{where}: mesh needs float64 vertices and at least one face")
        uv = np.asarray(self.uv)
        if uv.shape != (len(self.mesh.vertices), 2) or not np.isfinite(uv).all():
            raise ValueError(f"{where}: uv must be finite [V={len(self.mesh.vertices)}, 2], got {uv.shape}")
        if uv.min() < 0.0 or uv.max() > 1.0:
            raise ValueError(f"{where}: uv outside [0, 1]")
        tex = self.texture
        if tex.dtype != np.uint8 or tex.ndim != 3 or tex.shape[2] != 3:
            raise ValueError(f"{where}: texture must be uint8 [H, W, 3], got {tex.dtype} {tex.shape}")

    def solid(self) -> trimesh.Trimesh:
        """The surface with seam duplicates merged by position: watertight for closed procedural assets."""
        merged = trimesh.Trimesh(self.mesh.vertices.copy(), self.mesh.faces.copy(), process=False)
        merged.merge_vertices(merge_tex=True, merge_norm=True)
        return merged

    @property
    def extents(self) -> np.ndarray:
        """Bounding-box size (x, y, z) in metres."""
        return self.mesh.vertices.max(axis=0) - self.mesh.vertices.min(axis=0)

    def textured_mesh(self) -> trimesh.Trimesh:
        """A copy carrying uv + texture as trimesh visuals, e.g. to export an OBJ/GLB for viewing."""
        mesh = self.mesh.copy()
        mesh.visual = trimesh.visual.TextureVisuals(uv=self.uv, image=Image.fromarray(self.texture))
        return mesh


def make_trimesh(vertices: np.ndarray, faces: np.ndarray) -> trimesh.Trimesh:
    """A Trimesh that keeps vertices exactly as given (no merging: seams carry distinct UVs)."""
    return trimesh.Trimesh(np.ascontiguousarray(vertices, np.float64), np.ascontiguousarray(faces, np.int64),
                           process=False)
