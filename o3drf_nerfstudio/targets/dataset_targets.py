"""A dataset's training targets from the ``--pipeline.backends`` config, shared by ``ns-train`` and ``o3drf-targets``.

Both build the same images (the dataparser's train split) with the same backends into the same cache folder, so
whatever ``o3drf-targets`` built, training finds cached.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

from nerfstudio.data.dataparsers.base_dataparser import DataParserConfig

from o3drf_nerfstudio.backends import BackendsConfig
from o3drf_nerfstudio.targets.lazy_backends import LazyBackend, lazy_weights_backend
from o3drf_nerfstudio.targets.ranks import RankGroup
from o3drf_nerfstudio.targets.sharded import RankedTargets, build_targets_across_ranks


def lazy_target_backends(
    backends: BackendsConfig, device: str, data: Path, cache_root: Path
) -> tuple[LazyBackend, LazyBackend, LazyBackend | None]:
    """SAM, OpenCLIP and DINO keyed by their weights' content and loaded only if needed; the label backends
    (no weights, built in an instant) as they are."""
    if backends.segmenter == "sam":
        segmenter = lazy_weights_backend(backends.sam, lambda: backends.make_segmenter(device, data), cache_root)
    else:
        segmenter = LazyBackend.loaded(backends.make_segmenter(device, data))
    if backends.image_text_encoder == "openclip":
        encoder = lazy_weights_backend(
            backends.openclip, lambda: backends.make_image_text_encoder(device), cache_root, backends.embedding_dim
        )
    else:
        encoder = LazyBackend.loaded(backends.make_image_text_encoder(device))
    extractor = None
    if backends.dense_features == "dino":
        extractor = lazy_weights_backend(
            backends.dino, lambda: backends.make_dense_extractor(device), cache_root, backends.dense_dim
        )
    return segmenter, encoder, extractor


def training_image_paths(dataparser: DataParserConfig) -> list[Path]:
    """The images ``ns-train`` trains on: the dataparser's train split (``dataparser.data`` set)."""
    outputs = dataparser.setup().get_dataparser_outputs(split="train")
    return [Path(path) for path in outputs.image_filenames]


def build_dataset_targets(
    image_paths: Sequence[Path],
    backends: BackendsConfig,
    data: Path,
    device: str,
    ranks: RankGroup,
    progress: bool = True,
    keep_entries: bool = True,
) -> RankedTargets:
    """The targets of ``image_paths`` (of the dataset at ``data``) in ``backends``' cache, sharded over ``ranks``."""
    cache_root = backends.cache_root(data)
    segmenter, encoder, extractor = lazy_target_backends(backends, device, data, cache_root)
    return build_targets_across_ranks(
        image_paths,
        segmenter,
        encoder,
        extractor,
        cache_root,
        ranks,
        overlap_policy=backends.overlap_policy,
        progress=progress,
        keep_entries=keep_entries,
    )
