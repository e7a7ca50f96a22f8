"""Offscreen MuJoCo rendering: RGB, planar metric depth and geom ids for one OpenCV camera pose.

Two draws per frame with one renderer and reused buffers: a lit RGB draw, and a segmentation draw
(flat id colours) whose depth buffer gives the depth (the RGB draw's depth is wrong with reflective
materials; docs/conventions.md). The camera pose is written straight into MjData's camera, so nothing is
recompiled per frame. Any pinhole intrinsics (fx != fy, off-centre principal point) can be rendered
by overwriting the OpenGL frustum MuJoCo derives from the camera's fovy (`set_pinhole_frustum`).
mujoco is imported inside the functions that render: it is optional on the GPU machine.
"""
from __future__ import annotations

import numpy as np

from kernels.common.camera import mujoco_camera_from_opencv


def set_pinhole_frustum(scene, fx: float, fy: float, cx: float, cy: float, width: int, height: int) -> None:
    """Make the MjvScene's (already updated) cameras project like pinhole intrinsics in the integer
    pixel-centre convention: the image spans u in [-0.5, width - 0.5], v in [-0.5, height - 0.5].

    MuJoCo draws glFrustum(center - width, center + width, bottom, top, near, far) from these fields
    (frustum_width 0 means "from the viewport's aspect"); camera y is up, so image top = +y.
    """
    for camera in scene.camera:  # both eyes of the (mono) stereo pair are averaged by mjr_render
        near = camera.frustum_near
        left, right = (-0.5 - cx) / fx * near, (width - 0.5 - cx) / fx * near
        camera.frustum_center = 0.5 * (left + right)
        camera.frustum_width = 0.5 * (right - left)
        camera.frustum_top = (cy + 0.5) / fy * near
        camera.frustum_bottom = -(height - 0.5 - cy) / fy * near


class SceneRenderer:
    """Renders one compiled scene at a fixed size; call `render(T_wc)` per frame, `close()` at the end.

    cull_back_faces: draw only faces whose vertices run counter-clockwise on screen (the mesh's
    outside), for open surfaces that must be seen from one side; off, thin or open meshes render
    from both sides (scenes: depth and masks would have holes otherwise).
    """

    def __init__(self, model, width: int, height: int, camera_name: str = "render", cull_back_faces: bool = False):
        import mujoco
        from mujoco.rendering.classic import gl_context

        self.model = model
        self.width, self.height = width, height
        self.data = mujoco.MjData(model)
        mujoco.mj_forward(model, self.data)
        self.camera_id = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, camera_name)
        if self.camera_id < 0:
            raise ValueError(f"model has no camera {camera_name!r}")
        self._gl = gl_context.GLContext(width, height)
        self._gl.make_current()
        self._context = mujoco.MjrContext(model, mujoco.mjtFontScale.mjFONTSCALE_100.value)
        mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN.value, self._context)
        self._context.readDepthMap = mujoco.mjtDepthMap.mjDEPTH_ZEROFAR
        self._scene = mujoco.MjvScene(model, maxgeom=max(1000, 2 * model.ngeom))
        self._scene.flags[mujoco.mjtRndFlag.mjRND_CULL_FACE] = int(cull_back_faces)
        self._scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = 0
        self._scene.flags[mujoco.mjtRndFlag.mjRND_SKYBOX] = 0
        self._option = mujoco.MjvOption()
        self._camera = mujoco.MjvCamera()
        self._camera.type = mujoco.mjtCamera.mjCAMERA_FIXED
        self._camera.fixedcamid = self.camera_id
        self._rect = mujoco.MjrRect(0, 0, width, height)
        self._rgb = np.empty((height, width, 3), np.uint8)
        self._ids = np.empty((height, width, 3), np.uint8)
        self._depth_raw = np.empty((height, width), np.float32)
        near = np.float32(model.vis.map.znear * model.stat.extent)
        far = np.float32(model.vis.map.zfar * model.stat.extent)
        # reversed-z depth buffer -> metric planar depth (same algebra as mujoco.Renderer)
        self._c = np.float32(-0.5) * (-(far + near) / (far - near)) - np.float32(0.5)
        self._d = np.float32(-0.5) * (-(np.float32(2) * far * near) / (far - near))
        self.far = float(far)

    def render(self, T_wc: np.ndarray, intrinsics=None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """RGB uint8 [H,W,3], planar depth float32 metres [H,W] (0 = nothing hit), geom id int32 [H,W] (-1 = none).

        intrinsics: None for the model camera's fovy (`kernels.common.camera.mujoco_intrinsics`), else any
        object with fx, fy,
        cx, cy (pixels) and width, height equal to the renderer's.
        """
        import mujoco

        if intrinsics is not None and (intrinsics.width, intrinsics.height) != (self.width, self.height):
            raise ValueError(f"intrinsics are for {intrinsics.width}x{intrinsics.height} images, this renderer "
                             f"draws {self.width}x{self.height}")
        position, R_mj = mujoco_camera_from_opencv(T_wc)
        self.data.cam_xpos[self.camera_id] = position
        self.data.cam_xmat[self.camera_id] = R_mj.reshape(9)
        self._gl.make_current()
        mujoco.mjv_updateScene(self.model, self.data, self._option, None, self._camera,
                               mujoco.mjtCatBit.mjCAT_ALL.value, self._scene)
        if intrinsics is not None:
            set_pinhole_frustum(self._scene, float(intrinsics.fx), float(intrinsics.fy), float(intrinsics.cx),
                                float(intrinsics.cy), self.width, self.height)
        mujoco.mjr_render(self._rect, self._scene, self._context)
        mujoco.mjr_readPixels(self._rgb, None, self._rect, self._context)
        flags = self._scene.flags
        flags[mujoco.mjtRndFlag.mjRND_SEGMENT] = 1
        flags[mujoco.mjtRndFlag.mjRND_IDCOLOR] = 1
        try:
            mujoco.mjr_render(self._rect, self._scene, self._context)
            mujoco.mjr_readPixels(self._ids, self._depth_raw, self._rect, self._context)
        finally:
            flags[mujoco.mjtRndFlag.mjRND_SEGMENT] = 0
            flags[mujoco.mjtRndFlag.mjRND_IDCOLOR] = 0

        segid = (self._ids[..., 0].astype(np.int32) | (self._ids[..., 1].astype(np.int32) << 8)
                 | (self._ids[..., 2].astype(np.int32) << 16))
        lookup = np.full(self._scene.ngeom + 1, -1, np.int32)
        geom_type = mujoco.mjtObj.mjOBJ_GEOM
        for index in range(self._scene.ngeom):
            geom = self._scene.geoms[index]
            if geom.segid >= 0 and geom.objtype == geom_type:
                lookup[geom.segid + 1] = geom.objid
        if segid.max() > self._scene.ngeom:
            raise RuntimeError("segmentation colours out of range (multisampling or colour management is on?)")
        geom_ids = lookup[segid]
        raw = self._depth_raw.astype(np.float64)
        with np.errstate(divide="ignore"):
            depth = self._d / (raw + self._c)
        depth = np.where((raw > 0) & (geom_ids >= 0) & (depth < self.far), depth, 0.0).astype(np.float32)
        # OpenGL reads bottom row first
        return self._rgb[::-1].copy(), depth[::-1].copy(), geom_ids[::-1].copy()

    def close(self) -> None:
        if self._context is not None:
            self._gl.make_current()
            self._context.free()
            self._context = None
            self._gl.free()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
