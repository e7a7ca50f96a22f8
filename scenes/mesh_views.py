"""MuJoCo views of one textured mesh: RGB, planar depth and mask for the object library.

`MeshViewRenderer(vertices, faces, uv, texture).render(T_wc, intrinsics)` draws the mesh (its own
frame, metres) from an OpenCV camera-to-mesh pose with any pinhole intrinsics, headless through
EGL, with the generator's lights and material (`scenes.model.add_lights`, `add_textured_mesh`), so
an object looks in its library views as it does in the generated videos. Depth and mask come from
`scenes.render.SceneRenderer`, the renderer of the videos.

One-sidedness (paper, supplementary "Constructing the object library"): a mesh that is an open
surface (e.g. an object cut out of a scene mesh) must be seen from its outside only, or renders
from opposite sides show both faces of one sheet. With `one_sided=True` back faces are culled (a
face is drawn only where its vertices run counter-clockwise on screen, i.e. where its right-handed
normal faces the camera): depth, mask and colour then hold front faces only, and a camera behind a
sheet sees through it. Closed meshes render two-sided (a flipped face would otherwise leave a hole).

Engine core never imports this module (docs/conventions.md): `engine.benchmarks.scene_data` passes
it to `engine.library.build` wrapped in `engine.library.views.ImageRendererAdapter`. mujoco is
imported inside the functions that render (it is optional on the GPU machine).
"""
from __future__ import annotations

from typing import NamedTuple

import numpy as np

from scenes.model import add_lights, add_textured_mesh
from scenes.render import SceneRenderer

MESH_KEY = 1
"""Name suffix of the mesh, texture and material of the rendered object (`mesh_1`, ...)."""
NEAR_FRACTION = 0.005
"""Near clipping distance, x the mesh's bounding-box diagonal."""
FAR_FRACTION = 500.0
"""Far clipping distance, x the mesh's bounding-box diagonal."""


class MeshImages(NamedTuple):
    """One view of the mesh."""

    rgb: np.ndarray
    """uint8 [H, W, 3]; pixels outside the mask are 0."""
    depth: np.ndarray
    """float32 [H, W] planar depth, metres; 0 outside the mask."""
    mask: np.ndarray
    """bool [H, W]: pixels showing the mesh."""


