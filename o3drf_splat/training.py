"""Training o3drf-splat from Python (the demo, the GPU benchmark), through the same code path as ``ns-train``."""

from __future__ import annotations

import copy
import dataclasses
from pathlib import Path

from o3drf_nerfstudio.training import configure_scripted_run
from o3drf_splat.pipeline import InitMethod
from o3drf_splat.splat_config import O3DRFSplatTrainerConfig, o3drf_splat_config


def splat_config_from_nerf(
    nerf_config: Path,
    output_dir: Path,
    steps: int,
    num_gaussians: int,
    init_max_rays: int,
    device: str = "cpu",
    seed: int = 42,
    init_method: InitMethod = "surface",
) -> O3DRFSplatTrainerConfig:
    """``ns-train o3drf-splat --load-nerf nerf_config`` with the given size, no viewer, one save at the end."""
    config = dataclasses.replace(copy.deepcopy(o3drf_splat_config()), load_nerf=Path(nerf_config))
    configure_scripted_run(config, output_dir, steps, device, seed)
    config.pipeline.num_gaussians = num_gaussians
    config.pipeline.init_max_rays = init_max_rays
    config.pipeline.init_method = init_method
    return config
