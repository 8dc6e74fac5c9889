"""Training o3drf-nerf from Python (the demo and the tests), through the same code path as ``ns-train``."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

from nerfstudio.engine.trainer import TrainerConfig

from o3drf_nerfstudio.o3drf_config import o3drf_nerf_config

SMALL_MODEL = dict(
    # DESIGN.md "Measured facts": ~0.33 s per 1024-ray iteration on the 2-core CPU, against 22 s for the full config.
    implementation="torch",
    num_proposal_samples_per_ray=(64, 32),
    num_nerf_samples_per_ray=32,
    num_levels=8,
    log2_hashmap_size=15,
    hidden_dim=32,
    hidden_dim_color=32,
    max_res=256,
    language_num_levels=8,
    language_max_res=256,
    language_log2_hashmap_size=15,
    language_features_per_level=2,
    language_hidden_dim=64,
    language_num_layers=2,
    num_language_samples=12,
    eval_num_rays_per_chunk=1 << 13,
)


def synthetic_config(
    data: Path,
    output_dir: Path,
    steps: int,
    device: str = "cpu",
    small: bool = True,
    embedding_dim: int = 64,
    language_loss: str = "pointwise",
    rays_per_batch: Optional[int] = None,
    seed: int = 42,
) -> TrainerConfig:
    """o3drf-nerf on the synthetic scene with the label backends (no weights), small or full size."""
    config = o3drf_nerf_config()
    config.data = None
    config.output_dir = Path(output_dir)
    config.experiment_name = Path(data).name
    config.max_num_iterations = steps
    config.steps_per_save = steps
    config.steps_per_eval_batch = steps + 1
    config.steps_per_eval_image = steps + 1
    config.steps_per_eval_all_images = steps + 1
    config.vis = "tensorboard"
    config.machine.device_type = device
    config.machine.seed = seed
    config.load_scheduler = False
    pipeline = config.pipeline
    pipeline.datamanager.data = Path(data)
    pipeline.datamanager.dataparser.data = Path(data)
    backends = pipeline.backends
    backends.segmenter = "labels"
    backends.image_text_encoder = "labels"
    backends.dense_features = "none"
    backends.label_encoder.embedding_dim = embedding_dim
    model = pipeline.model
    model.language_loss = language_loss  # type: ignore[assignment]
    model.camera_optimizer.mode = "off"  # poses are exact
    if small:
        for name, value in SMALL_MODEL.items():
            setattr(model, name, value)
        model.proposal_net_args_list = [
            {"hidden_dim": 16, "log2_hashmap_size": 15, "num_levels": 5, "max_res": 128, "use_linear": False},
            {"hidden_dim": 16, "log2_hashmap_size": 15, "num_levels": 5, "max_res": 256, "use_linear": False},
        ]
        model.proposal_warmup = max(1, steps // 4)
        model.proposal_weights_anneal_max_num_iters = max(1, steps // 4)
    else:
        model.implementation = "tcnn"
    num_rays = rays_per_batch or (1024 if small else 4096)
    pipeline.datamanager.train_num_rays_per_batch = num_rays
    pipeline.datamanager.eval_num_rays_per_batch = num_rays
    for group in config.optimizers.values():
        group["scheduler"].max_steps = steps
    return config


def train(config: TrainerConfig) -> Path:
    """Run ``ns-train``'s main on ``config``; return the saved ``config.yml``."""
    from nerfstudio.scripts.train import main

    main(config)
    return config.get_base_dir() / "config.yml"
