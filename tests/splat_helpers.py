"""A tiny trained o3drf-nerf and tiny o3drf-splat configs for the splat tests (CPU, seconds)."""

from __future__ import annotations

import copy
import dataclasses
from pathlib import Path

from o3drf_eval.synthetic.dataset import generate_scene
from o3drf_nerfstudio.training import synthetic_config, train
from o3drf_splat.splat_config import O3DRFSplatTrainerConfig, o3drf_splat_config
from tests.tiny import tiny_model_config

NERF_STEPS = 4
EMBEDDING_DIM = 64
"""Wider than the tiny language head's rank (hidden 16 + bias = 17), so the exact subspace is a real reduction."""
NUM_GAUSSIANS = 300
INIT_MAX_RAYS = 2048


def train_tiny_nerf(root: Path) -> Path:
    """Train o3drf-nerf a few steps on a 10-view 32x24 synthetic scene; return its config.yml."""
    data = generate_scene(root / "scene", seed=1, num_views=10, width=32, height=24)
    config = synthetic_config(
        data, root / "outputs", steps=NERF_STEPS, small=True, embedding_dim=EMBEDDING_DIM, rays_per_batch=256
    )
    tiny = tiny_model_config()
    for name in tiny.__dataclass_fields__:
        if name not in ("language_loss", "_target"):
            setattr(config.pipeline.model, name, getattr(tiny, name))
    return train(config)


def tiny_splat_config(
    nerf_config: Path, output_dir: Path, steps: int = 3, **model_overrides
) -> O3DRFSplatTrainerConfig:
    """o3drf-splat from ``nerf_config`` with a few hundred Gaussians, the reference rasterizer, full resolution."""
    config = dataclasses.replace(copy.deepcopy(o3drf_splat_config()), load_nerf=nerf_config)
    config.output_dir = Path(output_dir)
    config.max_num_iterations = steps
    config.steps_per_save = steps
    config.steps_per_eval_batch = 0
    config.steps_per_eval_image = steps + 1
    config.steps_per_eval_all_images = steps + 1
    config.vis = "tensorboard"
    config.machine.device_type = "cpu"
    config.machine.seed = 7
    pipeline = config.pipeline
    pipeline.num_gaussians = NUM_GAUSSIANS
    pipeline.init_max_rays = INIT_MAX_RAYS
    pipeline.init_rays_per_batch = 256
    model = pipeline.model
    model.rasterizer = "reference"
    model.num_downscales = 0
    model.sh_degree = 1
    model.sh_degree_interval = 1
    for name, value in model_overrides.items():
        setattr(model, name, value)
    return config
