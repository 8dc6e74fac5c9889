"""The o3drf-nerf pipeline: hands the chosen backends to the datamanager (targets) and the model (text)."""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import partial
from typing import Literal, Optional, Type

from torch.cuda.amp.grad_scaler import GradScaler

from nerfstudio.pipelines.base_pipeline import VanillaPipeline, VanillaPipelineConfig

from o3drf_nerfstudio.backends import BackendsConfig
from o3drf_nerfstudio.datamanager import O3DRFDataManagerConfig


@dataclass
class O3DRFPipelineConfig(VanillaPipelineConfig):
    _target: Type = field(default_factory=lambda: O3DRFPipeline)
    backends: BackendsConfig = field(default_factory=BackendsConfig)
    """Segmenter, image-text encoder, DINO and the target cache."""


class O3DRFPipeline(VanillaPipeline):
    config: O3DRFPipelineConfig

    def __init__(
        self,
        config: O3DRFPipelineConfig,
        device: str,
        test_mode: Literal["test", "val", "inference"] = "val",
        world_size: int = 1,
        local_rank: int = 0,
        grad_scaler: Optional[GradScaler] = None,
    ):
        if not isinstance(config.datamanager, O3DRFDataManagerConfig):
            raise TypeError(
                f"o3drf-nerf needs an O3DRFDataManagerConfig, got {type(config.datamanager).__name__}"
            )
        config.datamanager.backends = config.backends
        super().__init__(config, device, test_mode, world_size, local_rank, grad_scaler)
        self.model.set_text_encoder_factory(partial(config.backends.make_image_text_encoder, str(device)))
