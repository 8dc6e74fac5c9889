"""o3drf-nerf training-iteration time against plain nerfacto, both with the torch hash grid, 4096 rays.

    python -m benchmarks.nerf_iteration --out nerf_iteration.json            # GPU: default model sizes
    python -m benchmarks.nerf_iteration --device cpu --out smoke.json        # CPU smoke: tiny models, 64 rays

One iteration is nerfstudio's ``Trainer.train_iteration`` without the data loading: zero the gradients, the
forward + ``get_metrics_dict`` + ``get_loss_dict`` under ``torch.autocast`` (nerfacto's method config trains with
mixed precision; the CPU smoke runs in float32), the GradScaler-scaled backward of the summed losses, and an Adam
step of every parameter group through nerfstudio's ``Optimizers`` with the method configs' learning rates.

Both models get nerfacto's method-config sizes (``o3drf_nerf_config`` repeats them); the baseline is measured in
the same run. Rays are random (origins on a sphere of radius 2.5 around the unit scene box, looking inwards), the
batch fake: random colours, unit-norm 512-d language targets with a third of the rays maskless, random 384-d DINO
targets. The proposal sampler's step counter stays at 0, so the proposal networks are updated every iteration
as in nerfacto's first steps (later nerfacto skips some of those updates, for both models alike).
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
from collections.abc import Callable
from typing import Any

import torch
import torch.nn.functional as F
from nerfstudio.cameras.camera_optimizers import CameraOptimizerConfig
from nerfstudio.cameras.rays import RayBundle
from nerfstudio.data.scene_box import SceneBox
from nerfstudio.engine.optimizers import AdamOptimizerConfig, Optimizers
from nerfstudio.models.nerfacto import NerfactoModelConfig

from benchmarks import _timing
from o3drf_nerfstudio.o3drf_config import o3drf_nerf_config, proposal_networks
from o3drf_nerfstudio.offline import deferred_lpips
from o3drf_nerfstudio.widths import METADATA_KEY, widths_metadata

EMBEDDING_DIM, DINO_DIM = 512, 384
NUM_TRAIN_IMAGES = 100
"""Cameras the SO3xR3 camera optimiser holds a pose correction for."""
TARGET_RATIO = 1.5
SMOKE_SIZES = dict(
    num_levels=4,
    max_res=64,
    log2_hashmap_size=12,
    hidden_dim=16,
    hidden_dim_color=16,
    num_proposal_samples_per_ray=(16, 8),
    num_nerf_samples_per_ray=8,
    proposal_net_args_list=proposal_networks(hidden_dim=8, log2_hashmap_size=10, num_levels=2, max_res=(32, 64)),
)
SMOKE_LANGUAGE_SIZES = dict(
    language_num_levels=4,
    language_max_res=64,
    language_log2_hashmap_size=12,
    language_features_per_level=2,
    language_hidden_dim=16,
    language_num_layers=2,
    num_language_samples=4,
)


@dataclasses.dataclass
class Variant:
    name: str
    build: Callable[[bool], Any]
    """smoke -> model config"""
    dino_dim: int
    language: bool


def nerfacto_config(smoke: bool) -> NerfactoModelConfig:
    """nerfstudio's ``nerfacto`` method config, torch hash grid."""
    config = NerfactoModelConfig(
        implementation="torch",
        eval_num_rays_per_chunk=1 << 15,
        average_init_density=0.01,
        camera_optimizer=CameraOptimizerConfig(mode="SO3xR3"),
    )
    return dataclasses.replace(config, **SMOKE_SIZES) if smoke else config


def o3drf_config(smoke: bool, **overrides) -> Any:
    config = dataclasses.replace(o3drf_nerf_config().pipeline.model, implementation="torch", **overrides)
    return dataclasses.replace(config, **SMOKE_SIZES, **SMOKE_LANGUAGE_SIZES) if smoke else config


VARIANTS = [
    Variant("nerfacto", nerfacto_config, dino_dim=0, language=False),
    Variant("o3drf (point-wise)", functools.partial(o3drf_config, language_loss="pointwise"), DINO_DIM, True),
    Variant("o3drf (point-wise, no DINO)", functools.partial(o3drf_config, language_loss="pointwise"), 0, True),
    Variant("o3drf (rendered loss)", functools.partial(o3drf_config, language_loss="rendered"), DINO_DIM, True),
]


def learning_rates() -> dict[str, float]:
    return {name: group["optimizer"].lr for name, group in o3drf_nerf_config().optimizers.items()}


def build_model(variant: Variant, smoke: bool, device: torch.device):
    scene_box = SceneBox(aabb=torch.tensor([[-1.0, -1.0, -1.0], [1.0, 1.0, 1.0]]))
    metadata = {METADATA_KEY: widths_metadata(EMBEDDING_DIM, variant.dino_dim)} if variant.language else {}
    with deferred_lpips():  # nerfacto builds LPIPS in populate_modules, which would download AlexNet
        model = variant.build(smoke).setup(
            scene_box=scene_box, num_train_data=NUM_TRAIN_IMAGES, metadata=metadata, device=device
        )
    model.to(device).train()
    rates = learning_rates()
    groups = model.get_param_groups()
    optimizers = Optimizers(
        {name: {"optimizer": AdamOptimizerConfig(lr=rates[name], eps=1e-15), "scheduler": None} for name in groups},
        groups,
    )
    return model, optimizers


