"""Training images -> cached supervision targets (SAM masks -> crops -> CLIP table; DINO features).

Each image is looked up in the cache first and computed only when its entry is missing or invalid; every
computed entry is written before the next image starts, so an interrupted build resumes where it stopped.
"""

from __future__ import annotations

import io
import logging
from pathlib import Path
from typing import Callable, List, Mapping, Sequence, Tuple, TypeVar, Union

import numpy as np
from jaxtyping import Float16, Int32, UInt8
from PIL import Image
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

from o3drf_nerfstudio.encoders.base import DenseFeatureExtractor, ImageTextEncoder, Segmentation, Segmenter
from o3drf_nerfstudio.targets.assign import OVERLAP_POLICIES, assign_mask_ids
from o3drf_nerfstudio.targets.cache import (
    DENSE_KIND,
    LANGUAGE_KIND,
    CacheEntryError,
    DenseTargets,
    ImageTargets,
    entry_key,
    entry_path,
    load_entry,
    read_dense_targets,
    read_image_targets,
    remove_stale_temp_files,
    save_dense_targets,
    save_image_targets,
    sha256_hex,
    validate_dense_targets,
    validate_image_targets,
)
from o3drf_nerfstudio.training_inputs import unreadable_image_error

LOGGER = logging.getLogger(__name__)
MAX_LISTED_IMAGES = 10
IMAGE_DECODE_ERRORS = (OSError, SyntaxError, ValueError)
"""What PIL raises for a damaged file (truncated: OSError; a broken PNG chunk: SyntaxError)."""

PathLike = Union[str, Path]
EntryT = TypeVar("EntryT")


def load_rgb(data: bytes, path: Path) -> UInt8[np.ndarray, "H W 3"]:
    """Decode like nerfstudio does (no EXIF rotation), dropping alpha and expanding grey to RGB."""
    try:
        with Image.open(io.BytesIO(data)) as image:
            return np.asarray(image.convert("RGB"), dtype=np.uint8)
    except IMAGE_DECODE_ERRORS as error:
        raise unreadable_image_error(path, error) from error


def image_size(data: bytes, path: Path) -> Tuple[int, int]:
    """(H, W) from the header only, so cached images are never decoded."""
    try:
        with Image.open(io.BytesIO(data)) as image:
            return int(image.height), int(image.width)
    except IMAGE_DECODE_ERRORS as error:
        raise unreadable_image_error(path, error) from error


