"""LERF's relevancy score (paper eq. 3), evaluated for several queries in one batched call.

``relevancy = min_j exp(T s_q) / (exp(T s_q) + exp(T s_cj))`` with ``s = <embedding, text>``. The pairwise
softmax is ``sigmoid(T (s_q - s_cj))`` (the same number without overflow), and since the sigmoid is monotonic
the minimum over canonical phrases is the sigmoid at the most similar one: ``sigmoid(T (s_q - max_j s_cj))``.
That keeps the work at one ``[P, Q]`` matmul instead of a ``[P, Q, C]`` tensor.
"""

from __future__ import annotations

import torch
from jaxtyping import Float

from o3drf_nerfstudio.paper_constants import LERF_TEMPERATURE


def relevancy(
    embeddings: Float[torch.Tensor, "*batch D"],
    positives: Float[torch.Tensor, "Q D"],
    negatives: Float[torch.Tensor, "C D"],
    temperature: float = LERF_TEMPERATURE,
) -> Float[torch.Tensor, " Q *batch"]:
    """Relevancy of each embedding to each positive (query) text against all negatives (canonical phrases).

    Embeddings and texts are expected unit-norm (the caller normalises rendered embeddings); the score is
    not renormalised here so that the same function serves points and pixels.
    """
    if positives.shape[0] == 0:
        return embeddings.new_zeros((0, *embeddings.shape[:-1]))
    if negatives.shape[0] == 0:
        raise ValueError("relevancy needs at least one canonical (negative) phrase")
    if embeddings.is_cuda and embeddings.dtype in (torch.float16, torch.bfloat16):
        return relevancy_by_margins(embeddings, positives, negatives, temperature)
    dtype = torch.promote_types(embeddings.dtype, torch.float32)
    flat = embeddings.reshape(-1, embeddings.shape[-1]).to(dtype)
    sim_pos = flat @ positives.to(dtype).T  # [P, Q]
    sim_neg = flat @ negatives.to(dtype).T  # [P, C]
    hardest_negative = sim_neg.max(dim=-1, keepdim=True).values  # [P, 1]
    score = torch.sigmoid(temperature * (sim_pos - hardest_negative)).T  # [Q, P]
    return score.reshape(positives.shape[0], *embeddings.shape[:-1])


def relevancy_by_margins(
    embeddings: Float[torch.Tensor, "*batch D"],
    positives: Float[torch.Tensor, "Q D"],
    negatives: Float[torch.Tensor, "C D"],
    temperature: float = LERF_TEMPERATURE,
) -> Float[torch.Tensor, " Q *batch"]:
    """The same score as ``sigmoid(T min_j <e, q - c_j>)``: one matmul with the Q x C text differences, in the
    embeddings' own dtype (no float32 copy of them).

    ``relevancy`` takes this path for half-precision CUDA embeddings (baked fp16 features): the margins are small
    numbers that fp16 keeps to ~1e-4, where raw similarities near 0.5-1 would each lose up to 2.4e-4, and the
    3D query over a million baked features is faster (BENCHMARKS.md, "Bake and 3D query").
    """
    flat = embeddings.reshape(-1, embeddings.shape[-1])
    differences = (positives.float()[:, None, :] - negatives.float()[None, :, :]).reshape(-1, positives.shape[1])
    margins = flat @ differences.to(flat.dtype).T  # [P, Q * C]
    closest = margins.reshape(flat.shape[0], positives.shape[0], negatives.shape[0]).amin(dim=-1)
    score = torch.sigmoid(temperature * closest.float()).T
    return score.reshape(positives.shape[0], *embeddings.shape[:-1])


def parse_queries(text: str) -> list[str]:
    """``"mug; spoon ;"`` -> ``["mug", "spoon"]``: the viewer's ``;``-separated query box."""
    return [part.strip() for part in text.split(";") if part.strip()]
