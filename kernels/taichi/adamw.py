"""One AdamW update of every object model and all four parameter groups in a single launch.

Twin of `kernels.reference.adamw` (its docstring is the specification: PyTorch AdamW with
decoupled weight decay and bias correction; a per-object step counter; inactive objects and frozen
groups untouched bit for bit). The kernel runs six loops in order inside one launch: per-object
bias corrections (float64) into a scratch array, one update loop per group, then the step counters.
Hyper-parameters are runtime arguments, so changing them never recompiles.
"""
import dataclasses
import functools

import numpy as np
import taichi as ti

from kernels.taichi.params import FROZEN_GRIDS, FROZEN_MLPS, ObjectModels


@dataclasses.dataclass(frozen=True)
class AdamWConfig:
    """AdamW hyper-parameters; defaults are the paper's (supplementary, optimisation details) and PyTorch's."""

    lr_grids: float = 5e-3
    """Learning rate of the shape and colour grids (paper: 5e-3)."""
    lr_mlps: float = 3.5e-4
    """Learning rate of the geometry and colour MLPs (paper: 3.5e-4)."""
    weight_decay_grids: float = 0.1
    """Decoupled weight decay of the grids (paper: 0.1); p <- p * (1 - lr * wd) every update."""
    weight_decay_mlps: float = 0.1
    """Decoupled weight decay of the MLPs (paper: 0.1)."""
    beta1: float = 0.9
    """Decay of the first-moment running average (PyTorch default)."""
    beta2: float = 0.999
    """Decay of the second-moment running average (PyTorch default)."""
    eps: float = 1e-8
    """Added to sqrt(v_hat) in the denominator (PyTorch default)."""

    def __post_init__(self):
        for name in ("lr_grids", "lr_mlps", "weight_decay_grids", "weight_decay_mlps", "eps"):
            if not np.isfinite(getattr(self, name)) or getattr(self, name) < 0:
                raise ValueError(f"AdamWConfig.{name} must be finite and >= 0, got {getattr(self, name)}")
        for name in ("beta1", "beta2"):
            if not 0.0 <= getattr(self, name) < 1.0:
                raise ValueError(f"AdamWConfig.{name} must be in [0, 1), got {getattr(self, name)}")


