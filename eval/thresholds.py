"""The relevancy thresholds of the paper's quantitative results (appendix table 9, "Selected Thresholds"),
used as the evaluation commands' defaults.

A point (3D) or pixel (2D) whose relevancy exceeds the threshold belongs to the queried object. Rows are the
paper's methods, ours as ``nerf`` (o3drf-NeRF) and ``splat`` (o3drf-3DGS); the competitors' values are kept to
re-score their outputs under the same protocol.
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


def paper_threshold(method: str, dataset: str) -> float:
    """The paper's threshold for ``method`` (``nerf`` / ``splat`` for ours) on ``dataset``."""
    if method not in PAPER_THRESHOLDS:
        raise ValueError(f"no paper threshold for method {method!r}; known: {sorted(PAPER_THRESHOLDS)}")
    if dataset not in DATASETS:
        raise ValueError(f"no paper threshold for dataset {dataset!r}; known: {list(DATASETS)}")
    return PAPER_THRESHOLDS[method][dataset]
