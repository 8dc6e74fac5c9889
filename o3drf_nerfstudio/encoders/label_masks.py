"""SAM-like errors on exact instance masks, for the label segmenter's realistic supervision.

SAM's automatic masks of one object differ from view to view: a boundary a few pixels inside or outside the
object, two touching objects returned as one mask, an object missed, a part (a handle, a face of a box)
returned as an extra, smaller mask. ``imperfect_masks`` applies those four errors to the exact masks of one
view, with probabilities and sizes from the config and every draw from one seeded generator, in this order:

1. each object's mask is missed with ``miss_probability``;
2. each pair of surviving masks that touch (within ``merge_gap_px``) and whose areas are within
   ``merge_min_area_ratio`` of each other becomes one mask with ``merge_probability`` (a mask merges once);
3. each resulting mask's boundary moves by ``r`` pixels, ``r`` uniform in ``boundary_shift_px`` (negative:
   erosion, positive: dilation, by a disc);
4. each single-object mask gets, with ``part_probability``, an extra part mask: the share ``f`` of its pixels
   (``f`` uniform in ``part_area_fraction``) beyond a line of random direction.

Masks left empty (a thin object eroded away) are dropped. Which objects a mask holds travels with it as a
``RegionLabel``, so the encoder can embed a merged mask as a crop holding both objects and a part as a noisy
version of its object.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np
from jaxtyping import Bool

REGION_PREFIX = "o3drf-region:"
"""Marks a label that describes a merged or part mask instead of naming one class."""


@dataclass(frozen=True)
class RegionLabel:
    """What one mask holds: the classes in it with their shares of its area, and whether it is a part.

    ``Segmentation.labels`` carries strings, and the target builder may rebuild a Segmentation from them, so a
    region travels as its ``text()``: the plain class name for a whole single object (what the clean segmenter
    gives), a prefixed JSON record otherwise.
    """

    components: tuple[tuple[str, float], ...]
    part: bool = False

    def text(self) -> str:
        if len(self.components) == 1 and not self.part:
            return self.components[0][0]
        record = {"components": [[name, share] for name, share in self.components], "part": self.part}
        return REGION_PREFIX + json.dumps(record, sort_keys=True)

    @classmethod
    def parse(cls, text: str) -> "RegionLabel":
        if not text.startswith(REGION_PREFIX):
            return cls(((text, 1.0),))
        try:
            record = json.loads(text[len(REGION_PREFIX) :])
            components = tuple((str(name), float(share)) for name, share in record["components"])
            part = bool(record["part"])
        except (ValueError, KeyError, TypeError) as error:
            raise ValueError(f"malformed region label {text!r}: {error!r}") from error
        if not components:
            raise ValueError(f"region label {text!r} holds no class")
        return cls(components, part)


@dataclass(frozen=True)
class MaskErrors:
    """The four error rates and sizes (see the module docstring); all zero gives the exact masks back."""

    miss_probability: float = 0.0
    boundary_shift_px: tuple[int, int] = (0, 0)
    merge_probability: float = 0.0
    merge_gap_px: int = 1
    merge_min_area_ratio: float = 0.0
    part_probability: float = 0.0
    part_area_fraction: tuple[float, float] = (0.25, 0.5)

    def __post_init__(self) -> None:
        for name in ("miss_probability", "merge_probability", "part_probability", "merge_min_area_ratio"):
            value = getattr(self, name)
            if not 0.0 <= value <= 1.0:
                raise ValueError(f"label segmenter: {name} must lie in [0, 1], got {value}")
        low, high = self.boundary_shift_px
        if low > high:
            raise ValueError(
                f"label segmenter: boundary_shift_px must be (low, high) with low <= high, got {self.boundary_shift_px}"
            )
        low, high = self.part_area_fraction
        if not 0.0 < low <= high < 1.0:
            raise ValueError(
                f"label segmenter: part_area_fraction must be (low, high) with 0 < low <= high < 1, got {(low, high)}"
            )
        if self.merge_gap_px < 0:
            raise ValueError(f"label segmenter: merge_gap_px must be >= 0, got {self.merge_gap_px}")


def _disc(radius: int) -> np.ndarray:
    return cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * radius + 1, 2 * radius + 1))


def shift_boundary(mask: Bool[np.ndarray, "H W"], shift_px: int) -> Bool[np.ndarray, "H W"]:
    """Dilate (``shift_px > 0``) or erode (``< 0``) by a disc of radius ``|shift_px|``; the image border does
    not erode (a mask cut by the frame keeps its edge there, as SAM's does)."""
    if shift_px == 0:
        return mask
    image = mask.astype(np.uint8)
    operation = cv2.dilate if shift_px > 0 else cv2.erode
    return operation(image, _disc(abs(shift_px)), borderType=cv2.BORDER_REPLICATE).astype(bool)


def _touch(a: Bool[np.ndarray, "H W"], b: Bool[np.ndarray, "H W"], gap_px: int) -> bool:
    grown = cv2.dilate(a.astype(np.uint8), _disc(gap_px)).astype(bool) if gap_px > 0 else a
    return bool(np.any(grown & b))


def part_of(mask: Bool[np.ndarray, "H W"], fraction: float, angle: float) -> Bool[np.ndarray, "H W"]:
    """The ``fraction`` of the mask's pixels that lie furthest along the direction ``angle`` (radians)."""
    ys, xs = np.nonzero(mask)
    projection = xs * np.cos(angle) + ys * np.sin(angle)
    count = max(1, int(round(fraction * len(xs))))
    chosen = np.argsort(-projection, kind="stable")[:count]
    part = np.zeros_like(mask)
    part[ys[chosen], xs[chosen]] = True
    return part


def imperfect_masks(
    masks: Bool[np.ndarray, "M H W"], names: Sequence[str], errors: MaskErrors, rng: np.random.Generator
) -> tuple[Bool[np.ndarray, "K H W"], list[RegionLabel]]:
    """The exact masks of one view (one per object, named) with SAM-like errors; every draw comes from ``rng``.

    The number of draws does not depend on earlier outcomes, so each error's rate is what was configured
    independently of the others.
    """
    count = len(names)
    if masks.shape[0] != count:
        raise ValueError(f"{masks.shape[0]} masks for {count} names")
    missed = rng.random(count) < errors.miss_probability
    pairs = [(i, j) for i in range(count) for j in range(i + 1, count)]
    merge_draws = rng.random(len(pairs))
    low, high = errors.boundary_shift_px
    shifts = rng.integers(low, high + 1, size=count)
    part_draws = rng.random(count)
    part_fractions = rng.uniform(*errors.part_area_fraction, size=count)
    part_angles = rng.uniform(0.0, 2.0 * np.pi, size=count)

    areas = masks.sum(axis=(1, 2), dtype=np.int64)
    merged_into = list(range(count))  # a merged pair is kept at its lower index
    taken = missed.copy()
    for (i, j), draw in zip(pairs, merge_draws, strict=True):
        if taken[i] or taken[j] or draw >= errors.merge_probability:
            continue
        if min(areas[i], areas[j]) < errors.merge_min_area_ratio * max(areas[i], areas[j]):
            continue
        if _touch(masks[i], masks[j], errors.merge_gap_px):
            merged_into[j] = i
            taken[i] = taken[j] = True

    regions: list[np.ndarray] = []
    labels: list[RegionLabel] = []
    for i in range(count):
        if missed[i] or merged_into[i] != i:
            continue
        members = [k for k in range(count) if merged_into[k] == i]
        mask = np.any(masks[members], axis=0)
        total = float(sum(areas[k] for k in members))
        label = RegionLabel(tuple((names[k], float(areas[k]) / total) for k in members))
        mask = shift_boundary(mask, int(shifts[i]))
        if not mask.any():
            continue
        regions.append(mask)
        labels.append(label)
        if len(members) == 1 and part_draws[i] < errors.part_probability:
            part = part_of(mask, float(part_fractions[i]), float(part_angles[i]))
            regions.append(part)
            labels.append(RegionLabel(label.components, part=True))
    stacked = np.stack(regions) if regions else np.zeros((0, *masks.shape[1:]), dtype=bool)
    return stacked, labels
