"""The paper's numbers that the code uses, in one place: every module that needs one imports it from here.

Thresholds are the appendix's table 9 ("Selected Thresholds"): a point (3D) or pixel (2D) whose relevancy exceeds
the threshold belongs to the queried object. Rows are the paper's methods, ours as ``nerf`` (o3drf-NeRF) and
``splat`` (o3drf-3DGS); the competitors' values are kept to re-score their outputs under the same protocol.
"""

from __future__ import annotations

DATASETS = ("replica", "lerf", "3dovs")

PAPER_THRESHOLDS: dict[str, dict[str, float]] = {
    "lerf": {"replica": 0.50, "lerf": 0.50, "3dovs": 0.50},
    "opennerf": {"replica": 0.50, "lerf": 0.50, "3dovs": 0.50},
    "nerf": {"replica": 0.55, "lerf": 0.60, "3dovs": 0.55},
    "legaussians": {"replica": 0.50, "lerf": 0.50, "3dovs": 0.50},
    "langsplat": {"replica": 0.40, "lerf": 0.40, "3dovs": 0.40},
    "splat": {"replica": 0.60, "lerf": 0.60, "3dovs": 0.55},
}

PAPER_NERF_THRESHOLD = PAPER_THRESHOLDS["nerf"]["replica"]
"""o3drf-nerf's 3D query threshold (Replica), the default of its 3D query and of its viewer's slider."""
PAPER_SPLAT_THRESHOLD = PAPER_THRESHOLDS["splat"]["replica"]
"""o3drf-splat's 3D query threshold (Replica), the default of its 3D query and of its viewer's slider."""

PAPER_NUM_POINTS = 30_000
"""Points exported per query for meshing (the paper exports 30K points for the NeRF)."""

DEFAULT_CANONICAL_PHRASES = ("object", "things", "stuff", "texture")
"""The negatives of the relevancy score (LERF's canonical phrases, paper eq. 3)."""
LERF_TEMPERATURE = 10.0
"""The temperature of the relevancy score's pairwise softmax (LERF's, paper eq. 3)."""


def paper_threshold(method: str, dataset: str) -> float:
    """The paper's threshold for ``method`` (``nerf`` / ``splat`` for ours) on ``dataset``."""
    if method not in PAPER_THRESHOLDS:
        raise ValueError(f"no paper threshold for method {method!r}; known: {sorted(PAPER_THRESHOLDS)}")
    if dataset not in DATASETS:
        raise ValueError(f"no paper threshold for dataset {dataset!r}; known: {list(DATASETS)}")
    return PAPER_THRESHOLDS[method][dataset]
