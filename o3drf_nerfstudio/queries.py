"""Query and canonical texts, and their embeddings, as the viewer's text boxes and the 3D query set them."""

from __future__ import annotations

import logging
import threading
from typing import Callable, Dict, Optional, Sequence, Tuple

import torch
from jaxtyping import Float

from o3drf_nerfstudio.encoders.base import ImageTextEncoder
from o3drf_nerfstudio.relevancy import parse_queries

LOGGER = logging.getLogger(__name__)


def _as_list(texts: Sequence[str] | str) -> list[str]:
    return parse_queries(texts) if isinstance(texts, str) else [t.strip() for t in texts if t.strip()]


class QueryTexts:
    """The current positives (queries) and negatives (canonical phrases).

    The text encoder is built on first use from a factory, so constructing a model loads no weights; encodings
    are cached per text, so retyping a query in the viewer costs nothing.
    """

    def __init__(self, canonical: Sequence[str]) -> None:
        self.queries: list[str] = []
        self.canonical: list[str] = _as_list(canonical)
        self.encoder_factory: Optional[Callable[[], ImageTextEncoder]] = None
        self._encoder: Optional[ImageTextEncoder] = None
        self._cache: dict[str, torch.Tensor] = {}
        self._lock = threading.Lock()  # the viewer's callbacks run on another thread than rendering

    @property
    def has_queries(self) -> bool:
        return bool(self.queries)

    def set_queries(self, texts: Sequence[str] | str) -> None:
        self.queries = _as_list(texts)

    def set_canonical(self, texts: Sequence[str] | str) -> None:
        canonical = _as_list(texts)
        if not canonical:
            LOGGER.warning("At least one canonical phrase is needed; keeping %s", self.canonical)
            return
        self.canonical = canonical

    def _embed(self, texts: Sequence[str], device: torch.device | str) -> torch.Tensor:
        with self._lock:
            missing = [t for t in dict.fromkeys(texts) if t not in self._cache]
            if missing:
                if self._encoder is None:
                    if self.encoder_factory is None:
                        raise RuntimeError("No text encoder: the model was not built by its pipeline")
                    self._encoder = self.encoder_factory()
                for text, embedding in zip(missing, self._encoder.encode_text(missing)):
                    self._cache[text] = embedding.detach().float().cpu()
            return torch.stack([self._cache[t] for t in texts]).to(device)

    def encode_now(self, queries: Sequence[str], device: torch.device | str) -> Tuple[torch.Tensor, torch.Tensor]:
        """(positives [Q, D], negatives [C, D]) for the given queries and the current canonical phrases."""
        queries = _as_list(queries)
        if not queries:
            raise ValueError("Empty query: give at least one non-empty text")
        return self._embed(queries, device), self._embed(self.canonical, device)

    def encoded(self, device: torch.device | str) -> Optional[Tuple[torch.Tensor, torch.Tensor]]:
        """The current queries' embeddings, or None when there is no query."""
        queries = list(self.queries)
        if not queries:
            return None
        return self.encode_now(queries, device)


def relevancy_outputs(
    scores: Float[torch.Tensor, "Q *pixels"], rgb: Float[torch.Tensor, "*pixels 3"], composite_threshold: float
) -> Dict[str, torch.Tensor]:
    """The camera outputs both methods show for a set of queries: ``relevancy_<i>`` per query and ``composited``
    (the image dimmed, with a turbo heat map where the best query's relevancy exceeds the threshold)."""
    from nerfstudio.utils import colormaps

    result = {f"relevancy_{i}": scores[i][..., None] for i in range(scores.shape[0])}
    best = scores.max(dim=0).values[..., None]
    heat = colormaps.apply_colormap(best, colormaps.ColormapOptions(colormap="turbo"))
    result["composited"] = torch.where(best > composite_threshold, 0.5 * rgb + 0.5 * heat, rgb * 0.3)
    return result


def relevancy_images(outputs: Dict[str, torch.Tensor]) -> Dict[str, torch.Tensor]:
    """Turbo-coloured ``relevancy_<i>`` outputs, for the evaluation images nerfstudio logs."""
    from nerfstudio.utils import colormaps

    return {
        name: colormaps.apply_colormap(value, colormaps.ColormapOptions(colormap="turbo"))
        for name, value in outputs.items()
        if name.startswith("relevancy_")
    }


def viewer_text_boxes(texts: QueryTexts):
    """The viewer's two text boxes (queries, canonical phrases) bound to ``texts``; a model keeps them as
    attributes, where nerfstudio's viewer finds them."""
    from nerfstudio.viewer.viewer_elements import ViewerText

    query_box = ViewerText(
        name="Queries (;-separated)", default_value="", cb_hook=lambda el: texts.set_queries(el.value),
        hint="e.g. mug; spoon",
    )
    canonical_box = ViewerText(
        name="Canonical phrases (;-separated)", default_value="; ".join(texts.canonical),
        cb_hook=lambda el: texts.set_canonical(el.value),
    )
    return query_box, canonical_box
