"""A k-dimensional basis for rendered language features, so a real-time relevancy map renders k channels, not 512.

Relevancy (paper eq. 3) reads a rendered embedding ``phi`` only through ``<phi, t>`` for the text embeddings ``t``
and through ``||phi||`` (it is normalised first). If every baked feature lies in the span of an orthonormal
``U [D, k]``, so does any alpha-composited mix of them, and with ``z = U^T phi``:
``<phi, t> = <z, U^T t>`` and ``||phi|| = ||z||``. Rendering ``z`` (k channels) therefore gives the same relevancy
as rendering ``phi`` (D channels), texts need not lie in the span, and only ``U^T t`` is precomputed per query.

Two ways to get ``U``:

- ``exact_span_basis``: features of the form ``normalize(W h + b)`` (a language field's last linear layer) lie in
  ``span(columns of W, b)``; its orthonormal basis makes the shortcut exact, with ``k = rank([W | b]) <= h + 1``.
- ``pca_basis``: any features, approximately: the top-k right singular vectors of the *uncentred* feature matrix.
  Eckart-Young: that subspace minimises ``sum ||phi - U U^T phi||^2``, the error of the raw vectors, hence of both
  dot products with arbitrary texts and norms. Centred PCA minimises the error around the mean instead; CLIP
  embeddings share a large common component, which centring would drop from the basis (its dot products with
  texts are not constant, so it cannot be dropped from the relevancy). ``explained_energy`` tells how much of
  ``sum ||phi||^2`` a basis keeps, to choose k.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from jaxtyping import Float

from o3drf_nerfstudio.relevancy import TextEmbeddings, relevancy

GRAM_CHUNK_ROWS = 1 << 16
"""Rows per chunk when accumulating ``F^T F`` (1M x 512 fp16 features never need a float64 copy)."""


def exact_span_basis(
    weight: Float[torch.Tensor, "D h"],
    bias: Float[torch.Tensor, " D"] | None = None,
    rtol: float | None = None,
) -> Float[torch.Tensor, "D k"]:
    """Orthonormal basis of ``span(columns of weight, bias)``; k is its numerical rank.

    Singular values below ``rtol * largest`` count as zero; the default ``max(D, h + 1) * eps(weight.dtype)`` (as
    ``numpy.linalg.matrix_rank``) treats the rounding noise of a float32 low-rank product as zero.
    """
    if weight.ndim != 2:
        raise ValueError(f"weight must be [D, h] (output features x inputs), got {tuple(weight.shape)}")
    if bias is not None and bias.numel() != weight.shape[0]:
        raise ValueError(f"bias must have D={weight.shape[0]} entries, got {bias.numel()}")
    columns = weight if bias is None else torch.cat([weight, bias.reshape(-1, 1).to(weight.dtype)], dim=1)
    left, singular_values, _ = torch.linalg.svd(columns.double(), full_matrices=False)
    if singular_values.numel() == 0 or singular_values[0] == 0:
        raise ValueError("weight (and bias) are all zero: the features span no subspace")
    if rtol is None:
        rtol = max(columns.shape) * torch.finfo(weight.dtype).eps
    rank = int((singular_values > rtol * singular_values[0]).sum())
    return left[:, :rank].to(_basis_dtype(weight.dtype))


def pca_basis(features: Float[torch.Tensor, "N D"], k: int) -> Float[torch.Tensor, "D k"]:
    """Top-k right singular vectors of the uncentred ``features`` (see the module docstring for why uncentred).

    Computed as the top eigenvectors of ``F^T F`` accumulated in float64 over row chunks, so memory is
    ``O(D^2)`` beyond the features themselves.
    """
    if features.ndim != 2:
        raise ValueError(f"features must be [N, D], got {tuple(features.shape)}")
    if not 1 <= k <= features.shape[1]:
        raise ValueError(f"k must be in [1, D={features.shape[1]}], got {k}")
    gram = features.new_zeros((features.shape[1], features.shape[1]), dtype=torch.float64)
    for chunk in features.split(GRAM_CHUNK_ROWS):
        chunk = chunk.double()
        gram += chunk.T @ chunk
    _, eigenvectors = torch.linalg.eigh(gram)  # ascending eigenvalues
    return eigenvectors[:, -k:].flip(-1).to(_basis_dtype(features.dtype))


def project(
    features: Float[torch.Tensor, "*batch D"], basis: Float[torch.Tensor, "D k"]
) -> Float[torch.Tensor, "*batch k"]:
    """Coefficients ``z = U^T phi``: what gets baked into, and rendered from, the Gaussians instead of ``phi``.

    Texts are projected the same way: ``<U z, t> = <z, U^T t>`` holds for any ``t``, in the span or not."""
    return features.to(basis.dtype) @ basis


def relevancy_from_coefficients(
    coefficients: Float[torch.Tensor, "*batch k"], basis: Float[torch.Tensor, "D k"], texts: TextEmbeddings
) -> Float[torch.Tensor, " Q *batch"]:
    """LERF relevancy of the features ``U z`` computed from ``z`` alone.

    ``z`` is normalised first (``||U z|| = ||z||`` since U is orthonormal), exactly as a rendered embedding is
    normalised before ``relevancy``; a pixel no Gaussian reached (``z = 0``) stays 0, as with
    ``F.normalize`` on the full feature.
    """
    if coefficients.shape[-1] != basis.shape[1]:
        raise ValueError(f"coefficients have {coefficients.shape[-1]} channels, the basis has k={basis.shape[1]}")
    return relevancy(F.normalize(coefficients, dim=-1), *texts.map(lambda text: project(text, basis)))


def explained_energy(features: Float[torch.Tensor, "N D"], basis: Float[torch.Tensor, "D k"]) -> float:
    """Share of ``sum ||phi||^2`` inside ``span(U)``: ``sum ||U^T phi||^2 / sum ||phi||^2`` (1.0 = lossless)."""
    total, kept = 0.0, 0.0
    basis = basis.double()
    for chunk in features.split(GRAM_CHUNK_ROWS):
        chunk = chunk.double()
        total += float((chunk * chunk).sum())
        kept += float((chunk @ basis).square().sum())
    if total == 0.0:
        raise ValueError("features are all zero: explained energy is undefined")
    return kept / total


def _basis_dtype(feature_dtype: torch.dtype) -> torch.dtype:
    """Bases are at least float32: fp16 baked features would lose the orthonormality the identities rely on."""
    return torch.promote_types(feature_dtype, torch.float32)
