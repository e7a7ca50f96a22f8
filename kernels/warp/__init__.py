"""Warp kernels: point clouds, box growth, reprojection checks, visibility culling, marching cubes."""