def _progress_bar(enabled: bool) -> Progress:
    return Progress(
        TextColumn("[bold]{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TextColumn("cached {task.fields[cached]}, computed {task.fields[computed]}"),
        TimeElapsedColumn(),
        TimeRemainingColumn(),
        disable=not enabled,
    )


def _build_entries(
    image_paths: Sequence[Path],
    folder: Path,
    kind: str,
    settings: Mapping[str, object],
    read: Callable[[Path, str, Tuple[int, int]], EntryT],
    compute: Callable[[UInt8[np.ndarray, "H W 3"], Path], EntryT],
    save: Callable[[Path, str, EntryT, Tuple[int, int]], None],
    progress: bool,
) -> List[EntryT]:
    entries: List[EntryT] = []
    cached = computed = 0
    remove_stale_temp_files(folder)
    with _progress_bar(progress) as bar:
        task = bar.add_task(f"{kind} targets", total=len(image_paths), cached=0, computed=0)
        for image_path in image_paths:
            data = image_path.read_bytes()
            size = image_size(data, image_path)
            key = entry_key(kind, sha256_hex(data), settings)
            file = entry_path(folder, key)
            entry = load_entry(file, lambda path: read(path, key, size))
            if entry is None:
                entry = compute(load_rgb(data, image_path), image_path)
                save(file, key, entry, size)
                computed += 1
            else:
                cached += 1
            entries.append(entry)
            bar.update(task, advance=1, cached=cached, computed=computed)
    LOGGER.info("%s targets: %d read from %s, %d computed", kind, cached, folder, computed)
    return entries


def _nonempty_masks(
    segmentation: Segmentation, image_shape: Tuple[int, int], image_path: Path, segmenter: Segmenter
) -> Segmentation:
    """The segmentation without masks that cover no pixel (they have no crop to embed)."""
    masks = segmentation.masks
    if masks.shape[1:] != image_shape:
        raise ValueError(
            f"{type(segmenter).__name__} returned masks of size {masks.shape[1:]} for '{image_path}' "
            f"of size {image_shape}"
        )
    nonempty = masks.any(axis=(1, 2))
    if nonempty.all():
        return segmentation
    labels = segmentation.labels
    if labels is not None:
        labels = [label for label, keep in zip(labels, nonempty) if keep]
    return Segmentation(masks=masks[nonempty], labels=labels)


def compute_image_targets(
    image: UInt8[np.ndarray, "H W 3"],
    image_path: Path,
    segmenter: Segmenter,
    encoder: ImageTextEncoder,
    overlap_policy: str = "smallest",
) -> ImageTargets:
    """Segment, assign each pixel one mask, embed every mask (empty masks are dropped first)."""
    segmentation = _nonempty_masks(segmenter.segment(image, image_path), image.shape[:2], image_path, segmenter)
    mask_ids = assign_mask_ids(segmentation.masks, overlap_policy)
    if segmentation.num_masks == 0:
        table = np.zeros((0, encoder.embedding_dim), dtype=np.float16)
    else:
        table = encoder.encode_regions(image, segmentation).detach().float().cpu().numpy().astype(np.float16)
    targets = ImageTargets(mask_ids=mask_ids, table=table)
    try:
        validate_image_targets(targets, image.shape[:2], encoder.embedding_dim)
    except CacheEntryError as error:
        raise RuntimeError(f"{type(encoder).__name__} gave unusable targets for '{image_path}': {error}") from error
    return targets


def build_image_targets(
    image_paths: Sequence[PathLike],
    segmenter: Segmenter,
    encoder: ImageTextEncoder,
    cache_dir: Path,
    overlap_policy: str = "smallest",
    progress: bool = True,
) -> List[ImageTargets]:
    """Language targets of each image, from ``cache_dir/language/`` or computed and stored there.

    Images where the segmenter finds nothing get all -1 ids and an empty table (one warning lists them).
    """
    if overlap_policy not in OVERLAP_POLICIES:
        raise ValueError(f"unknown overlap policy '{overlap_policy}'; choose one of {OVERLAP_POLICIES}")
    image_paths = [Path(path) for path in image_paths]
    settings = {"segmenter": segmenter.cache_key(), "encoder": encoder.cache_key(), "overlap_policy": overlap_policy}
    targets = _build_entries(
        image_paths,
        Path(cache_dir) / LANGUAGE_KIND,
        LANGUAGE_KIND,
        settings,
        read=lambda path, key, size: read_image_targets(path, key, size, encoder.embedding_dim),
        compute=lambda image, path: compute_image_targets(image, path, segmenter, encoder, overlap_policy),
        save=lambda path, key, entry, size: save_image_targets(path, key, entry),
        progress=progress,
    )
    without_masks = [str(path) for path, entry in zip(image_paths, targets) if entry.num_masks == 0]
    if without_masks:
        listed = ", ".join(without_masks[:MAX_LISTED_IMAGES])
        more = f" and {len(without_masks) - MAX_LISTED_IMAGES} more" if len(without_masks) > MAX_LISTED_IMAGES else ""
        LOGGER.warning(
            "%d images have no masks; their pixels carry no language target: %s%s", len(without_masks), listed, more
        )
    return targets


def compute_dense_targets(
    image: UInt8[np.ndarray, "H W 3"], image_path: Path, extractor: DenseFeatureExtractor
) -> DenseTargets:
    features = extractor.extract(image).detach().float().cpu().numpy().astype(np.float16)
    targets = DenseTargets(features=features)
    try:
        validate_dense_targets(targets, extractor.feature_dim)
    except CacheEntryError as error:
        raise RuntimeError(f"{type(extractor).__name__} gave unusable features for '{image_path}': {error}") from error
    return targets


def build_dense_targets(
    image_paths: Sequence[PathLike],
    extractor: DenseFeatureExtractor,
    cache_dir: Path,
    progress: bool = True,
) -> List[DenseTargets]:
    """DINO features of each image, from ``cache_dir/dense/`` or computed and stored there."""
    return _build_entries(
        [Path(path) for path in image_paths],
        Path(cache_dir) / DENSE_KIND,
        DENSE_KIND,
        {"extractor": extractor.cache_key()},
        read=lambda path, key, size: read_dense_targets(path, key, size, extractor.feature_dim),
        compute=lambda image, path: compute_dense_targets(image, path, extractor),
        save=save_dense_targets,
        progress=progress,
    )


def concat_tables(
    targets: Sequence[ImageTargets],
) -> Tuple[Float16[np.ndarray, "N D"], List[Int32[np.ndarray, "H W"]]]:
    """One table for all images and each image's ids into it: ``global = offset(image) + local``, -1 stays -1.

    A ray's target is then ``table[global_ids[image][y, x]]`` (``np.stack`` the maps when sizes agree).
    """
    if not targets:
        raise ValueError("concat_tables needs at least one image's targets")
    widths = {int(t.table.shape[1]) for t in targets}
    if len(widths) != 1:
        raise ValueError(f"embedding tables disagree on the width: {sorted(widths)}")
    counts = np.array([t.num_masks for t in targets], dtype=np.int64)
    offsets = np.cumsum(counts) - counts
    global_ids = [
        np.where(t.mask_ids >= 0, t.mask_ids.astype(np.int64) + offset, -1).astype(np.int32)
        for t, offset in zip(targets, offsets)
    ]
    table = np.concatenate([t.table for t in targets], axis=0).astype(np.float16)
    return table, global_ids
