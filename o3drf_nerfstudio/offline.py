"""Constructing a model must never reach the network.

nerfacto and splatfacto build torchmetrics' LPIPS in ``populate_modules``, and LPIPS downloads torchvision's
AlexNet weights in its constructor. ``deferred_lpips()`` swaps in ``LazyLPIPS`` for the duration of that call:
LPIPS is then built the first time an image metric needs it, and if its weights cannot be had the metric is
reported as NaN with one warning instead of failing the run.
"""

from __future__ import annotations

import contextlib
import logging
from collections.abc import Iterator

import torch

LOGGER = logging.getLogger(__name__)


class LazyLPIPS:
    """Callable like torchmetrics' LPIPS; a plain object so it adds nothing to the model's state dict."""

    def __init__(self, **kwargs) -> None:
        self._kwargs = kwargs
        self._metric: torch.nn.Module | None = None
        self._unavailable = False

    def __call__(self, preds: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        if self._unavailable:
            return torch.tensor(float("nan"))
        if self._metric is None:
            from torchmetrics.image.lpip import LearnedPerceptualImagePatchSimilarity

            try:
                self._metric = LearnedPerceptualImagePatchSimilarity(**self._kwargs)
            except Exception as error:  # offline: the AlexNet weights are not cached
                self._unavailable = True
                LOGGER.warning(
                    "LPIPS is unavailable (%s); reporting it as NaN. Its AlexNet weights come from torchvision "
                    "(python -c 'import torchvision; torchvision.models.alexnet(weights=\"DEFAULT\")' on a "
                    "machine with network fills the torch hub cache).",
                    error.__class__.__name__,
                )
                return torch.tensor(float("nan"))
        self._metric = self._metric.to(preds.device)
        return self._metric(preds, target)


@contextlib.contextmanager
def deferred_lpips() -> Iterator[None]:
    """Make ``torchmetrics.image.lpip.LearnedPerceptualImagePatchSimilarity`` lazy inside the block."""
    import torchmetrics.image.lpip as lpip_module

    original = lpip_module.LearnedPerceptualImagePatchSimilarity
    lpip_module.LearnedPerceptualImagePatchSimilarity = LazyLPIPS  # type: ignore[misc,assignment]
    try:
        yield
    finally:
        lpip_module.LearnedPerceptualImagePatchSimilarity = original  # type: ignore[misc]
