"""Pictures of a scored relevancy map: the map itself and how its thresholded mask meets the ground truth.

The left half shows the relevancy in [0, 1] with matplotlib's turbo colour map (blue 0, red 1); the right half
the outcome of every pixel at the threshold: white where the prediction and the ground truth agree on the object
(true positive), red where only the prediction has it (false positive), blue where only the ground truth has it
(false negative), black elsewhere. A grey column of ``GAP_PX`` separates the halves.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from jaxtyping import Bool, Float, UInt8

from o3drf_eval.atomic import atomic_file

GAP_PX = 2
TRUE_POSITIVE = (255, 255, 255)
FALSE_POSITIVE = (230, 40, 40)
FALSE_NEGATIVE = (40, 90, 240)
GAP_GREY = (128, 128, 128)


def turbo(relevancy: Float[np.ndarray, "H W"]) -> UInt8[np.ndarray, "H W 3"]:
    """The relevancy, clipped to [0, 1], in the turbo colour map."""
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib import colormaps

    return (colormaps["turbo"](np.clip(relevancy, 0.0, 1.0))[..., :3] * 255).astype(np.uint8)


def outcome_image(prediction: Bool[np.ndarray, "H W"], truth: Bool[np.ndarray, "H W"]) -> UInt8[np.ndarray, "H W 3"]:
    image = np.zeros((*truth.shape, 3), dtype=np.uint8)
    image[prediction & truth] = TRUE_POSITIVE
    image[prediction & ~truth] = FALSE_POSITIVE
    image[~prediction & truth] = FALSE_NEGATIVE
    return image


def side_by_side(left: UInt8[np.ndarray, "H W 3"], right: UInt8[np.ndarray, "H W 3"]) -> UInt8[np.ndarray, "H W2 3"]:
    """Two pictures of one height, a grey column of ``GAP_PX`` between them."""
    gap = np.tile(np.asarray(GAP_GREY, dtype=np.uint8), (left.shape[0], GAP_PX, 1))
    return np.concatenate([left, gap, right], axis=1)


def relevancy_picture(
    relevancy: Float[np.ndarray, "H W"], truth: Bool[np.ndarray, "H W"], threshold: float
) -> UInt8[np.ndarray, "H W2 3"]:
    """The map and its outcome at ``threshold`` (strictly above it is the prediction, as the metrics count it)."""
    return side_by_side(turbo(relevancy), outcome_image(relevancy > threshold, truth))


def save_png(path: Path, image: UInt8[np.ndarray, "H W 3"]) -> Path:
    from PIL import Image

    with atomic_file(path) as handle:
        Image.fromarray(image).save(handle, format="PNG")
    return Path(path)