class MeshViewRenderer:
    """Renders one textured mesh; `render(T_wc, intrinsics)` per view, `close()` (or `with`) at the end.

    vertices [V, 3] / faces [F, 3] (counter-clockwise seen from outside); uv [V, 2] (OBJ convention,
    v = 0 at the image bottom) with texture uint8 [h, w, 3], or neither: then the mesh is the flat
    `colour` (RGB in [0, 1]). `name` labels error messages (e.g. the mesh file).
    """

    def __init__(self, vertices, faces, uv=None, texture=None, colour=(0.7, 0.7, 0.7), one_sided: bool = False,
                 name: str = "mesh"):
        vertices, faces = np.asarray(vertices, np.float64), np.asarray(faces)
        where = f"{name}: MeshViewRenderer"
        if vertices.ndim != 2 or vertices.shape[1] != 3 or len(vertices) < 3 or not np.isfinite(vertices).all():
            raise ValueError(f"{where}: vertices must be finite [V >= 3, 3], got {vertices.shape}")
        if faces.ndim != 2 or faces.shape[1] != 3 or len(faces) == 0 or not np.issubdtype(faces.dtype, np.integer) \
                or faces.min() < 0 or faces.max() >= len(vertices):
            raise ValueError(f"{where}: faces must be [F >= 1, 3] integer indices into the {len(vertices)} vertices")
        if (uv is None) != (texture is None):
            raise ValueError(f"{where}: give both uv and texture, or neither")
        if uv is None:
            rgb = np.clip(np.rint(np.asarray(colour, np.float64) * 255.0), 0, 255).astype(np.uint8)
            if rgb.shape != (3,):
                raise ValueError(f"{where}: colour must be 3 numbers in [0, 1], got {colour!r}")
            texture, uv = np.broadcast_to(rgb, (2, 2, 3)).copy(), np.full((len(vertices), 2), 0.5)
        uv, texture = np.asarray(uv, np.float64), np.asarray(texture)
        if uv.shape != (len(vertices), 2) or not np.isfinite(uv).all():
            raise ValueError(f"{where}: uv must be finite [V={len(vertices)}, 2], got {uv.shape}")
        if texture.dtype != np.uint8 or texture.ndim != 3 or texture.shape[2] != 3 or min(texture.shape[:2]) < 1:
            raise ValueError(f"{where}: texture must be uint8 [h, w, 3], got {texture.dtype} {texture.shape}")
        self.name = name
        self.one_sided = bool(one_sided)
        self._mesh = (vertices, faces.astype(np.int64), np.clip(uv, 0.0, 1.0), np.ascontiguousarray(texture))
        self._renderer = None
        self._geom = -1

    def _compile(self, width: int, height: int):
        """The one-mesh model, its offscreen buffer sized for `width` x `height` images."""
        import mujoco

        vertices, faces, uv, texture = self._mesh
        lower, upper = vertices.min(axis=0), vertices.max(axis=0)
        diagonal = max(float(np.linalg.norm(upper - lower)), 1e-6)
        s = mujoco.MjSpec()
        s.modelname = "library_mesh"
        s.compiler.degree = False
        s.visual.headlight.active = 0  # it moves with the camera: colours would change between views
        s.visual.global_.offwidth = max(width, 64)
        s.visual.global_.offheight = max(height, 64)
        s.visual.quality.offsamples = 0  # multisampling would blend segmentation id colours at edges
        s.stat.extent = diagonal
        s.stat.center = (0.5 * (lower + upper)).tolist()
        s.visual.map.znear = NEAR_FRACTION
        s.visual.map.zfar = FAR_FRACTION
        add_lights(s, (diagonal, diagonal), float(upper[2]) + diagonal, shadows=False)
        s.worldbody.add_camera(name="render", fovy=45.0)  # its frustum is replaced per view by the intrinsics
        add_textured_mesh(s, MESH_KEY, vertices, faces, uv, texture)
        # a static geom of the world body, colliding with nothing: flat (open) meshes compile only so
        s.worldbody.add_geom(name="library_mesh", type=mujoco.mjtGeom.mjGEOM_MESH, meshname=f"mesh_{MESH_KEY}",
                             material=f"mat_{MESH_KEY}", contype=0, conaffinity=0)
        try:
            model = s.compile()
        except ValueError as error:
            raise ValueError(f"{self.name}: MuJoCo could not compile the mesh: {error}") from None
        return model, mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, "library_mesh")

    def render(self, T_wc: np.ndarray, intrinsics) -> MeshImages:
        """The mesh seen from camera pose T_wc (OpenCV axes, camera -> mesh frame) through `intrinsics`
        (fx, fy, cx, cy in pixels, integer pixel centres; width, height)."""
        T_wc = np.asarray(T_wc, np.float64)
        if T_wc.shape != (4, 4) or not np.isfinite(T_wc).all():
            raise ValueError(f"{self.name}: T_wc must be a finite 4x4 pose, got shape {T_wc.shape}")
        width, height = int(intrinsics.width), int(intrinsics.height)
        if width < 1 or height < 1:
            raise ValueError(f"{self.name}: image size must be positive, got {width}x{height}")
        if self._renderer is None or (self._renderer.width, self._renderer.height) != (width, height):
            self.close()
            model, self._geom = self._compile(width, height)
            self._renderer = SceneRenderer(model, width, height, cull_back_faces=self.one_sided)
        rgb, depth, geom_ids = self._renderer.render(T_wc, intrinsics)
        mask = geom_ids == self._geom
        rgb[~mask] = 0
        return MeshImages(rgb, np.where(mask, depth, 0.0).astype(np.float32), mask)

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def mesh_view_renderer(mesh, uv=None, texture=None, colour=(0.7, 0.7, 0.7), one_sided: bool = False,
                       name: str = "mesh") -> MeshViewRenderer:
    """A MeshViewRenderer of a trimesh, with the argument order of `engine.library.views.MeshRendererFactory`
    (whose RenderedViews it gives once wrapped in `engine.library.views.ImageRendererAdapter`)."""
    return MeshViewRenderer(mesh.vertices, mesh.faces, uv, texture, colour, one_sided, name)
