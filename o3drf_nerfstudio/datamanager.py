"""The o3drf-nerf datamanager: nerfstudio's VanillaDataManager plus per-ray language and DINO targets.

Targets are built (or read from the cache) only when training (``test_mode == "val"``): the viewer and the
evaluation tools load a trained model with ``test_mode`` "test"/"inference" and never touch SAM, CLIP or DINO.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Dict, Literal, Optional, Tuple, Type, Union

import torch
import tyro

from nerfstudio.cameras.rays import RayBundle
from nerfstudio.data.datamanagers.base_datamanager import VanillaDataManager, VanillaDataManagerConfig
from nerfstudio.utils.rich_utils import CONSOLE

from o3drf_nerfstudio.backends import BackendsConfig
from o3drf_nerfstudio.pixel_targets import PixelTargets
from o3drf_nerfstudio.targets.builder import build_dense_targets, build_image_targets
from o3drf_nerfstudio.widths import METADATA_KEY, widths_metadata


@dataclass
class O3DRFDataManagerConfig(VanillaDataManagerConfig):
    _target: Type = field(default_factory=lambda: O3DRFDataManager)
    backends: tyro.conf.Suppress[Optional[BackendsConfig]] = None
    """Set by the pipeline from ``--pipeline.backends``; not a flag of its own."""


class O3DRFDataManager(VanillaDataManager):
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
        super().__init__(config, device, test_mode, world_size, local_rank, **kwargs)
        # The model is built from the dataset's metadata: it needs the widths, never the backends' weights.
        self.train_dataset.metadata[METADATA_KEY] = widths_metadata(self.backends.embedding_dim, self.backends.dense_dim)

    def setup_train(self):
        super().setup_train()
        if self.test_mode == "val":
            self.pixel_targets = self._load_targets()

    def _load_targets(self) -> PixelTargets:
        image_paths = list(self.train_dataparser_outputs.image_filenames)
        cache_root = self.backends.cache_root(self.config.dataparser.data)
        CONSOLE.print(f"[bold]o3drf targets[/bold] for {len(image_paths)} images, cache: {cache_root}")
        device = str(self.device)
        segmenter = self.backends.make_segmenter(device, self.config.dataparser.data)
        encoder = self.backends.make_image_text_encoder(device)
        image_targets = build_image_targets(
            image_paths, segmenter, encoder, cache_root, overlap_policy=self.backends.overlap_policy
        )
        del segmenter, encoder  # free SAM/CLIP memory before training
        dense = None
        extractor = self.backends.make_dense_extractor(device)
        if extractor is not None:
            dense = [d.features for d in build_dense_targets(image_paths, extractor, cache_root)]
            del extractor
        cameras = self.train_dataset.cameras
        camera_sizes = torch.cat([cameras.height, cameras.width], dim=-1)
        targets = PixelTargets(image_targets, camera_sizes, dense)
        if targets.embedding_dim not in (0, self.backends.embedding_dim):
            raise ValueError(
                f"cached embeddings are {targets.embedding_dim}-d but the encoder gives {self.backends.embedding_dim}-d"
            )
        if torch.cuda.is_available():
            torch.cuda.empty_cache()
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
