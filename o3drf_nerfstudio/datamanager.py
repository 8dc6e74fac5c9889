"""The o3drf-nerf datamanager: nerfstudio's VanillaDataManager plus per-ray language and DINO targets.

Targets are built (or read from the cache) only when training (``test_mode == "val"``): the viewer and the
evaluation tools load a trained model with ``test_mode`` "test"/"inference" and never touch SAM, CLIP or DINO.
The backends are loaded only if some image's targets are not cached, after every needed backend's weights are
checked. The dataset folder is checked as soon as it is set on the config: ``ns-train`` sets ``--data`` on it
before it writes the run's ``config.yml``, so a wrong folder leaves no run folder behind.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Dict, Literal, Optional, Tuple, Type, Union

import numpy as np
import numpy.typing as npt
import torch
import tyro

from nerfstudio.cameras.rays import RayBundle
from nerfstudio.data.datamanagers.base_datamanager import VanillaDataManager, VanillaDataManagerConfig
from nerfstudio.data.datasets.base_dataset import InputDataset
from nerfstudio.utils.rich_utils import CONSOLE

from o3drf_nerfstudio.backends import BackendsConfig
from o3drf_nerfstudio.pixel_targets import PixelTargets
from o3drf_nerfstudio.targets.builder import IMAGE_DECODE_ERRORS, build_training_targets
from o3drf_nerfstudio.targets.lazy_backends import LazyBackend, lazy_weights_backend
from o3drf_nerfstudio.training_inputs import check_training_data, dataparser_default_data, unreadable_image_error
from o3drf_nerfstudio.widths import METADATA_KEY, widths_metadata


@dataclass
class O3DRFDataManagerConfig(VanillaDataManagerConfig):
    _target: Type = field(default_factory=lambda: O3DRFDataManager)
    backends: tyro.conf.Suppress[Optional[BackendsConfig]] = None
    """Set by the pipeline from ``--pipeline.backends``; not a flag of its own."""

    def __post_init__(self) -> None:
        super().__post_init__()
        # The dataparser's own default (nerfstudio's: the working directory) is no user's choice: nerfstudio
        # reports it later if nothing else is given.
        data = self.data
        if data is None and self.dataparser.data != dataparser_default_data(self.dataparser):
            data = self.dataparser.data
        if data is not None:
            check_training_data(self.dataparser, data)

    def __setattr__(self, name: str, value: Any) -> None:
        # ns-train's main() copies --data here before it saves the config; the dataclass __init__ sets it before
        # the dataparser exists, and __post_init__ checks that case. yaml/deepcopy restore __dict__ directly.
        if name == "data" and value is not None and "dataparser" in self.__dict__:
            check_training_data(self.dataparser, value)
        super().__setattr__(name, value)


class O3DRFInputDataset(InputDataset):
    """nerfstudio's dataset, naming the training image it cannot decode (PIL's message names no file)."""

    def get_numpy_image(self, image_idx: int) -> npt.NDArray[np.uint8]:
        try:
            return super().get_numpy_image(image_idx)
        except IMAGE_DECODE_ERRORS as error:
            raise unreadable_image_error(Path(self._dataparser_outputs.image_filenames[image_idx]), error) from error


class O3DRFDataManager(VanillaDataManager[O3DRFInputDataset]):
    config: O3DRFDataManagerConfig

    def __init__(
        self,
        config: O3DRFDataManagerConfig,
        device: Union[torch.device, str] = "cpu",
        test_mode: Literal["test", "val", "inference"] = "val",
        world_size: int = 1,
        local_rank: int = 0,
        **kwargs,
    ):
        if config.backends is None:
            raise ValueError("O3DRFDataManager needs backends; build it through O3DRFPipelineConfig")
        self.backends = config.backends
        self.pixel_targets: Optional[PixelTargets] = None
        check_training_data(config.dataparser, config.data if config.data is not None else config.dataparser.data)
        super().__init__(config, device, test_mode, world_size, local_rank, **kwargs)
        # The model is built from the dataset's metadata: it needs the widths, never the backends' weights.
        self.train_dataset.metadata[METADATA_KEY] = widths_metadata(self.backends.embedding_dim, self.backends.dense_dim)

    def setup_train(self):
        super().setup_train()
        if self.test_mode == "val":
            self.pixel_targets = self._load_targets()

    def _lazy_backends(self, cache_root: Path) -> Tuple[LazyBackend, LazyBackend, Optional[LazyBackend]]:
        """SAM, OpenCLIP and DINO keyed by their weights' content and loaded only if needed; the label backends
        (no weights, built in an instant) as they are."""
        backends, device, data = self.backends, str(self.device), self.config.dataparser.data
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

    def _load_targets(self) -> PixelTargets:
        image_paths = list(self.train_dataparser_outputs.image_filenames)
        cache_root = self.backends.cache_root(self.config.dataparser.data)
        CONSOLE.print(f"[bold]o3drf targets[/bold] for {len(image_paths)} images, cache: {cache_root}")
        segmenter, encoder, extractor = self._lazy_backends(cache_root)
        image_targets, dense_targets = build_training_targets(
            image_paths, segmenter, encoder, extractor, cache_root, overlap_policy=self.backends.overlap_policy
        )
        dense = None if dense_targets is None else [d.features for d in dense_targets]
        cameras = self.train_dataset.cameras
        camera_sizes = torch.cat([cameras.height, cameras.width], dim=-1)
        targets = PixelTargets(image_targets, camera_sizes, dense)
        if targets.embedding_dim not in (0, self.backends.embedding_dim):
            raise ValueError(
                f"cached embeddings are {targets.embedding_dim}-d but the encoder gives {self.backends.embedding_dim}-d"
            )
        if torch.cuda.is_available():
            torch.cuda.empty_cache()  # SAM/CLIP/DINO were released by the build
        return targets.to(self.device)

    def next_train(self, step: int) -> Tuple[RayBundle, Dict]:
        ray_bundle, batch = super().next_train(step)
        if self.pixel_targets is not None:
            language, valid, dense = self.pixel_targets.lookup(batch["indices"])
            batch["language"] = language
            batch["language_valid"] = valid
            if dense is not None:
                batch["dino"] = dense
        return ray_bundle, batch
