"""The registered ``o3drf-nerf`` method (entry point group ``nerfstudio.method_configs``)."""

from __future__ import annotations

from nerfstudio.cameras.camera_optimizers import CameraOptimizerConfig
from nerfstudio.configs.base_config import ViewerConfig
from nerfstudio.data.dataparsers.nerfstudio_dataparser import NerfstudioDataParserConfig
from nerfstudio.engine.optimizers import AdamOptimizerConfig
from nerfstudio.engine.schedulers import ExponentialDecaySchedulerConfig
from nerfstudio.engine.trainer import TrainerConfig
from nerfstudio.plugins.types import MethodSpecification

from o3drf_nerfstudio.datamanager import O3DRFDataManagerConfig
from o3drf_nerfstudio.model import O3DRFModelConfig
from o3drf_nerfstudio.pipeline import O3DRFPipelineConfig


def _adam(lr: float, lr_final: float, max_steps: int) -> dict:
    return {
        "optimizer": AdamOptimizerConfig(lr=lr, eps=1e-15),
        "scheduler": ExponentialDecaySchedulerConfig(lr_final=lr_final, max_steps=max_steps),
    }


def o3drf_nerf_config() -> TrainerConfig:
    """nerfacto's recipe (30k steps, 4096 rays) plus the language field's optimiser."""
    return TrainerConfig(
        method_name="o3drf-nerf",
        steps_per_eval_batch=500,
        steps_per_save=2000,
        max_num_iterations=30000,
        mixed_precision=True,
        pipeline=O3DRFPipelineConfig(
            datamanager=O3DRFDataManagerConfig(
                dataparser=NerfstudioDataParserConfig(),
                train_num_rays_per_batch=4096,
                eval_num_rays_per_batch=4096,
            ),
            model=O3DRFModelConfig(
                eval_num_rays_per_chunk=1 << 15,
                average_init_density=0.01,
                camera_optimizer=CameraOptimizerConfig(mode="SO3xR3"),
            ),
        ),
        optimizers={
            "proposal_networks": _adam(1e-2, 1e-4, 200000),
            "fields": _adam(1e-2, 1e-4, 200000),
            "language_field": _adam(1e-2, 1e-4, 30000),
            "camera_opt": _adam(1e-3, 1e-4, 5000),
        },
        viewer=ViewerConfig(num_rays_per_chunk=1 << 15),
        vis="viewer",
    )


o3drf_nerf_method = MethodSpecification(
    config=o3drf_nerf_config(),
    description="o3drf-nerf: nerfacto + a scale-free CLIP field supervised point-wise in 3D (AAAI 2025)",
)
