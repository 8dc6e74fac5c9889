"""How the datamanager tells the model its field widths: through the dataset metadata nerfstudio passes on.

The model needs only the widths (embedding, DINO), never the backends or their weights.
"""

from __future__ import annotations

from typing import Any

METADATA_KEY = "o3drf"


def widths_metadata(embedding_dim: int, dino_dim: int) -> dict[str, int]:
    return {"embedding_dim": int(embedding_dim), "dino_dim": int(dino_dim)}


def read_widths(metadata: dict[str, Any]) -> tuple[int, int]:
    widths = metadata.get(METADATA_KEY)
    if widths is None:
        raise ValueError("o3drf models must be built by their pipeline (the dataset metadata has no o3drf widths)")
    return int(widths["embedding_dim"]), int(widths["dino_dim"])
