"""The language and DINO losses as plain functions on tensors.

Point-wise (paper eq. 4): ``L_PS = -mean_rays sum_i w_i <F(x_i), phi_gt>`` on the top-k samples of each ray,
with ``F(x_i)`` unit-norm and ``w_i`` detached. The DINO regulariser is point-wise too:
``mean_rays sum_i w_i ||D(x_i) - d_gt||^2``. The rendered variants are LERF's (huber on the rendered,
normalised embedding; MSE on the rendered DINO feature), kept for the paper's ablation (table 5).
Rays whose pixel has no language target (no mask) are excluded; with no valid ray the loss is an exact zero that
still has a graph, so the optimiser step is well defined. Every pixel has a DINO feature, so the DINO losses average
over every ray.
"""

from __future__ import annotations

import torch
from jaxtyping import Bool, Float

LERF_HUBER_DELTA = 1.25


def _mean_over_valid(per_ray: Float[torch.Tensor, " R"], valid: Bool[torch.Tensor, " R"]) -> torch.Tensor:
    if not bool(valid.any()):
        return per_ray.sum() * 0.0
    return per_ray[valid].mean()


def pointwise_semantic_loss(
    weights: Float[torch.Tensor, "R K 1"],
    point_embeddings: Float[torch.Tensor, "R K D"],
    targets: Float[torch.Tensor, "R D"],
    valid: Bool[torch.Tensor, " R"],
) -> torch.Tensor:
    """``-mean_{valid rays} sum_i w_i <F(x_i), phi_gt>`` (weights are detached here)."""
    similarity = (point_embeddings * targets[:, None, :].to(point_embeddings.dtype)).sum(dim=-1)  # [R, K]
    per_ray = -(weights.detach()[..., 0] * similarity).sum(dim=-1)
    return _mean_over_valid(per_ray, valid)


def pointwise_dino_loss(
    weights: Float[torch.Tensor, "R K 1"],
    point_features: Float[torch.Tensor, "R K C"],
    targets: Float[torch.Tensor, "R C"],
) -> torch.Tensor:
    """``mean_rays sum_i w_i ||D(x_i) - d_gt||^2``."""
    squared = ((point_features - targets[:, None, :].to(point_features.dtype)) ** 2).sum(dim=-1)  # [R, K]
    return (weights.detach()[..., 0] * squared).sum(dim=-1).mean()


def rendered_language_loss(
    rendered: Float[torch.Tensor, " R D"], targets: Float[torch.Tensor, " R D"], valid: Bool[torch.Tensor, " R"]
) -> torch.Tensor:
    """LERF's loss: huber (delta 1.25) between the rendered, normalised embedding and the target, summed over D."""
    per_ray = torch.nn.functional.huber_loss(
        rendered, targets.to(rendered.dtype), delta=LERF_HUBER_DELTA, reduction="none"
    ).sum(dim=-1)
    return _mean_over_valid(per_ray, valid)


def rendered_dino_loss(rendered: Float[torch.Tensor, " R C"], targets: Float[torch.Tensor, " R C"]) -> torch.Tensor:
    """LERF's DINO loss: squared error of the rendered feature, summed over C, averaged over the rays."""
    return ((rendered - targets.to(rendered.dtype)) ** 2).sum(dim=-1).mean()
