"""3D query of a NeRF: segmented surface points of a text over the training cameras (DESIGN.md).

Rays are sampled uniformly over the training cameras' pixels; each ray's surface point is its expected-depth
point (one point per ray, as ``ns-export pointcloud``), kept when the ray is opaque and the point lies in the
model's scene box (``ns-export pointcloud``'s default bounding box too: beyond it nerfacto's contracted space
holds the background, where no target supervised the language field). F(x) is evaluated at those points and the ones whose
relevancy exceeds the threshold are the segmented volume's surface. The surface pool does not depend on the
query, so it is computed once and any number of queries are scored against it in one batched call.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Dict, Optional, Sequence

import torch
from jaxtyping import Float, Int
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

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
    indices: Optional[Int[torch.Tensor, " N"]] = None
    """o3drf-splat: the Gaussian each point is the centre of (None for NeRF surface points)."""

    def __len__(self) -> int:
        return int(self.points.shape[0])

    def select(self, keep: torch.Tensor) -> "SurfacePoints":
        indices = None if self.indices is None else self.indices[keep]
        return SurfacePoints(self.points[keep], self.colors[keep], self.origins[keep], indices)


def sample_pixel_indices(cameras: Cameras, count: int, generator: torch.Generator) -> torch.Tensor:
    """[count, 3] (camera, y, x), uniform over all pixels of all cameras (sizes may differ)."""
    heights = cameras.height.reshape(-1).long()
    widths = cameras.width.reshape(-1).long()
    cam = torch.multinomial((heights * widths).double(), count, replacement=True, generator=generator)
    y = (torch.rand(count, generator=generator) * heights[cam]).long()
    x = (torch.rand(count, generator=generator) * widths[cam]).long()
    return torch.stack([cam, y, x], dim=-1)


@torch.no_grad()
def surface_points(
    model,
    cameras: Cameras,
    num_rays: int = 1 << 20,
    rays_per_batch: int = 1 << 14,
    min_accumulation: float = 0.5,
    seed: int = 0,
    progress: bool = True,
) -> SurfacePoints:
    """Expected-depth surface points of ``num_rays`` random training rays that hit something opaque."""
    device = model.device
    generator = torch.Generator().manual_seed(seed)
    ray_generator = RayGenerator(cameras.to(device)).to(device)  # its pixel-coordinate buffer starts on the CPU
    aabb = model.scene_box.aabb.to(device)
    parts: list[SurfacePoints] = []
    was_training = model.training
    model.eval()
    columns = (TextColumn("[bold]surface points"), BarColumn(), MofNCompleteColumn(), TimeRemainingColumn())
    try:
        with Progress(*columns, disable=not progress, transient=True) as bar:
            task = bar.add_task("rays", total=num_rays)
            for start in range(0, num_rays, rays_per_batch):
                count = min(rays_per_batch, num_rays - start)
                ray_bundle = ray_generator(sample_pixel_indices(cameras, count, generator).to(device))
                outputs = model.get_outputs(model.collider(ray_bundle))  # geometry only: no query is set here
                points = ray_bundle.origins + ray_bundle.directions * outputs["expected_depth"]
                inside = ((points >= aabb[0]) & (points <= aabb[1])).all(dim=-1)
                solid = (outputs["accumulation"][:, 0] > min_accumulation) & inside
                parts.append(SurfacePoints(points[solid].cpu(), outputs["rgb"][solid].cpu(), ray_bundle.origins[solid].cpu()))
                bar.update(task, advance=count)
    finally:
        model.train(was_training)
    return SurfacePoints(*(torch.cat([getattr(p, name) for p in parts]) for name in ("points", "colors", "origins")))


def select_relevant(
    pool: SurfacePoints, scores: Float[torch.Tensor, "N"], threshold: float, num_points: int, seed: int = 0
) -> SurfacePoints:
    """Points above ``threshold``, at most ``num_points`` of them (a seeded random subset when there are more)."""
    keep = torch.nonzero(scores.cpu() > threshold)[:, 0]
    if len(keep) > num_points:
        generator = torch.Generator().manual_seed(seed)
        keep = keep[torch.randperm(len(keep), generator=generator)[:num_points]]
    return pool.select(keep)


@torch.no_grad()
def segment_queries(
    score: Callable[[Sequence[str]], Float[torch.Tensor, "Q N"]],
    pool: SurfacePoints,
    queries: Sequence[str],
    threshold: float = PAPER_NERF_THRESHOLD,
    num_points: int = 30000,
    seed: int = 0,
) -> Dict[str, SurfacePoints]:
    """Each query's segmented points of ``pool``; ``score(queries)`` gives all queries' relevancy at the pool's
    points in one batched call (the field at surface points for a NeRF, the baked features for a splat)."""
    queries = [q.strip() for q in queries]
    if not queries or not all(queries):
        raise ValueError("Empty query: give the text of each object to segment")
    scores = score(queries)  # [Q, N]
    return {q: select_relevant(pool, scores[i], threshold, num_points, seed) for i, q in enumerate(queries)}
