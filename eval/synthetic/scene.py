"""The procedural tabletop scene: what is where, in metres, with exact ground-truth meshes.

World frame: +Z up, the floor's top face is the plane z = 0, the scene centre is above the origin. Every object
is a watertight triangle mesh resting on the floor (its lowest vertex at z = 0), with a class name that no other
object shares, so one instance id per class. Sizes, colours, rotations about +Z and floor positions are jittered
from the seed; objects keep a gap between their floor footprints, so no two interpenetrate.

The types (``Scene``, ``SceneObject``, the textures) are shared with the indoor room of ``room.py``, whose objects
also carry their native quads and where one class may have several instances (two chairs).

Vertices are rounded to float32 when the scene is built because the meshes are written as float32 PLY: the
rendered geometry and the stored ground truth are then the same numbers.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import trimesh
from jaxtyping import Float

from o3drf_eval.synthetic.quads import QuadMesh

FLOOR_HALF_EXTENT = 0.8
"""The floor is a 1.6 m x 1.6 m slab."""
FLOOR_THICKNESS = 0.04
FLOOR_CHECKER_CELL = 0.1
"""Side of one floor checker square (metres)."""
PLACEMENT_HALF_EXTENT = 0.55
"""Object footprint centres are drawn from [-h, h]^2, which keeps every footprint on the floor."""
FOOTPRINT_GAP = 0.02
"""Minimum clearance between two objects' floor footprints (metres)."""
SCENE_CENTRE: tuple[float, float, float] = (0.0, 0.0, 0.06)
"""The point every camera looks at."""
FLOOR_NAME = "floor"


@dataclass(frozen=True)
class CheckerTexture:
    """Albedo modulated by a checkerboard, so that views have features to match.

    ``planar`` boards vary in x, y only (the floor: its top face is the plane z = 0, where a z-dependent board
    would flicker with the sign of rounding noise); solid boards vary in x, y, z (objects).
    """

    cell: float
    """Side of one square (metres)."""
    dark_factor: float
    """Albedo multiplier of the dark squares (the light squares keep the albedo)."""
    offset: tuple[float, float, float]
    """Shifts the board so objects of one scene do not share square boundaries."""
    planar: bool

    def factor(self, points: Float[np.ndarray, "N 3"]) -> Float[np.ndarray, " N"]:
        cells = np.floor((points - np.asarray(self.offset)) / self.cell).astype(np.int64)
        if self.planar:
            parity = (cells[:, 0] + cells[:, 1]) % 2
        else:
            parity = cells.sum(axis=1) % 2
        return np.where(parity == 0, 1.0, self.dark_factor)


def class_slug(name: str) -> str:
    """File-name form of a class name (``meshes/<slug>.ply``)."""
    return name.replace(" ", "_")


@dataclass(frozen=True)
class CellNoiseTexture:
    """Albedo times a pseudo-random brightness per cubic cell: texture without the checker's period, so a wall
    several metres wide has no two alike patches (an integer hash of the cell, seeded per object)."""

    cell: float
    """Side of one cell (metres)."""
    low: float
    """Darkest multiplier; brightnesses are uniform in [low, 1]."""
    offset: tuple[float, float, float]
    """Shifts the cells; the room puts its walls, floor and ceiling half a cell away from every cell boundary."""
    seed: int

    def factor(self, points: Float[np.ndarray, "N 3"]) -> Float[np.ndarray, " N"]:
        cells = np.floor((points - np.asarray(self.offset)) / self.cell).astype(np.int64).astype(np.uint64)
        # A multiply-xorshift integer hash (wrapping uint64 arithmetic); any well-mixed hash would do.
        seed_mix = np.uint64((self.seed * 0x27D4EB2F165667C5) % (1 << 64))
        mixed = (
            cells[:, 0] * np.uint64(0x9E3779B97F4A7C15)
            ^ cells[:, 1] * np.uint64(0xC2B2AE3D27D4EB4F)
            ^ cells[:, 2] * np.uint64(0x165667B19E3779F9)
            ^ seed_mix
        )
        mixed ^= mixed >> np.uint64(29)
        mixed *= np.uint64(0xBF58476D1CE4E5B9)
        mixed ^= mixed >> np.uint64(32)
        unit = (mixed >> np.uint64(40)).astype(np.float64) / float(1 << 24)
        return self.low + (1.0 - self.low) * unit


@dataclass(frozen=True)
class ProductTexture:
    """Several textures at once (e.g. floor tiles times a fine grain): the product of their factors."""

    parts: tuple[CheckerTexture | CellNoiseTexture, ...]

    def factor(self, points: Float[np.ndarray, "N 3"]) -> Float[np.ndarray, " N"]:
        result = np.ones(len(points))
        for part in self.parts:
            result = result * part.factor(points)
        return result


