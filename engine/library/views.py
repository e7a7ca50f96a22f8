"""Views of textured meshes for the library: the `ViewRenderer` interface and a ray-cast renderer.

`engine.library.build` renders mesh views through a `MeshRendererFactory`, injected by the caller.
`priormap-build-library` passes the MuJoCo renderer (`scenes.mesh_views`, wrapped in
`ImageRendererAdapter` by `engine.benchmarks.scene_data`), which draws objects with the generator's
lights and materials, as they look in the videos. `RaycastRenderer` (open3d RaycastingScene, CPU)
stays because engine core may not import scenes or MuJoCo (docs/conventions.md): it is the default
of engine-side callers (`retrieval_study`) and gives engine tests exact synthetic frames without
OpenGL. Its shading is view-independent on purpose (a fixed directional light in the scene frame
plus ambient), so an object keeps its colours from every viewpoint, as with MuJoCo's head light off.

open3d is imported inside the functions that ray-cast: it is optional on the GPU machine.

Open surfaces (`is_open_surface`) are rendered one-sided by both renderers (paper, supplementary:
"use normal information to only retain one side of the surface"): a face is seen only from the
side its right-handed normal points to; from behind it is transparent.
"""
from __future__ import annotations

import dataclasses
from typing import Callable, Protocol

import numpy as np
import trimesh

from kernels.common.camera import Intrinsics, check_rigid, look_at, pixel_rays

LIGHT_DIRECTION = np.array([0.3, 0.2, 1.0]) / np.linalg.norm([0.3, 0.2, 1.0])
"""Unit direction towards the light, scene frame (z up: light from above)."""
AMBIENT = 0.55
"""Shade of a surface facing away from the light; facing it gives 1.0."""


@dataclasses.dataclass
class RenderedView:
    """One ray-cast view, arrays at the resolution of `intrinsics`."""

    rgb: np.ndarray
    """float32 [H, W, 3] in [0, 1]; background pixels are 0."""
    depth: np.ndarray
    """float32 [H, W] planar depth, metres; 0 where no surface was hit."""
    instance: np.ndarray
    """int32 [H, W] instance id of the hit mesh; 0 = nothing hit."""
    T_wc: np.ndarray
    """[4, 4] camera -> scene pose it was rendered from."""
    intrinsics: Intrinsics


class ViewRenderer(Protocol):
    """Renders one scene (for the library: one mesh, instance 1) from any pose and intrinsics."""

    def render(self, T_wc: np.ndarray, intrinsics: Intrinsics) -> RenderedView: ...


MeshRendererFactory = Callable[..., ViewRenderer]
"""factory(mesh, uv, texture, colour, one_sided) -> a ViewRenderer of that trimesh alone as instance 1
(uv [V, 2] + texture uint8, or None + None and the flat `colour`; `one_sided`: cull back faces).
The renderer's `close()`, when it has one, is called after the views are rendered."""


def is_open_surface(mesh) -> bool:
    """True when the triangle mesh is not a closed surface once seam duplicates (vertices at the same
    position, split for their UVs) are merged: some edge does not join exactly two faces."""
    merged = trimesh.Trimesh(np.asarray(mesh.vertices, np.float64), np.asarray(mesh.faces), process=False)
    merged.merge_vertices(merge_tex=True, merge_norm=True)
    return not merged.is_watertight


def raycast_mesh_renderer(mesh, uv=None, texture=None, colour=(0.7, 0.7, 0.7), one_sided: bool = False):
    """A `MeshRendererFactory`: a RaycastRenderer holding `mesh` as instance 1."""
    renderer = RaycastRenderer()
    renderer.add(mesh, 1, uv=uv, texture=texture, colour=colour, one_sided=one_sided)
    return renderer


