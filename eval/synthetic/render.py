"""Ray casting the synthetic scene: hemisphere cameras, RGB (ambient + Lambert, textured), z-depth, instance ids.

Cameras follow nerfstudio's conventions, so the poses go into ``transforms.json`` unchanged: camera-to-world
matrices with OpenGL axes (the camera looks down its -Z, +Y is up in the image, +X right) and rays through pixel
centres, pixel (col, row) at image coordinates (col + 0.5, row + 0.5).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np
import trimesh
from jaxtyping import Float, Int, UInt8, UInt16
from trimesh.ray.ray_pyembree import RayMeshIntersector

from o3drf_eval.synthetic.scene import Scene

BACKGROUND_RGB: tuple[int, int, int] = (217, 230, 255)
"""Colour of rays that hit nothing (their instance id is 0 and their depth 0, nerfstudio's 'no depth')."""
LIGHT_DIRECTION: tuple[float, float, float] = (0.3, -0.5, 1.0)
"""Towards the (directional) light, world frame; normalised where used."""
AMBIENT = 0.35
DIFFUSE = 0.65
HORIZONTAL_FOV_DEG = 60.0
CAMERA_DISTANCE = 1.5
"""Metres from the scene centre."""
ELEVATION_RANGE_DEG: tuple[float, float] = (20.0, 70.0)
"""Cameras stay well above the floor (20 deg) and away from the pole (70 deg), where look-at degenerates."""
WORLD_UP = np.array([0.0, 0.0, 1.0])


@dataclass(frozen=True)
class PinholeIntrinsics:
    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int

    @staticmethod
    def from_fov(width: int, height: int, horizontal_fov_deg: float = HORIZONTAL_FOV_DEG) -> "PinholeIntrinsics":
        focal = 0.5 * width / np.tan(np.radians(horizontal_fov_deg) / 2)
        return PinholeIntrinsics(fx=focal, fy=focal, cx=width / 2, cy=height / 2, width=width, height=height)


def look_at(eye: Float[np.ndarray, "3"], target: Float[np.ndarray, "3"]) -> Float[np.ndarray, "4 4"]:
    """Camera-to-world pose (OpenGL axes) of a camera at ``eye`` looking at ``target``, image up towards +Z."""
    forward = target - eye
    forward = forward / np.linalg.norm(forward)
    right = np.cross(forward, WORLD_UP)
    norm = np.linalg.norm(right)
    if norm < 1e-6:
        raise ValueError("look_at is undefined for a camera looking straight up or down")
    right = right / norm
    up = np.cross(right, forward)
    pose = np.eye(4)
    pose[:3, 0], pose[:3, 1], pose[:3, 2], pose[:3, 3] = right, up, -forward, eye
    return pose


def hemisphere_poses(
    num_views: int,
    centre: Float[np.ndarray, "3"],
    distance: float = CAMERA_DISTANCE,
    elevation_range_deg: tuple[float, float] = ELEVATION_RANGE_DEG,
) -> Float[np.ndarray, "N 4 4"]:
    """Cameras on a spherical band around ``centre``, all looking at it: a Fibonacci spiral, area-uniform in the band.

    Elevation rises with the view index, azimuth advances by the golden angle, so any evenly spaced subset of
    views (nerfstudio's train/eval split) still covers the band.
    """
    if num_views < 1:
        raise ValueError(f"num_views must be >= 1, got {num_views}")
    low, high = np.sin(np.radians(elevation_range_deg[0])), np.sin(np.radians(elevation_range_deg[1]))
    heights = low + (high - low) * (np.arange(num_views) + 0.5) / num_views
    elevations = np.arcsin(heights)
    azimuths = np.arange(num_views) * np.pi * (3.0 - np.sqrt(5.0))
    poses = []
    for elevation, azimuth in zip(elevations, azimuths, strict=True):
        offset = distance * np.array(
            [np.cos(elevation) * np.cos(azimuth), np.cos(elevation) * np.sin(azimuth), np.sin(elevation)]
        )
        poses.append(look_at(centre + offset, centre))
    return np.stack(poses)


def pixel_rays(
    camera_to_world: Float[np.ndarray, "4 4"], intrinsics: PinholeIntrinsics
) -> tuple[Float[np.ndarray, "HW 3"], Float[np.ndarray, "HW 3"]]:
    """Origins and unit directions of the rays through every pixel centre, row-major."""
    cols, rows = np.meshgrid(np.arange(intrinsics.width) + 0.5, np.arange(intrinsics.height) + 0.5)
    directions_camera = np.stack(
        [
            (cols.ravel() - intrinsics.cx) / intrinsics.fx,
            -(rows.ravel() - intrinsics.cy) / intrinsics.fy,
            -np.ones(cols.size),
        ],
        axis=1,
    )
    directions = directions_camera @ camera_to_world[:3, :3].T
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    origins = np.broadcast_to(camera_to_world[:3, 3], directions.shape).copy()
    return origins, directions


@dataclass(frozen=True)
class RenderedView:
    rgb: UInt8[np.ndarray, "H W 3"]
    depth: Float[np.ndarray, "H W"]
    """Z-depth along the camera's viewing axis (metres); 0 where the ray hits nothing."""
    instance: UInt16[np.ndarray, "H W"]
    """Instance id of the nearest surface; 0 where the ray hits nothing."""


def first_hits_reference(
    triangles: Float[np.ndarray, "F 3 3"],
    origins: Float[np.ndarray, "N 3"],
    directions: Float[np.ndarray, "N 3"],
    rays_per_chunk: int = 256,
) -> tuple[Int[np.ndarray, " N"], Float[np.ndarray, " N"]]:
    """Nearest hit of each ray by brute force (Moller-Trumbore against every triangle, float64): the plain
    reference for the embree path. Returns the face index (-1 on a miss) and the distance along the ray."""
    edge1 = triangles[:, 1] - triangles[:, 0]
    edge2 = triangles[:, 2] - triangles[:, 0]
    face_index = np.full(len(origins), -1, dtype=np.int64)
    distance = np.full(len(origins), np.inf)
    for start in range(0, len(origins), rays_per_chunk):
        o = origins[start : start + rays_per_chunk, None, :]
        d = directions[start : start + rays_per_chunk, None, :]
        p = np.cross(d, edge2[None])
        determinant = np.einsum("rfk,fk->rf", p, edge1)
        parallel = np.abs(determinant) < 1e-12
        inverse = 1.0 / np.where(parallel, 1.0, determinant)
        s = o - triangles[None, :, 0]
        u = np.einsum("rfk,rfk->rf", s, p) * inverse
        q = np.cross(s, edge1[None])
        v = np.einsum("rk,rfk->rf", d[:, 0], q) * inverse
        t = np.einsum("rfk,fk->rf", q, edge2) * inverse
        hit = ~parallel & (u >= 0) & (v >= 0) & (u + v <= 1) & (t > 0)
        t = np.where(hit, t, np.inf)
        nearest = np.argmin(t, axis=1)
        nearest_t = t[np.arange(len(t)), nearest]
        found = np.isfinite(nearest_t)
        face_index[start : start + rays_per_chunk] = np.where(found, nearest, -1)
        distance[start : start + rays_per_chunk] = nearest_t
    return face_index, distance


class SceneRayCaster:
    """All objects in one triangle soup; each face remembers which object it came from.

    ``method="embree"`` (trimesh's embreex bindings) renders; ``method="reference"`` (``first_hits_reference``,
    brute force) is the plain mirror that the tests compare it with, usable at small resolutions only.
    """

    def __init__(self, scene: Scene, method: Literal["embree", "reference"] = "embree") -> None:
        if method not in ("embree", "reference"):
            raise ValueError(f"method must be 'embree' or 'reference', got {method!r}")
        self.scene = scene
        self.method = method
        meshes = [obj.mesh for obj in scene.objects]
        self.mesh = trimesh.util.concatenate(meshes)
        self.face_instance = np.concatenate(
            [
                np.full(len(m.faces), obj.instance_id, dtype=np.uint16)
                for obj, m in zip(scene.objects, meshes, strict=True)
            ]
        )
        # Per-face index into scene.objects, for texture lookup.
        self.face_object = np.concatenate([np.full(len(m.faces), i) for i, m in enumerate(meshes)])
        self.face_normals = np.asarray(self.mesh.face_normals)
        self.intersector = RayMeshIntersector(self.mesh)
        self.light = np.asarray(LIGHT_DIRECTION) / np.linalg.norm(LIGHT_DIRECTION)

    def first_hits(
        self, origins: Float[np.ndarray, "N 3"], directions: Float[np.ndarray, "N 3"]
    ) -> tuple[Int[np.ndarray, " M"], Int[np.ndarray, " M"], Float[np.ndarray, "M 3"]]:
        """Indices of the rays that hit, the face each hits first, and the hit points."""
        if self.method == "embree":
            locations, ray_index, face_index = self.intersector.intersects_location(
                origins, directions, multiple_hits=False
            )
            return ray_index, face_index, locations
        face_index, distance = first_hits_reference(np.asarray(self.mesh.triangles), origins, directions)
        ray_index = np.flatnonzero(face_index >= 0)
        return ray_index, face_index[ray_index], origins[ray_index] + distance[ray_index, None] * directions[ray_index]

    def render(self, camera_to_world: Float[np.ndarray, "4 4"], intrinsics: PinholeIntrinsics) -> RenderedView:
        origins, directions = pixel_rays(camera_to_world, intrinsics)
        ray_index, face_index, locations = self.first_hits(origins, directions)
        num_pixels = intrinsics.width * intrinsics.height
        rgb = np.tile(np.asarray(BACKGROUND_RGB, dtype=np.uint8), (num_pixels, 1))
        depth = np.zeros(num_pixels)
        instance = np.zeros(num_pixels, dtype=np.uint16)

        forward = -camera_to_world[:3, 2]
        depth[ray_index] = (locations - origins[ray_index]) @ forward
        instance[ray_index] = self.face_instance[face_index]
        rgb[ray_index] = self._shade(locations, directions[ray_index], face_index)
        shape = (intrinsics.height, intrinsics.width)
        return RenderedView(rgb=rgb.reshape(*shape, 3), depth=depth.reshape(shape), instance=instance.reshape(shape))

    def _shade(
        self,
        points: Float[np.ndarray, "N 3"],
        ray_directions: Float[np.ndarray, "N 3"],
        face_index: np.ndarray,
    ) -> UInt8[np.ndarray, "N 3"]:
        normals = self.face_normals[face_index]
        # Face the viewer: a ray can only see the side it comes from.
        normals = np.where((np.einsum("nd,nd->n", normals, ray_directions) > 0)[:, None], -normals, normals)
        intensity = AMBIENT + DIFFUSE * np.clip(normals @ self.light, 0.0, None)
        albedo = np.empty_like(points)
        object_of_hit = self.face_object[face_index]
        for index, obj in enumerate(self.scene.objects):
            hits = object_of_hit == index
            if hits.any():
                albedo[hits] = np.asarray(obj.albedo) * obj.texture.factor(points[hits])[:, None]
        return np.round(np.clip(albedo * intensity[:, None], 0.0, 1.0) * 255).astype(np.uint8)
