"""MuJoCo synthetic scenes: procedural assets, scene composition, camera paths, rendering, dataset writer.

Imports mujoco, trimesh, numpy, imageio and `kernels.common` (the camera and file conventions),
never `engine`; mujoco is imported lazily so that machines without it can still import the package. Rendering is headless (EGL) unless MUJOCO_GL says
otherwise; it has to be chosen before mujoco's GL module is first imported, hence here.
"""
import os

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", os.environ["MUJOCO_GL"] if os.environ["MUJOCO_GL"] in ("egl", "osmesa") else "egl")
