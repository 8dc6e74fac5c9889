"""Scale-free crops: one square image per object mask, background blacked out.

The crop is the mask's bounding box with every pixel outside the mask set to the background value, padded to
a square with that same value so that CLIP's resize + centre crop sees the whole object (a non-square crop
would be cut on its long side) and nothing of its surroundings (a plain bounding box mixes in neighbours).
"""

from __future__ import annotations

import numpy as np
from jaxtyping import Bool, UInt8


def mask_bounding_box(mask: Bool[np.ndarray, "H W"]) -> tuple[int, int, int, int]:
    """``(top, left, bottom, right)``, all inclusive, of the True pixels; ValueError for an empty mask."""
    rows = np.flatnonzero(mask.any(axis=1))
    if rows.size == 0:
        raise ValueError("cannot crop to an empty mask (it covers no pixel)")
    cols = np.flatnonzero(mask.any(axis=0))
    return int(rows[0]), int(cols[0]), int(rows[-1]), int(cols[-1])


def tight_crop(
    image: UInt8[np.ndarray, "H W 3"], mask: Bool[np.ndarray, "H W"], background: int = 0
) -> UInt8[np.ndarray, "S S 3"]:
    """The masked object on a square of ``background``, S = the longer side of the mask's bounding box.

    The object is centred; when the padding is odd the extra pixel goes below / to the right.
    """
    if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
        raise ValueError(f"image must be uint8 [H, W, 3], got {image.dtype} {image.shape}")
    if mask.shape != image.shape[:2] or mask.dtype != np.bool_:
        raise ValueError(f"mask must be bool {image.shape[:2]}, got {mask.dtype} {mask.shape}")
    if not 0 <= background <= 255:
        raise ValueError(f"background must be a uint8 value in [0, 255], got {background}")
    top, left, bottom, right = mask_bounding_box(mask)
    height, width = bottom - top + 1, right - left + 1
    object_pixels = np.where(
        mask[top : bottom + 1, left : right + 1, None], image[top : bottom + 1, left : right + 1], np.uint8(background)
    )
    side = max(height, width)
    square = np.full((side, side, 3), background, dtype=np.uint8)
    row0, col0 = (side - height) // 2, (side - width) // 2
    square[row0 : row0 + height, col0 : col0 + width] = object_pixels
    return square


def masked_square_crops(
    image: UInt8[np.ndarray, "H W 3"], masks: Bool[np.ndarray, "M H W"], background: int = 0
) -> list[UInt8[np.ndarray, "S S 3"]]:
    """``tight_crop`` of each mask, in mask order (the squares differ in size)."""
    if masks.ndim != 3:
        raise ValueError(f"masks must be [M, H, W], got shape {masks.shape}")
    return [tight_crop(image, mask, background) for mask in masks]
