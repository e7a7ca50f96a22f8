"""Float64 reference of the per-ray and per-object training losses (paper supplementary).

Per ray: L_depth = M_gt |D_gt - D| / sqrt(V + eps) (only where D_gt > 0; sqrt(V + eps) is a
stop-gradient constant, as in vMAP), L_col = M_gt sum_ch |C_gt - C|, L_mask = |M_gt - M|.
Per object: loss_k = sum_r w_r (L_depth + lambda_col L_col + lambda_mask L_mask) / sum_r w_r
(0 for an object without rays). The step's loss is sum_k loss_k, not a mean over objects, so one
object's update does not depend on how many others share the batch (AdamW is scale-invariant in
any case, up to its epsilon).
"""
from __future__ import annotations

import numpy as np

from kernels.host.losses import TERM_NAMES, LossConfig

__all__ = ["LossConfig", "TERM_NAMES", "depth_normaliser", "ray_losses", "object_terms"]


def depth_normaliser(variance, config: LossConfig):
    """sqrt(V + eps_v): the depth term's divisor, a constant for differentiation (stop-gradient)."""
    return np.sqrt(variance + config.depth_variance_epsilon)


def ray_losses(color, depth, mask, variance, target_rgb, target_depth, target_mask, config: LossConfig,
               sigma=None):
    """Per-ray (L_depth, L_col, L_mask) and their gradients (dC [R,3], dD [R], dM [R]) of
    L_depth + lambda_col L_col + lambda_mask L_mask.

    sigma: the depth normaliser to use instead of depth_normaliser(variance) — finite differences
    freeze it at the unperturbed point to match the stop-gradient."""
    if sigma is None:
        sigma = depth_normaliser(variance, config)
    valid_depth = (target_depth > 0.0).astype(np.float64)
    depth_residual = target_depth - depth
    loss_depth = valid_depth * target_mask * np.abs(depth_residual) / sigma
    loss_color = target_mask * np.sum(np.abs(target_rgb - color), axis=1)
    loss_mask = np.abs(target_mask - mask)
    d_depth = -valid_depth * target_mask * np.sign(depth_residual) / sigma
    d_color = -config.color_weight * target_mask[:, None] * np.sign(target_rgb - color)
    d_mask = -config.mask_weight * np.sign(target_mask - mask)
    return (loss_depth, loss_color, loss_mask), (d_color, d_depth, d_mask)


def object_terms(losses, ray_weight, config: LossConfig) -> np.ndarray:
    """[4] (depth, color, mask, total) weighted means over one object's rays."""
    total_weight = float(np.sum(ray_weight))
    if total_weight <= 0.0:
        return np.zeros(4)
    depth, color, mask = (float(np.sum(ray_weight * term)) / total_weight for term in losses)
    return np.array([depth, color, mask, depth + config.color_weight * color + config.mask_weight * mask])
