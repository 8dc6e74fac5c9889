"""Exact view surfaces of a mesh scene: what a perfectly trained scene would show each camera (trimesh's ray
casting, embree when installed), the pixels each object covers, and the surface points the cameras see on it. The
volumetric protocol's tests and its ceiling benchmark (``benchmarks.volume_ceiling``) carve from these, so that
what they measure is the carving, not a trained field."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
import trimesh
from nerfstudio.cameras.cameras import Cameras

from o3drf_nerfstudio.progress import track
from o3drf_nerfstudio.view_surfaces import ViewSurfaces, surfaces_from_depth, view_directions


@dataclass
class MeshScene:
    views: ViewSurfaces
    labels: dict[str, torch.Tensor]
    """Per object name, [C, H, W]: the pixels whose surface is that object."""
    points: dict[str, np.ndarray]
    """Per object name, the surface points the cameras see on it (what a perfect 3D query segments)."""


def first_hits(
    mesh: trimesh.Trimesh, camera_to_world: np.ndarray, directions: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The first surface of ``mesh`` along each pixel's ray of one camera (``directions``: its [H, W, 3] z-depth-1
    ray directions in camera axes, ``view_directions``): the hit pixels' flat indices, the faces hit, their
    z-depths."""
    local = directions.reshape(-1, 3)
    world = local @ camera_to_world[:, :3].T
    unit = world / np.linalg.norm(world, axis=-1, keepdims=True)
    origins = np.repeat(camera_to_world[:, 3][None], len(unit), axis=0)
    locations, rays, triangles = mesh.ray.intersects_location(origins, unit, multiple_hits=False)
    z = (locations - origins[rays]) @ -camera_to_world[:, 2]
    return rays, triangles, z


def render_scene(cameras: Cameras, objects: dict[str, trimesh.Trimesh], progress: bool = False) -> MeshScene:
    """The first surface along every pixel's ray (z-depth) and the object it belongs to, per camera."""
    names = list(objects)
    combined = trimesh.util.concatenate([objects[name] for name in names])
    owner = np.concatenate([np.full(len(objects[name].faces), index) for index, name in enumerate(names)])
    directions = view_directions(cameras).numpy()  # [C, H, W, 3], z-depth 1
    c2w = cameras.camera_to_worlds.double().numpy()
    num, height, width = directions.shape[:3]
    depth = np.full((num, height, width), np.inf)
    hit_owner = np.full((num, height, width), -1)
    for camera in track(range(num), "casting the exact views", total=num, disable=not progress):
        rays, triangles, z = first_hits(combined, c2w[camera], directions[camera])
        depth.reshape(num, -1)[camera, rays] = z
        hit_owner.reshape(num, -1)[camera, rays] = owner[triangles]
    views = surfaces_from_depth(cameras, torch.as_tensor(depth, dtype=torch.float32))
    labels = {name: torch.as_tensor(hit_owner == index) for index, name in enumerate(names)}
    points = {name: views.points[labels[name]].double().numpy() for name in names}
    return MeshScene(views, labels, points)
