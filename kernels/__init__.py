"""Numerical kernels of priormap: Taichi (training/rendering), Warp (geometry), numpy references."""