class ImageRendererAdapter:
    """A ViewRenderer of a renderer whose `render(T_wc, intrinsics)` returns (rgb uint8 [H, W, 3],
    planar depth [H, W] metres, mask bool [H, W]) of one object, e.g. `scenes.mesh_views.MeshViewRenderer`
    (engine code may not import it); the mask becomes instance 1."""

    def __init__(self, renderer, name: str = "renderer"):
        self.renderer = renderer
        self.name = name

    def render(self, T_wc: np.ndarray, intrinsics: Intrinsics) -> RenderedView:
        T_wc = check_rigid(T_wc, f"{self.name} T_wc")
        rgb, depth, mask = self.renderer.render(T_wc, intrinsics)
        rgb, depth, mask = np.asarray(rgb), np.asarray(depth), np.asarray(mask)
        shape = intrinsics.shape
        if rgb.shape != shape + (3,) or rgb.dtype != np.uint8 or depth.shape != shape or mask.shape != shape \
                or mask.dtype != bool:
            raise ValueError(f"{self.name}: render returned rgb {rgb.dtype} {rgb.shape}, depth {depth.shape}, mask "
                             f"{mask.dtype} {mask.shape}; expected uint8 {shape + (3,)}, {shape}, bool {shape}")
        rgb = np.where(mask[..., None], rgb.astype(np.float32) / 255.0, 0.0).astype(np.float32)
        return RenderedView(rgb=rgb, depth=np.where(mask, depth, 0.0).astype(np.float32), instance=mask.astype(np.int32),
                            T_wc=T_wc, intrinsics=intrinsics)

    def close(self) -> None:
        close = getattr(self.renderer, "close", None)
        if close is not None:
            close()


@dataclasses.dataclass
class _Surface:
    vertices: np.ndarray
    faces: np.ndarray
    instance_id: int
    uv: np.ndarray | None
    texture: np.ndarray | None
    colour: np.ndarray
    one_sided: bool = False


