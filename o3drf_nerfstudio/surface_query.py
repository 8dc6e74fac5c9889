"""3D query of a NeRF: segmented surface points of a text over the training cameras (DESIGN.md).

Rays are sampled uniformly over the training cameras' pixels; each ray's surface point is its expected-depth
point (as ``ns-export pointcloud`` takes one point per ray); F(x) is evaluated at that point, and points whose
relevancy exceeds the threshold are kept until ``num_points`` are found or the ray budget is spent.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from jaxtyping import Float
from rich.progress import BarColumn, Progress, TextColumn, TimeRemainingColumn

from nerfstudio.cameras.cameras import Cameras
from nerfstudio.model_components.ray_generators import RayGenerator

PAPER_NERF_THRESHOLD = 0.55


@dataclass
class SurfacePoints:
    points: Float[torch.Tensor, "N 3"]
    """Dataparser-frame positions."""
    colors: Float[torch.Tensor, "N 3"]
    origins: Float[torch.Tensor, "N 3"]
    """The camera centre each point was seen from (orients normals for meshing)."""
    relevancy: Float[torch.Tensor, "N"]


def sample_pixel_indices(cameras: Cameras, count: int, generator: torch.Generator) -> torch.Tensor:
    """[count, 3] (camera, y, x), uniform over all pixels of all cameras (sizes may differ)."""
    heights = cameras.height.reshape(-1).long()
    widths = cameras.width.reshape(-1).long()
    cam = torch.multinomial((heights * widths).double(), count, replacement=True, generator=generator)
    y = (torch.rand(count, generator=generator) * heights[cam]).long()
    x = (torch.rand(count, generator=generator) * widths[cam]).long()
    return torch.stack([cam, y, x], dim=-1)


@torch.no_grad()
def segment_surface_points(
    model,
    cameras: Cameras,
    query: str,
    threshold: float = PAPER_NERF_THRESHOLD,
    num_points: int = 30000,
    rays_per_batch: int = 8192,
    max_rays: int = 4_000_000,
    min_accumulation: float = 0.5,
    seed: int = 0,
    progress: bool = True,
) -> SurfacePoints:
    """The segmented surface points of ``query`` (see the module docstring)."""
    if not query.strip():
        raise ValueError("Empty query: give the text of the object to segment")
    device = model.device
    generator = torch.Generator().manual_seed(seed)
    ray_generator = RayGenerator(cameras.to(device))
    kept: dict[str, list[torch.Tensor]] = {"points": [], "colors": [], "origins": [], "relevancy": []}
    found, cast = 0, 0
    was_training = model.training
    model.eval()
    columns = (TextColumn(f"[bold]segmenting '{query}'"), BarColumn(), TextColumn("{task.completed}/{task.total} pts"),
               TimeRemainingColumn())
    try:
        with Progress(*columns, disable=not progress, transient=True) as bar:
            task = bar.add_task("segment", total=num_points)
            while found < num_points and cast < max_rays:
                indices = sample_pixel_indices(cameras, rays_per_batch, generator).to(device)
                ray_bundle = ray_generator(indices)
                outputs = model(ray_bundle)  # Model.forward applies the near/far collider
                cast += rays_per_batch
                solid = outputs["accumulation"][:, 0] > min_accumulation
                points = ray_bundle.origins + ray_bundle.directions * outputs["expected_depth"]
                points, colors, origins = points[solid], outputs["rgb"][solid], ray_bundle.origins[solid]
                if points.shape[0] == 0:
                    continue
                score = model.relevancy_at_points(points, [query])[0]
                keep = score > threshold
                for name, value in zip(kept, (points[keep], colors[keep], origins[keep], score[keep])):
                    kept[name].append(value.cpu())
                found += int(keep.sum())
                bar.update(task, completed=min(found, num_points))
    finally:
        model.train(was_training)
    merged = {name: torch.cat(values)[:num_points] if values else torch.zeros((0, 3)) for name, values in kept.items()}
    if not kept["relevancy"]:
        merged["relevancy"] = torch.zeros((0,))
    return SurfacePoints(**merged)
