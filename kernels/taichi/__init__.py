"""Taichi kernels: the object models (`field/`: training step, render, queries), ray sampler, AdamW,
grid resampling, the parameter container and the frame store; `runtime` initialises Taichi."""
