"""Which mask's embedding each pixel is supervised with, where a segmenter's masks overlap.

SAM's automatic masks nest (a mug, its handle, the table under it), so a pixel may lie in several masks.
Each pixel takes exactly one mask, chosen by an overlap policy:

- ``"smallest"`` (default): the mask of smallest area wins, so a part beats the whole that contains it and a
  small object on a large surface keeps its own embedding.
- ``"largest"``: the mask of largest area wins, favouring whole objects over their parts.

Equal areas go to the lower mask index. The map holds the ORIGINAL mask index (row of the embedding table that
the encoder produced in mask order), so ``table[mask_ids[y, x]]`` is a pixel's target with no remapping;
``-1`` marks pixels no mask covers. A mask that loses every one of its pixels to others keeps its table row:
``masks_without_pixels`` lists those.
"""

from __future__ import annotations

import numpy as np
from jaxtyping import Bool, Int

OVERLAP_POLICIES = ("smallest", "largest")
NO_MASK = -1


def mask_priority(masks: Bool[np.ndarray, " M H W"], policy: str = "smallest") -> Int[np.ndarray, " M"]:
    """Mask indices from the one that wins an overlap to the one that loses every overlap."""
    if policy not in OVERLAP_POLICIES:
        raise ValueError(f"unknown overlap policy '{policy}'; choose one of {OVERLAP_POLICIES}")
    areas = masks.sum(axis=(1, 2), dtype=np.int64)
    signed_area = areas if policy == "smallest" else -areas
    # lexsort sorts by the last key first: area, then index for ties.
    return np.lexsort((np.arange(masks.shape[0]), signed_area))


def assign_mask_ids(masks: Bool[np.ndarray, "M H W"], policy: str = "smallest") -> Int[np.ndarray, "H W"]:
    """int32 map of the owning mask's index per pixel, ``-1`` where no mask covers it."""
    if masks.ndim != 3 or masks.dtype != np.bool_:
        raise ValueError(f"masks must be a bool array [M, H, W], got {masks.dtype} {masks.shape}")
    mask_ids = np.full(masks.shape[1:], NO_MASK, dtype=np.int32)
    # Paint from the lowest priority to the highest so that the winner is written last.
    for index in mask_priority(masks, policy)[::-1]:
        mask_ids[masks[index]] = index
    return mask_ids


def masks_without_pixels(mask_ids: Int[np.ndarray, " H W"], num_masks: int) -> Int[np.ndarray, " K"]:
    """Indices in ``[0, num_masks)`` that own no pixel of ``mask_ids`` (their table rows supervise nothing)."""
    owned = np.zeros(num_masks, dtype=bool)
    owned[np.unique(mask_ids[mask_ids >= 0])] = True
    return np.flatnonzero(~owned)
