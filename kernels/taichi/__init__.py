"""Differentiable Taichi kernels: grid encoding, MLPs, volume rendering, losses, AdamW, resampling."""
