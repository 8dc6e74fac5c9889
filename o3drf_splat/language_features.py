"""The splat's language features: baked once from the NeRF's field at the Gaussian centres, rendered in one of
three representations (``feature_render_mode``), and turned into relevancy.

- ``exact``: the D-dimensional baked features themselves.
- ``subspace``: their coefficients in an orthonormal basis of the span of the field's final linear layer
  ``[W | b]`` (every feature is ``normalize(W h + b)``, so this loses nothing; k = rank <= hidden + 1).
- ``pca``: coefficients in the top-k uncentred principal directions of the baked features (approximate).

Rendering alpha-composites whichever channels are chosen; relevancy reads the result through
``feature_subspace.relevancy_from_coefficients`` (or plain ``relevancy`` for ``exact``), so several queries cost
one matmul on the rendered image. The basis is derived from what the checkpoint stores (the baked features
and the field's ``[W | b]``), so switching modes on a trained run needs no NeRF.
"""

from __future__ import annotations

import time
from typing import Literal

import torch
import torch.nn.functional as F
from jaxtyping import Float
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn

from nerfstudio.utils.rich_utils import CONSOLE

from o3drf_nerfstudio.relevancy import relevancy
from o3drf_splat.feature_subspace import exact_span_basis, pca_basis, project, relevancy_from_coefficients

FeatureRenderMode = Literal["exact", "subspace", "pca"]
MODE_CODES = {"exact": 0, "subspace": 1, "pca": 2}
"""How the mode is stored in the checkpoint (a buffer holds a tensor, not a string)."""


def _synchronize(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


@torch.no_grad()
def bake_language(
    language_field,
    centres: Float[torch.Tensor, "N 3"],
    chunk_size: int = 1 << 18,
    progress: bool = True,
) -> tuple[Float[torch.Tensor, "N D"], float]:
    """Unit-norm ``F(x)`` at the centres (float32, on the field's device) and the seconds it took."""
    device = next(language_field.parameters()).device
    centres = centres.to(device)
    columns = (TextColumn("[bold]baking language"), BarColumn(), MofNCompleteColumn())
    _synchronize(device)
    start = time.perf_counter()
    chunks = []
    with Progress(*columns, disable=not progress or len(centres) <= chunk_size, transient=True) as bar:
        task = bar.add_task("centres", total=len(centres))
        for chunk in centres.split(chunk_size):
            chunks.append(language_field(chunk, with_dino=False)["language"].float())
            bar.update(task, advance=len(chunk))
    features = torch.cat(chunks) if chunks else centres.new_zeros((0, language_field.embedding_dim))
    _synchronize(device)
    seconds = time.perf_counter() - start
    CONSOLE.log(f"Baked {len(features)} language features of width {features.shape[1]} in {1e3 * seconds:.1f} ms")
    return features, seconds


def language_head(language_field) -> Float[torch.Tensor, "D h1"]:
    """``[W | b]`` of the field's final linear layer: every feature it produces lies in the span of these columns."""
    linear = language_field.final_linear
    return torch.cat([linear.weight.detach().float(), linear.bias.detach().float()[:, None]], dim=1)


def feature_basis(
    mode: FeatureRenderMode,
    baked: Float[torch.Tensor, "N D"],
    head: Float[torch.Tensor, "D h1"],
    pca_components: int,
) -> Float[torch.Tensor, "D k"]:
    """The rendering basis of ``mode``; ``exact`` has none (``k = 0``)."""
    if mode == "exact":
        return baked.new_zeros((baked.shape[1], 0), dtype=torch.float32)
    if mode == "subspace":
        return exact_span_basis(head[:, :-1], head[:, -1]).float()
    if mode == "pca":
        return pca_basis(baked.float(), pca_components).float()
    raise ValueError(f"unknown feature_render_mode {mode!r}: choose exact, subspace or pca")


def coefficients(baked: Float[torch.Tensor, "N D"], basis: Float[torch.Tensor, "D k"]) -> Float[torch.Tensor, "N k"]:
    """``U^T f`` of the stored (possibly fp16) features, so every mode starts from the same baked numbers."""
    return project(baked.float(), basis.to(baked.device))


def feature_relevancy(
    mode: FeatureRenderMode,
    channels: Float[torch.Tensor, "*batch C"],
    basis: Float[torch.Tensor, "D k"],
    positives: Float[torch.Tensor, "Q D"],
    negatives: Float[torch.Tensor, "Cn D"],
) -> Float[torch.Tensor, "Q *batch"]:
    """Relevancy of rendered (or per-centre) channels of ``mode``: features for ``exact``, coefficients otherwise.

    Both normalise first, so a pixel no Gaussian reached (all zeros) scores the same in every mode.
    """
    channels = channels.float()
    if mode == "exact":
        return relevancy(F.normalize(channels, dim=-1), positives, negatives)
    return relevancy_from_coefficients(channels, basis.to(channels.device), positives, negatives)
