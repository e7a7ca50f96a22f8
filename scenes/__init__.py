"""MuJoCo synthetic scenes: procedural assets, scene composition, camera paths, rendering, dataset writer.

Imports only mujoco, trimesh, numpy and imageio (never `engine`); mujoco is imported lazily so that
machines without it can still import the package.
"""