def random_rays(num_rays: int, seed: int, device: torch.device) -> dict[str, torch.Tensor]:
    """Tensors of a ray bundle; a fresh ``RayBundle`` is made from them per iteration (the collider and the
    camera optimiser rewrite a bundle's fields)."""
    generator = torch.Generator().manual_seed(seed)
    origins = 2.5 * F.normalize(torch.randn(num_rays, 3, generator=generator), dim=-1)
    targets = 0.5 * (torch.rand(num_rays, 3, generator=generator) * 2 - 1)
    tensors = {
        "origins": origins,
        "directions": F.normalize(targets - origins, dim=-1),
        "pixel_area": torch.full((num_rays, 1), 1e-6),
        "camera_indices": torch.randint(0, NUM_TRAIN_IMAGES, (num_rays, 1), generator=generator),
    }
    return {name: tensor.to(device) for name, tensor in tensors.items()}


def fake_batch(num_rays: int, seed: int, device: torch.device, dino_dim: int) -> dict[str, torch.Tensor]:
    generator = torch.Generator().manual_seed(seed + 1)
    batch = {
        "image": torch.rand(num_rays, 3, generator=generator),
        "language": F.normalize(torch.randn(num_rays, EMBEDDING_DIM, generator=generator), dim=-1),
        "language_valid": torch.arange(num_rays) % 3 != 0,
    }
    if dino_dim > 0:
        batch["dino"] = torch.randn(num_rays, dino_dim, generator=generator)
    return {name: tensor.to(device) for name, tensor in batch.items()}


class TrainingStep:
    """One ``Trainer.train_iteration`` minus data loading; ``loss_names`` records which losses it summed."""

    def __init__(self, model, optimizers: Optimizers, rays: list[dict[str, torch.Tensor]], batch, device) -> None:
        self.model, self.optimizers, self.rays, self.batch = model, optimizers, rays, batch
        self.on_gpu = device.type == "cuda"
        self.scaler = torch.amp.GradScaler("cuda", enabled=self.on_gpu)
        self.step = 0
        self.loss_names: list[str] = []

    def __call__(self) -> None:
        self.optimizers.zero_grad_all()
        with torch.autocast("cuda") if self.on_gpu else contextlib.nullcontext():
            ray_bundle = RayBundle(**self.rays[self.step % len(self.rays)])
            outputs = self.model(ray_bundle)
            metrics = self.model.get_metrics_dict(outputs, self.batch)
            losses = self.model.get_loss_dict(outputs, self.batch, metrics)
            loss = functools.reduce(torch.add, losses.values())
        self.scaler.scale(loss).backward()
        self.optimizers.optimizer_scaler_step_all(self.scaler)
        self.scaler.update()
        self.step += 1
        self.loss_names = sorted(losses)


def main(argv: list[str] | None = None) -> dict[str, Any]:
    parser = _timing.base_parser(__doc__.split("\n\n")[0])
    parser.add_argument("--num-rays", type=int, help="rays per iteration (default 4096 on GPU, 64 on CPU)")
    args = parser.parse_args(argv)
    device = _timing.resolve_device(args.device)
    smoke = device.type == "cpu"
    repeats, warmup = _timing.repeats_and_warmup(args, device)
    num_rays = args.num_rays or (64 if smoke else 4096)
    rays = [random_rays(num_rays, seed, device) for seed in range(4)]

    results: dict[str, dict[str, Any]] = {}
    for variant in VARIANTS:
        torch.manual_seed(0)
        model, optimizers = build_model(variant, smoke, device)
        batch = fake_batch(num_rays, 0, device, variant.dino_dim)
        iteration = TrainingStep(model, optimizers, rays, batch, device)
        timing = _timing.time_call(iteration, device, repeats=repeats, warmup=warmup)
        results[variant.name] = {
            **timing.as_dict(),
            "rays_per_s": num_rays / (timing.median_ms / 1e3),
            "language_loss": getattr(model.config, "language_loss", None),
            "dino_dim": variant.dino_dim,
            "parameters": sum(p.numel() for p in model.parameters()),
            "losses": list(iteration.loss_names),
        }
        if device.type == "cuda":
            results[variant.name]["peak_memory_gib"] = torch.cuda.max_memory_allocated(device) / 2**30
            torch.cuda.reset_peak_memory_stats(device)
        del model, optimizers, iteration
        if device.type == "cuda":
            torch.cuda.empty_cache()

    baseline = results["nerfacto"]["median_ms"]
    for row in results.values():
        row["ratio_to_nerfacto"] = row["median_ms"] / baseline
    rows = [
        [name, r["median_ms"], r["min_ms"], r["rays_per_s"] / 1e3, r["ratio_to_nerfacto"], r["repeats"]]
        for name, r in results.items()
    ]
    title = f"training iteration, {num_rays} rays, torch hash grid, {'smoke sizes' if smoke else 'default sizes'}"
    _timing.print_table(title, ["model", "median ms", "min ms", "K rays/s", "x nerfacto", "n"], rows)
    payload = {
        "benchmark": "nerf_iteration",
        "environment": _timing.environment(device),
        "num_rays": num_rays,
        "smoke": smoke,
        "mixed_precision": device.type == "cuda",
        "target_ratio": TARGET_RATIO,
        "o3drf_within_target": results["o3drf (point-wise)"]["ratio_to_nerfacto"] <= TARGET_RATIO,
        "variants": results,
    }
    _timing.write_json(args.out, payload)
    return payload


if __name__ == "__main__":
    main()
