"""Where the rendered loss leaves the language field unconstrained, and whether the 3D query ever looks there.

LERF's rendered loss supervises only the weight-blend of F along a ray, so F at samples of negligible weight (free
space in front of a surface, the inside behind it) is whatever the field interpolates; the point-wise loss
supervises F at each of the top-k samples. The 3D query of a NeRF evaluates F at one point per ray, the median
depth. This diagnostic measures, for random training rays that hit an evaluated object (ground truth from the
synthetic scene's instance and depth maps), the relevancy of the ray's TRUE class at:

- ``surface``: the ground-truth surface point (depth map);
- ``front_low_weight`` / ``front_weighted``: the ray's samples more than ``margin`` in front of the true
  surface with weight below / above ``weight_epsilon`` (free space, and floaters that carry weight);
- ``behind_<d>cm``: points ``d`` behind the true surface (inside the object);
- ``median_depth``: the point the 3D query scores (nerfacto's median depth), and ``median_depth_off_surface``:
  those of them more than ``margin`` from the true surface, with ``median_depth_error_m`` the distribution of
  that distance.

Each entry gives the count, mean, median and the share above the query threshold.
"""

from __future__ import annotations

from collections.abc import Sequence

import cv2
import numpy as np
import torch
from jaxtyping import Float
from nerfstudio.cameras.cameras import Cameras
from nerfstudio.field_components.field_heads import FieldHeadNames
from nerfstudio.model_components.ray_generators import RayGenerator


def relevancy_summary(values: Float[np.ndarray, " N"], threshold: float) -> dict[str, float]:
    values = np.asarray(values, dtype=np.float64).ravel()
    if values.size == 0:
        return {"count": 0}
    return {"count": int(values.size), "mean": float(values.mean()), "median": float(np.median(values)),
            "above_threshold": float((values > threshold).mean())}  # fmt: skip


def _ground_truth_at(
    indices: np.ndarray, stems: Sequence[str], frames: dict[str, dict], depth_unit_m: float
) -> tuple[np.ndarray, np.ndarray]:
    """Instance id and z-depth (metres) at each (camera, y, x)."""
    ids = np.zeros(len(indices), dtype=np.int64)
    depth = np.zeros(len(indices), dtype=np.float64)
    for camera in np.unique(indices[:, 0]):
        rows = np.flatnonzero(indices[:, 0] == camera)
        files = frames[stems[camera]]
        instance = cv2.imread(str(files["instances"]), cv2.IMREAD_UNCHANGED)
        z = cv2.imread(str(files["depth"]), cv2.IMREAD_UNCHANGED)
        ids[rows] = instance[indices[rows, 1], indices[rows, 2]]
        depth[rows] = z[indices[rows, 1], indices[rows, 2]].astype(np.float64) * depth_unit_m
    return ids, depth


def _sample_pixels(cameras: Cameras, count: int, generator: torch.Generator) -> torch.Tensor:
    heights, widths = cameras.height.reshape(-1).long(), cameras.width.reshape(-1).long()
    camera = torch.randint(len(heights), (count,), generator=generator)
    y = (torch.rand(count, generator=generator) * heights[camera]).long()
    x = (torch.rand(count, generator=generator) * widths[camera]).long()
    return torch.stack([camera, y, x], dim=-1)


def surface_distance(
    directions: Float[torch.Tensor, "R 3"],
    camera_forward: Float[torch.Tensor, "R 3"],
    z_depth_m: Float[torch.Tensor, " R"],
    dataparser_scale: float,
) -> Float[torch.Tensor, " R"]:
    """Distance along each (unit) ray to the ground-truth surface, in the dataparser frame: the depth maps hold
    metric z-depth (along the optical axis), the dataparser scales every length by ``dataparser_scale`` and
    keeps rotations orthonormal, so the angle to the optical axis is the same in both frames."""
    cosine = (directions * camera_forward).sum(dim=-1)
    return z_depth_m * dataparser_scale / cosine


@torch.no_grad()
def _field_samples(model, ray_bundle):
    """Positions, mid-distances and weights of a NeRF's final samples (adapted from nerfstudio 1.1.5
    ``NerfactoModel.get_outputs``, which does not return them outside training)."""
    ray_samples, _, _ = model.proposal_sampler(ray_bundle, density_fns=model.density_fns)
    field_outputs = model.field.forward(ray_samples)
    weights = ray_samples.get_weights(field_outputs[FieldHeadNames.DENSITY])
    distances = ((ray_samples.frustums.starts + ray_samples.frustums.ends) / 2)[..., 0]
    median = model.renderer_depth(weights=weights, ray_samples=ray_samples)[..., 0]
    return ray_samples.frustums.get_positions(), distances, weights[..., 0], median


