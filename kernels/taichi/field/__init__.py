"""Taichi kernels of the object models (neural fields): differentiable training step, render-only,
point queries, for all objects of a batch in one launch each.

`build_kernels(spec, dtype)` gives a `NeuralFieldKernels` closed over the compile-time sizes of
`spec` (encoding, MLP widths, samples per ray) and the build options; object, ray and point
counts are runtime shapes, so f32 (production) and f64 (tests) sets, or a bigger spec, coexist in
one process. The numpy float64 specification is `kernels/reference/training.py`.

Modules, one concern each (docs/kernels.md has the map):
  encodings/   point encodings behind one interface (`base`): `grid` (dense multi-resolution
               grids, the paper's) and `frequency` (vMAP's positional encoding)
  mlp          per-sample MLP layers (staged pass, render, query) and the weight-gradient reduction
  block_mlp    the fused pass's block-tiled MLP layers and their memory plan; `block`: block memory
  compositing  per-ray compositing, losses and their per-sample gradients, a step's opening loops
  staged       the staged training pass (CUDA default)
  fused        the fused training pass (CPU default for object-size MLPs)
  render       render, query and embed kernels; `render_image`
  interface    `NeuralFieldKernels`: checks, work arrays, launches
  build        `build_kernels`: options, defaults, caches
"""
from kernels.host.losses import TERM_NAMES, LossConfig
from kernels.taichi.field.build import KernelOptions, build_kernels
from kernels.taichi.field.interface import NeuralFieldKernels
from kernels.taichi.field.render import render_image
from kernels.taichi.field.scratch import MAX_FLAT_INDEX
from kernels.taichi.params import gradient_arrays, param_arrays
from kernels.taichi.runtime import as_ndarray

__all__ = ["build_kernels", "KernelOptions", "NeuralFieldKernels", "LossConfig", "TERM_NAMES", "render_image",
           "MAX_FLAT_INDEX", "as_ndarray", "param_arrays", "gradient_arrays"]
