"""Reference AdamW (PyTorch's `torch.optim.AdamW`, decoupled weight decay, non-amsgrad).

One update of a parameter tensor p with gradient g at step t (t = 1 for the first update):

    p <- p * (1 - lr * weight_decay)
    m <- beta1 * m + (1 - beta1) * g
    v <- beta2 * v + (1 - beta2) * g^2
    p <- p - lr * m_hat / (sqrt(v_hat) + eps),  m_hat = m / (1 - beta1^t),  v_hat = v / (1 - beta2^t)

Batched over objects (`adamw_step_objects`): each object has one step counter shared by its four
parameter groups. An object is updated only if `active[k]`; then its counter advances by one and
every group that is not frozen (`frozen[k, 0]` grids, `frozen[k, 1]` MLPs) is updated with t =
steps[k] + 1. Frozen groups and inactive objects keep parameters and moments unchanged.
"""
from __future__ import annotations

import numpy as np

from kernels.host.init import PARAMETER_GROUPS

GRID_GROUPS = ("grid_shape", "grid_color")
MLP_GROUPS = ("mlp_geometry", "mlp_color")


def adamw_update(param, grad, m, v, step, lr, weight_decay, beta1, beta2, eps):
    """(param, m, v) after one AdamW update at step `step` (>= 1); float64, inputs untouched."""
    if step < 1:
        raise ValueError(f"AdamW step index must be >= 1, got {step}")
    param = np.asarray(param, np.float64) * (1.0 - lr * weight_decay)
    grad = np.asarray(grad, np.float64)
    m = beta1 * np.asarray(m, np.float64) + (1.0 - beta1) * grad
    v = beta2 * np.asarray(v, np.float64) + (1.0 - beta2) * grad * grad
    m_hat = m / (1.0 - beta1**step)
    v_hat = v / (1.0 - beta2**step)
    return param - lr * m_hat / (np.sqrt(v_hat) + eps), m, v


def adamw_step_objects(state: dict, grads: dict, active, *, lr_grids, lr_mlps, weight_decay_grids,
                       weight_decay_mlps, beta1, beta2, eps) -> dict:
    """New state after one batched update.

    state: `ObjectModels.state_dict()`-style dict ([K, n] per group and per `adam_m_/adam_v_` moment,
    `steps` [K], `frozen` [K, 2]); grads: group -> [K, n]; active: [K] (nonzero = update).
    """
    new = {key: np.array(value, dtype=np.float64 if key not in ("steps", "frozen") else value.dtype)
           for key, value in state.items()}
    active = np.asarray(active) != 0
    for k in np.flatnonzero(active):
        t = int(state["steps"][k]) + 1
        for group in PARAMETER_GROUPS:
            is_grid = group in GRID_GROUPS
            if state["frozen"][k, 0 if is_grid else 1]:
                continue
            new[group][k], new[f"adam_m_{group}"][k], new[f"adam_v_{group}"][k] = adamw_update(
                state[group][k], grads[group][k], state[f"adam_m_{group}"][k], state[f"adam_v_{group}"][k], t,
                lr_grids if is_grid else lr_mlps, weight_decay_grids if is_grid else weight_decay_mlps,
                beta1, beta2, eps)
        new["steps"][k] = t
    return new