@torch.no_grad()
def off_surface_relevancy(
    model,
    cameras: Cameras,
    stems: Sequence[str],
    frames: dict[str, dict],
    depth_unit_m: float,
    dataparser_scale: float,
    class_of_id: dict[int, str],
    threshold: float,
    num_rays: int = 4096,
    margin_m: float = 0.02,
    behind_m: Sequence[float] = (0.02, 0.05),
    weight_epsilon: float = 1e-3,
    rays_per_batch: int = 1024,
    seed: int = 0,
) -> dict[str, object]:
    """The statistics of the module docstring over ``num_rays`` random rays of ``cameras`` (dataparser frame)."""
    queries = sorted(set(class_of_id.values()))
    generator = torch.Generator().manual_seed(seed)
    indices = _sample_pixels(cameras, num_rays, generator)
    ids, z = _ground_truth_at(indices.numpy(), stems, frames, depth_unit_m)
    on_object = np.isin(ids, list(class_of_id)) & (z > 0)
    indices, ids, z = indices[torch.from_numpy(on_object)], ids[on_object], z[on_object]
    truth = torch.tensor([queries.index(class_of_id[int(i)]) for i in ids], dtype=torch.long)
    device = model.device
    ray_generator = RayGenerator(cameras.to(device)).to(device)
    forward = -cameras.camera_to_worlds[:, :3, 2].to(device)  # OpenGL cameras look along -z
    values: dict[str, list] = {
        key: []
        for key in (
            "surface",
            "front_low_weight",
            "front_weighted",
            "median_depth",
            "median_depth_off_surface",
            *(f"behind_{d:g}m" for d in behind_m),
        )
    }
    errors, front_mass = [], []
    was_training = model.training
    model.eval()
    scale = float(dataparser_scale)

    def true_relevancy(points: torch.Tensor, rows: torch.Tensor) -> torch.Tensor:
        """Relevancy of each point for the class of its ray; points [R, K, 3], rows [R]."""
        scores = model.relevancy_at_points(points.reshape(-1, 3), queries).reshape(len(queries), *points.shape[:2])
        return torch.gather(scores, 0, rows.to(scores.device)[None, :, None].expand(1, *points.shape[:2]))[0]

    try:
        for start in range(0, len(indices), rays_per_batch):
            batch = indices[start : start + rays_per_batch].to(device)
            rows = truth[start : start + rays_per_batch]
            bundle = ray_generator(batch)
            depth_m = torch.from_numpy(z[start : start + rays_per_batch]).to(device).float()
            surface_t = surface_distance(bundle.directions, forward[batch[:, 0]], depth_m, scale)
            positions, distances, weights, median = _field_samples(model, model.collider(bundle))
            at = lambda t, bundle=bundle: bundle.origins[:, None, :] + bundle.directions[:, None, :] * t[:, :, None]  # noqa: E731
            values["surface"].append(true_relevancy(at(surface_t[:, None]), rows)[:, 0])
            for d in behind_m:
                values[f"behind_{d:g}m"].append(true_relevancy(at(surface_t[:, None] + d * scale), rows)[:, 0])
            sample_relevancy = true_relevancy(positions, rows)
            front = distances < (surface_t[:, None] - margin_m * scale)
            values["front_low_weight"].append(sample_relevancy[front & (weights < weight_epsilon)])
            values["front_weighted"].append(sample_relevancy[front & (weights >= weight_epsilon)])
            front_mass.append((weights * front).sum(dim=-1))
            median_relevancy = true_relevancy(at(median[:, None]), rows)[:, 0]
            error_m = (median - surface_t).abs() / scale
            values["median_depth"].append(median_relevancy)
            values["median_depth_off_surface"].append(median_relevancy[error_m > margin_m])
            errors.append(error_m)
    finally:
        model.train(was_training)
    result: dict[str, object] = {
        name: relevancy_summary(torch.cat(parts).cpu().numpy() if parts else np.zeros(0), threshold)
        for name, parts in values.items()
    }
    error = torch.cat(errors).cpu().numpy() if errors else np.zeros(0)
    mass = torch.cat(front_mass).cpu().numpy() if front_mass else np.zeros(0)
    result["median_depth_error_m"] = (
        {"median": float(np.median(error)), "p90": float(np.percentile(error, 90)),
         "share_off_surface": float((error > margin_m).mean())} if error.size else {}
    )  # fmt: skip
    result["front_weight_mass"] = {"mean": float(mass.mean())} if mass.size else {}
    result["settings"] = {
        "num_rays": int(num_rays),
        "rays_on_objects": int(len(indices)),
        "margin_m": margin_m,
        "behind_m": list(behind_m),
        "weight_epsilon": weight_epsilon,
        "threshold": threshold,
    }
    return result