class RaycastRenderer:
    """A scene of triangle meshes, each with an instance id and a texture or a flat colour."""

    def __init__(self):
        self._surfaces: list[_Surface] = []
        self._scene = None

    def add(self, mesh, instance_id: int, uv: np.ndarray | None = None, texture: np.ndarray | None = None,
            colour=(0.7, 0.7, 0.7), T_world_mesh: np.ndarray | None = None, one_sided: bool = False) -> None:
        """Add a trimesh (vertices in its own frame, placed by T_world_mesh) as `instance_id` (> 0).

        uv: [V, 2] per-vertex texture coordinates (OBJ convention, v = 0 at the image bottom) with
        texture uint8 [h, w, 3]; without them the mesh is the flat `colour` (RGB in [0, 1]).
        one_sided: rays pass through faces seen from behind (their normal facing away from the
        camera), as back-face culling does; for open surfaces.
        """
        if int(instance_id) <= 0:
            raise ValueError(f"instance_id must be > 0 (0 is background), got {instance_id}")
        vertices = np.asarray(mesh.vertices, np.float64)
        if T_world_mesh is not None:
            T = check_rigid(T_world_mesh, "T_world_mesh")
            vertices = vertices @ T[:3, :3].T + T[:3, 3]
        if (uv is None) != (texture is None):
            raise ValueError("give both uv and texture, or neither")
        if uv is not None:
            uv = np.asarray(uv, np.float64)
            if uv.shape != (len(vertices), 2):
                raise ValueError(f"uv must be [V={len(vertices)}, 2], got {uv.shape}")
            texture = np.asarray(texture)
            if texture.dtype != np.uint8 or texture.ndim != 3 or texture.shape[2] != 3:
                raise ValueError(f"texture must be uint8 [h, w, 3], got {texture.dtype} {texture.shape}")
        self._surfaces.append(_Surface(vertices, np.asarray(mesh.faces, np.int64), int(instance_id), uv, texture,
                                       np.asarray(colour, np.float64), bool(one_sided)))
        self._scene = None

    def _build(self):
        import open3d as o3d

        scene = o3d.t.geometry.RaycastingScene()
        for surface in self._surfaces:
            scene.add_triangles(o3d.core.Tensor(surface.vertices.astype(np.float32)),
                                o3d.core.Tensor(surface.faces.astype(np.uint32)))
        return scene

    def render(self, T_wc: np.ndarray, intrinsics: Intrinsics) -> RenderedView:
        """Cast one ray per pixel centre from camera pose T_wc (OpenCV axes)."""
        if not self._surfaces:
            raise ValueError("RaycastRenderer.render: no meshes added")
        if self._scene is None:
            self._scene = self._build()
        T_wc = check_rigid(T_wc, "T_wc")
        v, u = np.mgrid[0:intrinsics.height, 0:intrinsics.width]
        origins, directions = pixel_rays(intrinsics, T_wc, u.ravel(), v.ravel())
        t_hit, geometry, primitive, barycentric, normals = self._cast(origins, directions)
        hit = np.isfinite(t_hit)
        rgb = np.zeros((len(t_hit), 3))
        instance = np.zeros(len(t_hit), np.int32)
        for index, surface in enumerate(self._surfaces):
            chosen = hit & (geometry == index)
            instance[chosen] = surface.instance_id
            albedo = self._albedo(surface, primitive[chosen], barycentric[chosen])
            facing = np.abs(normals[chosen] @ LIGHT_DIRECTION)  # two-sided: thin or open surfaces
            rgb[chosen] = albedo * (AMBIENT + (1.0 - AMBIENT) * facing)[:, None]
        depth = np.where(hit, t_hit, 0.0)
        shape = intrinsics.shape
        return RenderedView(rgb=np.clip(rgb, 0, 1).reshape(shape + (3,)).astype(np.float32),
                            depth=depth.reshape(shape).astype(np.float32), instance=instance.reshape(shape),
                            T_wc=T_wc, intrinsics=intrinsics)

    def _cast(self, origins: np.ndarray, directions: np.ndarray, max_passes: int = 8):
        """First hits (t, geometry, primitive, barycentric, normal) of the rays, passing through the
        back faces of one-sided surfaces (cast again just beyond them, up to `max_passes` times)."""
        import open3d as o3d

        count = len(origins)
        t_hit = np.full(count, np.inf)
        geometry = np.full(count, -1, np.int64)
        primitive = np.full(count, -1, np.int64)
        barycentric = np.zeros((count, 2))
        normals = np.zeros((count, 3))
        one_sided = np.array([surface.one_sided for surface in self._surfaces] + [False])
        pending, start, travelled = np.arange(count), origins, np.zeros(count)
        for _ in range(max_passes):
            rays = np.concatenate([start, directions[pending]], axis=1).astype(np.float32)
            hits = self._scene.cast_rays(o3d.core.Tensor(rays))
            # Directions have z = 1 in the camera frame, so the ray parameter is planar depth.
            t = travelled + hits["t_hit"].numpy().astype(np.float64)
            ids = hits["geometry_ids"].numpy().astype(np.int64)
            ids = np.where(np.isfinite(t), ids, -1)
            normal = hits["primitive_normals"].numpy().astype(np.float64)
            behind = one_sided[ids] & (np.einsum("nc,nc->n", normal, directions[pending]) > 0)
            done = ~behind
            t_hit[pending[done]] = t[done]
            geometry[pending[done]] = ids[done]
            primitive[pending[done]] = hits["primitive_ids"].numpy().astype(np.int64)[done]
            barycentric[pending[done]] = hits["primitive_uvs"].numpy().astype(np.float64)[done]
            normals[pending[done]] = normal[done]
            if not behind.any():
                break
            # restart just past the back face (1 um along the ray: far below any modelled thickness)
            travelled = t[behind] + 1e-6
            pending = pending[behind]
            start = origins[pending] + travelled[:, None] * directions[pending]
        return t_hit, geometry, primitive, barycentric, normals

    @staticmethod
    def _albedo(surface: _Surface, primitive: np.ndarray, barycentric: np.ndarray) -> np.ndarray:
        if surface.uv is None:
            return np.broadcast_to(surface.colour, (len(primitive), 3))
        corners = surface.faces[primitive]
        weights = np.stack([1.0 - barycentric[:, 0] - barycentric[:, 1], barycentric[:, 0], barycentric[:, 1]], 1)
        uv = np.einsum("nk,nkc->nc", weights, surface.uv[corners])
        height, width = surface.texture.shape[:2]
        column = np.clip(np.floor(uv[:, 0] * width), 0, width - 1).astype(np.int64)
        row = np.clip(np.floor((1.0 - uv[:, 1]) * height), 0, height - 1).astype(np.int64)
        return surface.texture[row, column].astype(np.float64) / 255.0


def orbit_poses(centre, distance: float, count: int, rng: np.random.Generator,
                elevation_deg: tuple[float, float] = (10.0, 60.0)) -> np.ndarray:
    """[count, 4, 4] poses looking at `centre` from `distance` metres, azimuth evenly spread with a
    random phase, elevation uniform in `elevation_deg` (degrees above the horizontal)."""
    if count < 1 or distance <= 0:
        raise ValueError(f"orbit_poses: need count >= 1 and distance > 0, got {count}, {distance}")
    centre = np.asarray(centre, np.float64)
    azimuth = rng.uniform(0, 2 * np.pi) + 2 * np.pi * np.arange(count) / count
    elevation = np.radians(rng.uniform(*elevation_deg, size=count))
    offsets = distance * np.stack([np.cos(elevation) * np.cos(azimuth), np.cos(elevation) * np.sin(azimuth),
                                   np.sin(elevation)], axis=1)
    return np.stack([look_at(centre + offset, centre) for offset in offsets])