@functools.lru_cache(maxsize=None)
def build_adamw(dtype=ti.f32):
    """The fused AdamW kernel for parameters of float type `dtype` (compiled once per dtype)."""
    group_array = ti.types.ndarray(dtype=dtype, ndim=2)

    @ti.func
    def update_group(param: ti.template(), grad: ti.template(), m: ti.template(), v: ti.template(),
                     active: ti.template(), frozen: ti.template(), column: ti.template(), bias: ti.template(),
                     lr: ti.f64, weight_decay: ti.f64, beta1: ti.f64, beta2: ti.f64, eps: ti.f64):
        decay = ti.cast(1.0 - lr * weight_decay, dtype)
        b1, b2 = ti.cast(beta1, dtype), ti.cast(beta2, dtype)
        for k, i in ti.ndrange(param.shape[0], param.shape[1]):
            if active[k] != 0 and frozen[k, column] == 0:
                g = grad[k, i]
                m_new = b1 * m[k, i] + (1 - b1) * g
                v_new = b2 * v[k, i] + (1 - b2) * g * g
                m[k, i] = m_new
                v[k, i] = v_new
                step_size = ti.cast(lr * bias[k, 0], dtype)
                denom = ti.sqrt(v_new) * ti.cast(bias[k, 1], dtype) + ti.cast(eps, dtype)
                param[k, i] = param[k, i] * decay - step_size * m_new / denom

    @ti.kernel
    def adamw(grid_shape: group_array, grad_grid_shape: group_array, m_grid_shape: group_array,
              v_grid_shape: group_array,
              grid_color: group_array, grad_grid_color: group_array, m_grid_color: group_array,
              v_grid_color: group_array,
              mlp_geometry: group_array, grad_mlp_geometry: group_array, m_mlp_geometry: group_array,
              v_mlp_geometry: group_array,
              mlp_color: group_array, grad_mlp_color: group_array, m_mlp_color: group_array,
              v_mlp_color: group_array,
              steps: ti.types.ndarray(dtype=ti.i32, ndim=1), active: ti.types.ndarray(dtype=ti.i32, ndim=1),
              frozen: ti.types.ndarray(dtype=ti.i32, ndim=2), bias: ti.types.ndarray(dtype=ti.f64, ndim=2),
              lr_grids: ti.f64, lr_mlps: ti.f64, wd_grids: ti.f64, wd_mlps: ti.f64,
              beta1: ti.f64, beta2: ti.f64, eps: ti.f64):
        # bias[k] = (1 / (1 - beta1^t), 1 / sqrt(1 - beta2^t)) with t the step this update takes.
        for k in range(steps.shape[0]):
            t = ti.cast(steps[k] + 1, ti.f64)
            bias[k, 0] = 1.0 / (1.0 - ti.pow(beta1, t))
            bias[k, 1] = 1.0 / ti.sqrt(1.0 - ti.pow(beta2, t))
        update_group(grid_shape, grad_grid_shape, m_grid_shape, v_grid_shape, active, frozen, FROZEN_GRIDS,
                     bias, lr_grids, wd_grids, beta1, beta2, eps)
        update_group(grid_color, grad_grid_color, m_grid_color, v_grid_color, active, frozen, FROZEN_GRIDS,
                     bias, lr_grids, wd_grids, beta1, beta2, eps)
        update_group(mlp_geometry, grad_mlp_geometry, m_mlp_geometry, v_mlp_geometry, active, frozen,
                     FROZEN_MLPS, bias, lr_mlps, wd_mlps, beta1, beta2, eps)
        update_group(mlp_color, grad_mlp_color, m_mlp_color, v_mlp_color, active, frozen, FROZEN_MLPS,
                     bias, lr_mlps, wd_mlps, beta1, beta2, eps)
        for k in range(steps.shape[0]):
            if active[k] != 0:
                steps[k] += 1

    return adamw


def active_ndarray(models: ObjectModels, active):
    """`active` as an int32 ndarray [capacity]: a Taichi ndarray is used as is, numpy is uploaded."""
    if isinstance(active, ti.Ndarray):
        if tuple(active.shape) != (models.capacity,) or active.dtype != ti.i32:
            raise ValueError(f"active must be an int32 ndarray of shape ({models.capacity},), "
                             f"got {active.dtype} {tuple(active.shape)}")
        return active
    host = np.asarray(active)
    if host.shape != (models.capacity,):
        raise ValueError(f"active must have shape ({models.capacity},) (one flag per object slot), got {host.shape}")
    array = models.scratch("active", ti.i32, (models.capacity,))
    array.from_numpy((host != 0).astype(np.int32))
    return array


def adamw_step(models: ObjectModels, active, config: AdamWConfig = AdamWConfig()) -> None:
    """Update every active, unfrozen object of `models` from its gradients, in one kernel launch.

    active: [capacity] flags (int32 Taichi ndarray, or anything numpy reads); objects with
    active == 0 are not stepped at all. Gradients are read, not cleared (call models.zero_grad()).
    """
    kernel = build_adamw(models.dtype)
    bias = models.scratch("adamw_bias_correction", ti.f64, (models.capacity, 2))
    groups = []
    for group in ("grid_shape", "grid_color", "mlp_geometry", "mlp_color"):
        groups += [models.array(group), models.array(f"grad_{group}"), models.array(f"adam_m_{group}"),
                   models.array(f"adam_v_{group}")]
    kernel(*groups, models.steps, active_ndarray(models, active), models.frozen, bias,
           config.lr_grids, config.lr_mlps, config.weight_decay_grids, config.weight_decay_mlps,
           config.beta1, config.beta2, config.eps)
