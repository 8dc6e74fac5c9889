"""Quad-faced meshes, built natively: boxes, open rectangles and surfaces of revolution.

Replica's ``habitat/mesh_semantic.ply`` stores quads, so the indoor room is modelled in quads from the start and
triangulated (each quad ``(a, b, c, d)`` into ``(a, b, c)`` and ``(a, c, d)``, the fan the Replica reader uses)
only for the ray caster and the triangle-mesh ground truth. Every quad built here is planar and convex, and its
corners run counter-clockwise seen from the side its normal points to: the outside of a closed mesh, the
inside of the room for its open walls, floor and ceiling.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import trimesh
from jaxtyping import Float, Int


@dataclass(frozen=True)
class QuadMesh:
    vertices: Float[np.ndarray, "V 3"]
    quads: Int[np.ndarray, "Q 4"]

    def triangles(self) -> Int[np.ndarray, "T 3"]:
        """Two triangles per quad, quad by quad: ``(a, b, c), (a, c, d)``."""
        q = np.asarray(self.quads, dtype=np.int64)
        return np.stack([q[:, [0, 1, 2]], q[:, [0, 2, 3]]], axis=1).reshape(-1, 3)

    def to_trimesh(self) -> trimesh.Trimesh:
        return trimesh.Trimesh(vertices=self.vertices, faces=self.triangles(), process=False)

    def transformed(self, matrix: Float[np.ndarray, "4 4"]) -> "QuadMesh":
        vertices = self.vertices @ matrix[:3, :3].T + matrix[:3, 3]
        return QuadMesh(vertices, self.quads)

    def translated(self, offset: Sequence[float]) -> "QuadMesh":
        return QuadMesh(self.vertices + np.asarray(offset, dtype=np.float64), self.quads)

    def as_float32(self) -> "QuadMesh":
        """Vertices rounded to float32: the numbers the PLY files store, so rendered and stored geometry agree."""
        return QuadMesh(np.asarray(self.vertices, dtype=np.float32).astype(np.float64), self.quads)

    @property
    def bounds(self) -> Float[np.ndarray, "2 3"]:
        return np.stack([self.vertices.min(axis=0), self.vertices.max(axis=0)])


def concatenate(parts: Sequence[QuadMesh]) -> QuadMesh:
    vertices, quads, offset = [], [], 0
    for part in parts:
        vertices.append(part.vertices)
        quads.append(np.asarray(part.quads, dtype=np.int64) + offset)
        offset += len(part.vertices)
    return QuadMesh(np.concatenate(vertices), np.concatenate(quads))


def box(extents: Sequence[float], centre: Sequence[float] = (0.0, 0.0, 0.0)) -> QuadMesh:
    """A closed axis-aligned box: 8 corners, 6 outward-facing quads."""
    half = np.asarray(extents, dtype=np.float64) / 2
    signs = np.array([[x, y, z] for z in (-1, 1) for y in (-1, 1) for x in (-1, 1)], dtype=np.float64)
    vertices = signs * half + np.asarray(centre, dtype=np.float64)
    # Corner index = x + 2 y + 4 z with x, y, z in {0 (low), 1 (high)}.
    quads = np.array(
        [
            [0, 2, 3, 1],  # z low, normal -z
            [4, 5, 7, 6],  # z high, +z
            [0, 1, 5, 4],  # y low, -y
            [2, 6, 7, 3],  # y high, +y
            [0, 4, 6, 2],  # x low, -x
            [1, 3, 7, 5],  # x high, +x
        ]
    )
    return QuadMesh(vertices, quads)


def rectangle(
    corner: Sequence[float], edge_u: Sequence[float], edge_v: Sequence[float], cells: tuple[int, int] = (1, 1)
) -> QuadMesh:
    """An open rectangle ``corner + s edge_u + t edge_v`` (s, t in [0, 1]) of ``cells`` quads, facing
    ``cross(edge_u, edge_v)``: single-sided, as Replica's walls, floors and ceilings are."""
    nu, nv = cells
    if nu < 1 or nv < 1:
        raise ValueError(f"a rectangle needs at least one cell per side, got {cells}")
    s, t = np.meshgrid(np.linspace(0.0, 1.0, nu + 1), np.linspace(0.0, 1.0, nv + 1), indexing="ij")
    vertices = (
        np.asarray(corner, dtype=np.float64)
        + s.reshape(-1, 1) * np.asarray(edge_u, dtype=np.float64)
        + t.reshape(-1, 1) * np.asarray(edge_v, dtype=np.float64)
    )
    index = np.arange((nu + 1) * (nv + 1)).reshape(nu + 1, nv + 1)
    quads = np.stack([index[:-1, :-1], index[1:, :-1], index[1:, 1:], index[:-1, 1:]], axis=-1).reshape(-1, 4)
    return QuadMesh(vertices, quads)


def _cap(ring: np.ndarray, facing_up: bool) -> np.ndarray:
    """A convex ring of an even number of vertices, closed by a fan of quads ``(0, 2k+1, 2k+2, 2k+3)``: each is a
    convex sub-polygon of the ring, so the cap is all quads without a centre vertex."""
    count = len(ring)
    quads = np.array([[ring[0], ring[2 * k + 1], ring[2 * k + 2], ring[2 * k + 3]] for k in range((count - 2) // 2)])
    return quads if facing_up else quads[:, ::-1]


def revolution(profile: Sequence[tuple[float, float]], segments: int = 24) -> QuadMesh:
    """The closed surface swept by a profile ``[(radius, z), ...]`` (bottom to top, every radius > 0) about +Z.

    Consecutive profile points give a band of ``segments`` trapezoids (planar: two circle arcs in parallel
    planes), and the lowest and highest rings are closed by quad fans, so the surface is closed and all quads.
    """
    profile = np.asarray(profile, dtype=np.float64)
    if profile.ndim != 2 or profile.shape[1] != 2 or len(profile) < 2:
        raise ValueError(f"a profile is a list of at least two (radius, z) pairs, got shape {profile.shape}")
    if np.any(profile[:, 0] <= 0):
        raise ValueError("every profile radius must be > 0 (the ends are closed by caps, not by the axis)")
    if segments < 4 or segments % 2:
        raise ValueError(f"segments must be an even number >= 4 (the caps are quad fans), got {segments}")
    angles = 2 * np.pi * np.arange(segments) / segments
    rings = [
        np.stack([radius * np.cos(angles), radius * np.sin(angles), np.full(segments, z)], axis=1)
        for radius, z in profile
    ]
    vertices = np.concatenate(rings)
    index = np.arange(len(vertices)).reshape(len(profile), segments)
    following = np.roll(index, -1, axis=1)
    # Counter-clockwise seen from outside: along the ring, then up the profile.
    bands = np.stack([index[:-1], following[:-1], following[1:], index[1:]], axis=-1).reshape(-1, 4)
    quads = np.concatenate([bands, _cap(index[0], facing_up=False), _cap(index[-1], facing_up=True)])
    return QuadMesh(vertices, quads)
