"""Tiny configurations shared by the CPU tests (the full defaults take ~22 s per iteration here)."""

from __future__ import annotations

from nerfstudio.cameras.camera_optimizers import CameraOptimizerConfig

from o3drf_nerfstudio.model import O3DRFModelConfig


def tiny_model_config(**overrides) -> O3DRFModelConfig:
    settings = dict(
        implementation="torch",
        num_levels=4,
        max_res=64,
        log2_hashmap_size=12,
        hidden_dim=16,
        hidden_dim_color=16,
        num_proposal_samples_per_ray=(16, 8),
        num_nerf_samples_per_ray=8,
        proposal_net_args_list=[
            {"hidden_dim": 8, "log2_hashmap_size": 10, "num_levels": 2, "max_res": 32, "use_linear": False},
            {"hidden_dim": 8, "log2_hashmap_size": 10, "num_levels": 2, "max_res": 64, "use_linear": False},
        ],
        language_num_levels=4,
        language_max_res=64,
        language_log2_hashmap_size=12,
        language_features_per_level=2,
        language_hidden_dim=16,
        language_num_layers=2,
        num_language_samples=4,
        eval_num_rays_per_chunk=1024,
        camera_optimizer=CameraOptimizerConfig(mode="off"),
    )
    settings.update(overrides)
    return O3DRFModelConfig(**settings)
