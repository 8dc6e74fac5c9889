"""The o3drf-nerf pipeline: hands the chosen backends to the datamanager (targets) and the model (text).

Under ``ns-train --machine.num-devices N`` (nerfstudio's launcher, one process per device) the model is wrapped
in DDP as nerfstudio does it: the language field is a submodule of the model, so its gradients are averaged
with nerfacto's. Every rank's language loss is part of its graph on every step (a batch without any masked
pixel gives an exact zero that still has one), which DDP needs: a parameter that got no gradient on one rank
would leave the others waiting. The datamanager builds the targets sharded over the ranks before the model
exists.
"""

from __future__ import annotations

import typing
from dataclasses import dataclass, field
from functools import partial
from typing import Literal

import torch.distributed as dist
from nerfstudio.models.base_model import Model
from nerfstudio.pipelines.base_pipeline import Pipeline, VanillaPipeline, VanillaPipelineConfig
from torch.cuda.amp.grad_scaler import GradScaler
from torch.nn.parallel import DistributedDataParallel as DDP

from o3drf_nerfstudio.backends import BackendsConfig
from o3drf_nerfstudio.datamanager import O3DRFDataManagerConfig


@dataclass
class O3DRFPipelineConfig(VanillaPipelineConfig):
    _target: type = field(default_factory=lambda: O3DRFPipeline)
    backends: BackendsConfig = field(default_factory=BackendsConfig)
    """Segmenter, image-text encoder, DINO and the target cache."""


class O3DRFPipelineBase(VanillaPipeline):
    """Both o3drf pipelines. ``__init__`` is adapted from nerfstudio 1.1.5's VanillaPipeline.__init__ (the same steps
    in its order), with the method's own checks first (``check_config``) and its inputs in the model step
    (``build_model``); the model gets the text encoder of the configured backends, and DDP gets ``device_ids`` only
    on CUDA (``distribute_model``)."""

    def __init__(
        self,
        config: VanillaPipelineConfig,
        device: str,
        test_mode: Literal["test", "val", "inference"] = "val",
        world_size: int = 1,
        local_rank: int = 0,
        grad_scaler: GradScaler | None = None,
    ):
        self.check_config(config, test_mode)
        start_pipeline(self, config, device, test_mode, world_size, local_rank)
        self.datamanager.to(device)
        assert self.datamanager.train_dataset is not None, "Missing input dataset"
        self.build_model(device, grad_scaler)
        self.model.to(device)
        self.model.set_text_encoder_factory(partial(config.backends.make_image_text_encoder, str(device)))
        distribute_model(self, device, world_size, local_rank)

    def check_config(self, config: VanillaPipelineConfig, test_mode: str) -> None:
        """Refuse a config this method cannot run, before anything is built."""

    def build_model(self, device: str, grad_scaler: GradScaler | None) -> None:
        """``setup_model`` with the method's inputs."""
        raise NotImplementedError


class O3DRFPipeline(O3DRFPipelineBase):
    config: O3DRFPipelineConfig

    def check_config(self, config: VanillaPipelineConfig, test_mode: str) -> None:
        if not isinstance(config.datamanager, O3DRFDataManagerConfig):
            raise TypeError(f"o3drf-nerf needs an O3DRFDataManagerConfig, got {type(config.datamanager).__name__}")
        config.datamanager.backends = config.backends  # the datamanager builds the targets with them

    def build_model(self, device: str, grad_scaler: GradScaler | None) -> None:
        metadata = self.datamanager.train_dataparser_outputs.metadata
        seed_points = (metadata["points3D_xyz"], metadata["points3D_rgb"]) if "points3D_xyz" in metadata else None
        setup_model(self, self.config, device, grad_scaler, seed_points=seed_points)


def start_pipeline(
    pipeline: VanillaPipeline,
    config: VanillaPipelineConfig,
    device: str,
    test_mode: Literal["test", "val", "inference"],
    world_size: int,
    local_rank: int,
) -> None:
    """The first steps of nerfstudio 1.1.5's ``VanillaPipeline.__init__`` (both o3drf pipelines take them): the base
    module, the config, the datamanager."""
    Pipeline.__init__(pipeline)
    pipeline.config = config
    pipeline.test_mode = test_mode
    pipeline.datamanager = config.datamanager.setup(
        device=device, test_mode=test_mode, world_size=world_size, local_rank=local_rank
    )


def setup_model(
    pipeline: VanillaPipeline,
    config: VanillaPipelineConfig,
    device: str,
    grad_scaler: GradScaler | None,
    **method_inputs,
) -> None:
    """The model step of nerfstudio 1.1.5's ``VanillaPipeline.__init__``: the model sized by the training dataset,
    plus what the method adds (the NeRF's seed points; the splat's Gaussians and its NeRF)."""
    dataset = pipeline.datamanager.train_dataset
    pipeline._model = config.model.setup(
        scene_box=dataset.scene_box,
        num_train_data=len(dataset),
        metadata=dataset.metadata,
        device=device,
        grad_scaler=grad_scaler,
        **method_inputs,
    )


def distribute_model(pipeline: VanillaPipeline, device: str, world_size: int, local_rank: int) -> None:
    """The last steps of nerfstudio 1.1.5's ``VanillaPipeline.__init__``: under several ranks the model is wrapped in
    DDP and the ranks wait for each other. DDP gets ``device_ids`` only on CUDA: torch refuses them for a CPU
    module, which a gloo run on CPUs has."""
    pipeline.world_size = world_size
    if world_size > 1:
        on_cuda = str(device).startswith("cuda")
        device_ids = [local_rank] if on_cuda else None
        pipeline._model = typing.cast(Model, DDP(pipeline._model, device_ids=device_ids, find_unused_parameters=True))
        if on_cuda:
            dist.barrier(device_ids=device_ids)
        else:
            dist.barrier()
