"""Warp kernels: point clouds, box growth, reprojection checks, visibility culling, marching cubes."""
import logging as _logging

import warp as _wp

# Before any module of this package initialises Warp: its banner would clutter CLI output.
_wp.config.log_level = _logging.WARNING