Texture = CheckerTexture | CellNoiseTexture | ProductTexture


@dataclass(frozen=True)
class SceneObject:
    """One labelled object instance (or the tabletop's floor)."""

    name: str
    """Class name; unique in the tabletop, shared by the instances of one class in the room (two chairs)."""
    instance_id: int
    """Value of its pixels in the instance maps (0 is background); unique per object."""
    mesh: trimesh.Trimesh
    """World frame, metres: watertight when ``closed``, else a single-sided open surface."""
    albedo: tuple[float, float, float]
    """Linear RGB in [0, 1] before texture and shading."""
    texture: Texture
    evaluate: bool
    """Whether the 3D evaluation scores it (the floor is labelled, so its pixels get targets, but not scored)."""
    quads: QuadMesh | None = None
    """The native quads ``mesh`` was triangulated from (the room, for Replica's quad mesh); None: triangles only."""
    closed: bool = True
    """False for the room's walls, floor and ceiling: open surfaces, as Replica's scans are."""

    @property
    def slug(self) -> str:
        return class_slug(self.name)


@dataclass(frozen=True)
class Scene:
    seed: int
    objects: tuple[SceneObject, ...]
    """Instance ids 1, 2, ... in order (the tabletop: the floor first, then the objects)."""
    centre: tuple[float, float, float]
    """Look-at point of the tabletop's cameras; the middle of the room."""

    def class_names(self) -> list[str]:
        """Distinct class names in instance-id order."""
        return list(dict.fromkeys(obj.name for obj in self.objects))

    def class_meshes(self) -> dict[str, trimesh.Trimesh]:
        """One mesh per class: its instances' meshes together (the ground truth of a class query)."""
        meshes = {}
        for name in self.class_names():
            instances = [obj.mesh for obj in self.objects if obj.name == name]
            meshes[name] = instances[0] if len(instances) == 1 else trimesh.util.concatenate(instances)
        return meshes


MeshMaker = Callable[[np.random.Generator], trimesh.Trimesh]


@dataclass(frozen=True)
class _Blueprint:
    """How to build one object class before it is placed."""

    name: str
    albedo: tuple[float, float, float]
    checker_cell: float
    make_mesh: MeshMaker
    """Mesh centred on the origin in x, y, at its final orientation except the random yaw."""


def _jitter(rng: np.random.Generator, value: float, spread: float = 0.15) -> float:
    return float(value * rng.uniform(1.0 - spread, 1.0 + spread))


def _lying_along_x(mesh: trimesh.Trimesh) -> trimesh.Trimesh:
    """Turns a mesh built along +Z (trimesh's cylinders and capsules) to lie along +X."""
    mesh.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, [0.0, 1.0, 0.0]))
    return mesh


# The makers below draw their jitters in the order of their arguments: that order is part of a seed's scene.


def _box(x: float, y: float, z: float) -> MeshMaker:
    return lambda r: trimesh.creation.box((_jitter(r, x), _jitter(r, y), _jitter(r, z)))


def _sphere(radius: float, subdivisions: int, spread: float = 0.15) -> MeshMaker:
    return lambda r: trimesh.creation.icosphere(subdivisions=subdivisions, radius=_jitter(r, radius, spread))


def _cylinder(radius: float, height: float, sections: int, spread: float = 0.15) -> MeshMaker:
    return lambda r: trimesh.creation.cylinder(
        radius=_jitter(r, radius, spread), height=_jitter(r, height, spread), sections=sections
    )


def _cone(radius: float, height: float, sections: int) -> MeshMaker:
    return lambda r: trimesh.creation.cone(radius=_jitter(r, radius), height=_jitter(r, height), sections=sections)


def _torus(major_radius: float, minor_radius: float, major_sections: int, minor_sections: int) -> MeshMaker:
    return lambda r: trimesh.creation.torus(
        major_radius=_jitter(r, major_radius),
        minor_radius=_jitter(r, minor_radius),
        major_sections=major_sections,
        minor_sections=minor_sections,
    )


def _capsule(height: float, radius: float, count: int) -> MeshMaker:
    return lambda r: trimesh.creation.capsule(
        height=_jitter(r, height), radius=_jitter(r, radius), count=[count, count]
    )


def _along_x(make: MeshMaker) -> MeshMaker:
    return lambda r: _lying_along_x(make(r))


_BLUEPRINTS = (
    # The order fixes the instance ids and the draw order from the generator, hence the scene of a seed.
    # name, albedo, checker cell (m), mesh (its sizes in m, each jittered)
    _Blueprint("red box", (0.85, 0.15, 0.12), 0.04, _box(0.16, 0.12, 0.10)),
    _Blueprint("blue sphere", (0.15, 0.30, 0.85), 0.035, _sphere(0.08, subdivisions=3)),
    _Blueprint("green cylinder", (0.15, 0.70, 0.25), 0.04, _cylinder(0.05, 0.24, sections=32)),
    _Blueprint("yellow torus", (0.92, 0.82, 0.15), 0.03, _torus(0.08, 0.025, 48, 16)),
    # Thin: about 2 pixels wide at the default resolution and camera distance.
    _Blueprint("pencil", (0.35, 0.25, 0.18), 0.03, _along_x(_cylinder(0.01, 0.30, sections=12, spread=0.1))),
    # Small: about 4 pixels across.
    _Blueprint("marble", (0.55, 0.85, 0.95), 0.015, _sphere(0.022, subdivisions=2, spread=0.1)),
    _Blueprint("purple cone", (0.55, 0.20, 0.70), 0.035, _cone(0.06, 0.16, sections=32)),
    _Blueprint("orange capsule", (0.95, 0.50, 0.10), 0.03, _along_x(_capsule(0.11, 0.035, count=16))),
    # Tall and narrow: hides parts of other objects from many views.
    _Blueprint("grey pillar", (0.60, 0.60, 0.62), 0.05, _box(0.07, 0.07, 0.40)),
)


def _as_float32_geometry(mesh: trimesh.Trimesh) -> trimesh.Trimesh:
    vertices = np.asarray(mesh.vertices, dtype=np.float32).astype(np.float64)
    return trimesh.Trimesh(vertices=vertices, faces=np.asarray(mesh.faces), process=False)


def _floor(rng: np.random.Generator) -> SceneObject:
    slab = trimesh.creation.box((2 * FLOOR_HALF_EXTENT, 2 * FLOOR_HALF_EXTENT, FLOOR_THICKNESS))
    slab.apply_translation((0.0, 0.0, -FLOOR_THICKNESS / 2))
    albedo = tuple(float(np.clip(v + rng.uniform(-0.04, 0.04), 0.0, 1.0)) for v in (0.78, 0.72, 0.62))
    return SceneObject(
        name=FLOOR_NAME,
        instance_id=1,
        mesh=_as_float32_geometry(slab),
        albedo=albedo,  # type: ignore[arg-type]
        texture=CheckerTexture(cell=FLOOR_CHECKER_CELL, dark_factor=0.45, offset=(0.0, 0.0, 0.0), planar=True),
        evaluate=False,
    )


def _footprint_radius(mesh: trimesh.Trimesh) -> float:
    """Radius of the smallest origin-centred disc containing the mesh's floor projection."""
    return float(np.max(np.linalg.norm(mesh.vertices[:, :2], axis=1)))


def build_scene(seed: int, max_placement_tries: int = 2000) -> Scene:
    """The scene of one seed: the floor plus nine objects of distinct classes (deterministic in ``seed``)."""
    rng = np.random.default_rng(seed)
    objects: list[SceneObject] = [_floor(rng)]
    placed: list[tuple[np.ndarray, float]] = []
    for instance_id, blueprint in enumerate(_BLUEPRINTS, start=2):
        mesh = blueprint.make_mesh(rng)
        mesh.apply_transform(trimesh.transformations.rotation_matrix(rng.uniform(0.0, 2 * np.pi), [0.0, 0.0, 1.0]))
        mesh.apply_translation((0.0, 0.0, -mesh.bounds[0, 2]))
        radius = _footprint_radius(mesh)
        for _ in range(max_placement_tries):
            centre_xy = rng.uniform(-PLACEMENT_HALF_EXTENT, PLACEMENT_HALF_EXTENT, size=2)
            if all(np.linalg.norm(centre_xy - other) >= radius + r + FOOTPRINT_GAP for other, r in placed):
                break
        else:
            raise RuntimeError(
                f"could not place '{blueprint.name}' without overlap after {max_placement_tries} tries (seed {seed})"
            )
        placed.append((centre_xy, radius))
        mesh.apply_translation((centre_xy[0], centre_xy[1], 0.0))
        albedo = tuple(float(np.clip(v + rng.uniform(-0.05, 0.05), 0.0, 1.0)) for v in blueprint.albedo)
        checker_offset = tuple(float(v) for v in rng.uniform(0.0, blueprint.checker_cell, size=3))
        objects.append(
            SceneObject(
                name=blueprint.name,
                instance_id=instance_id,
                mesh=_as_float32_geometry(mesh),
                albedo=albedo,  # type: ignore[arg-type]
                texture=CheckerTexture(
                    cell=_jitter(rng, blueprint.checker_cell, 0.1),
                    dark_factor=0.6,
                    offset=checker_offset,  # type: ignore[arg-type]
                    planar=False,
                ),
                evaluate=True,
            )
        )
    return Scene(seed=seed, objects=tuple(objects), centre=SCENE_CENTRE)
