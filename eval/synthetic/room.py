"""The indoor room layout: a furnished room about 5 x 4 x 2.6 m, scanned from inside as Replica's scenes are.

World frame: +Z up, the room is the box ``[0, W] x [0, D] x [0, H]`` (metres). The walls, floor and ceiling are
OPEN single-sided surfaces facing into the room (Replica's scans are); every piece of furniture is closed. The
class list is fixed and uses Replica's names, including its hyphenated ``wall-plug`` and two instances of one
class ``chair``; the seed jitters the room's size, the furniture's sizes, placement, colours and textures.

Everything rests where it would in a real room: table, chairs, sofa, cabinet and lamp on the floor (sofa and
cabinet against walls, the lamp standing in a corner), the book on the table, the vase on the cabinet, the
wall-plug on a wall near the floor. All meshes are built in quads (``quads.py``).

The cameras (``room_trajectory``) loop around the middle of the room at 1.0-1.8 m, looking across the room in
varied directions (up at the ceiling, down at the floor, every sixth view down at the table), so that every
surface is seen from many views; they are lifted where needed to keep clear of the furniture.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from jaxtyping import Float

from o3drf_eval.synthetic import quads
from o3drf_eval.synthetic.quads import QuadMesh
from o3drf_eval.synthetic.render import look_at
from o3drf_eval.synthetic.scene import (
    CellNoiseTexture,
    CheckerTexture,
    ProductTexture,
    Scene,
    SceneObject,
    Texture,
)

ROOM_SIZE = (5.0, 4.0, 2.6)
"""Nominal width (x), depth (y) and height (z) in metres, jittered by the seed."""
SHELL_CELL = 0.04
"""Texture cell of the walls, floor and ceiling (metres); the room's sides are whole multiples of it."""
SHELL_QUAD = 0.5
"""Largest side of one quad of the walls, floor and ceiling (metres)."""
WALL_GAP = 0.02
"""Clearance between furniture placed against a wall and the wall (metres)."""
CAMERA_HEIGHTS = (1.0, 1.8)
"""Range of the cameras' heights above the floor (metres)."""
MIN_CLEARANCE = 0.3
"""No camera comes closer than this to any furniture's bounding box (metres)."""
TABLE_VIEW_EVERY = 6
"""Every n-th view looks down at the table."""
HORIZONTAL_FOV_DEG = 90.0
"""Replica's NICE-SLAM renders: 1200 x 680 pixels at fx = 600."""
CLASS_NAMES = (
    "wall",
    "floor",
    "ceiling",
    "table",
    "chair",
    "sofa",
    "cabinet",
    "lamp",
    "book",
    "vase",
    "wall-plug",
)
"""Every class of the room, in Replica's spelling (the order of their first instance ids)."""


@dataclass(frozen=True)
class RoomLayout:
    """What the cameras need to know besides the meshes."""

    size: tuple[float, float, float]
    table_top_centre: tuple[float, float, float]


def _quantised(rng: np.random.Generator, nominal: float, spread: float) -> float:
    """A jittered side length that is a whole number of texture cells."""
    value = nominal * rng.uniform(1.0 - spread, 1.0 + spread)
    return float(round(value / SHELL_CELL) * SHELL_CELL)


def _cells(length: float) -> int:
    return max(1, int(round(length / SHELL_QUAD)))


def _shell(size: tuple[float, float, float]) -> tuple[QuadMesh, QuadMesh, QuadMesh]:
    """Walls, floor and ceiling, each quad facing into the room."""
    w, d, h = size
    floor = quads.rectangle((0, 0, 0), (w, 0, 0), (0, d, 0), (_cells(w), _cells(d)))
    ceiling = quads.rectangle((0, 0, h), (0, d, 0), (w, 0, 0), (_cells(d), _cells(w)))
    walls = quads.concatenate(
        [
            quads.rectangle((0, 0, 0), (0, 0, h), (w, 0, 0), (_cells(h), _cells(w))),  # y = 0, facing +y
            quads.rectangle((0, d, 0), (w, 0, 0), (0, 0, h), (_cells(w), _cells(h))),  # y = d, facing -y
            quads.rectangle((0, 0, 0), (0, d, 0), (0, 0, h), (_cells(d), _cells(h))),  # x = 0, facing +x
            quads.rectangle((w, 0, 0), (0, 0, h), (0, d, 0), (_cells(h), _cells(d))),  # x = w, facing -x
        ]
    )
    return walls, floor, ceiling


def _box_on(extents: Sequence[float], x: float, y: float, z: float) -> QuadMesh:
    """A box whose bottom face is centred at (x, y, z)."""
    return quads.box(extents, (x, y, z + extents[2] / 2))


def _table(rng: np.random.Generator, x: float, y: float) -> tuple[QuadMesh, tuple[float, float, float], np.ndarray]:
    """Top and four legs; returns the mesh, the top's centre and its half extents (x, y)."""
    length, width = 1.2 * rng.uniform(0.92, 1.08), 0.8 * rng.uniform(0.92, 1.08)
    height, thickness, leg, inset = 0.75 * rng.uniform(0.98, 1.02), 0.04, 0.05, 0.06
    parts = [_box_on((length, width, thickness), x, y, height - thickness)]
    for sx in (-1, 1):
        for sy in (-1, 1):
            lx, ly = x + sx * (length / 2 - inset - leg / 2), y + sy * (width / 2 - inset - leg / 2)
            parts.append(_box_on((leg, leg, height - thickness), lx, ly, 0.0))
    return quads.concatenate(parts), (x, y, height), np.array([length / 2, width / 2])


def _chair(rng: np.random.Generator, x: float, y: float, back_towards: int) -> QuadMesh:
    """Seat, four legs and a backrest on the side ``back_towards`` (-1: -x, +1: +x)."""
    seat, seat_height, thickness, leg = 0.45 * rng.uniform(0.95, 1.05), 0.46, 0.04, 0.04
    back_height = 0.45 * rng.uniform(0.95, 1.05)
    parts = [_box_on((seat, seat, thickness), x, y, seat_height - thickness)]
    for sx in (-1, 1):
        for sy in (-1, 1):
            parts.append(
                _box_on((leg, leg, seat_height - thickness), x + sx * (seat - leg) / 2, y + sy * (seat - leg) / 2, 0.0)
            )
    parts.append(_box_on((thickness, seat, back_height), x + back_towards * (seat - thickness) / 2, y, seat_height))
    return quads.concatenate(parts)


def _sofa(rng: np.random.Generator, x: float, wall_y: float) -> QuadMesh:
    """Base, backrest against the wall at ``wall_y`` (the sofa faces -y) and two arms, resting on one another."""
    width, depth = 1.95 * rng.uniform(0.93, 1.07), 0.85 * rng.uniform(0.95, 1.05)
    seat, back_height, back, arm, arm_height = 0.42, 0.85, 0.2, 0.18, 0.62
    y = wall_y - WALL_GAP - depth / 2
    return quads.concatenate(
        [
            _box_on((width, depth, seat), x, y, 0.0),
            _box_on((width - 2 * arm, back, back_height - seat), x, wall_y - WALL_GAP - back / 2, seat),
            _box_on((arm, depth, arm_height - seat), x - (width - arm) / 2, y, seat),
            _box_on((arm, depth, arm_height - seat), x + (width - arm) / 2, y, seat),
        ]
    )


def _lamp(rng: np.random.Generator) -> QuadMesh:
    """A standing lamp, one closed surface of revolution: base, pole, shade."""
    base, pole, shade_low, shade_high = 0.15, 0.015, 0.18, 0.12
    shade_bottom, top = 1.35 * rng.uniform(0.97, 1.03), 1.6 * rng.uniform(0.97, 1.03)
    profile = [
        (base, 0.0),
        (base, 0.03),
        (pole, 0.03),
        (pole, shade_bottom),
        (shade_low, shade_bottom),
        (shade_high, top),
    ]
    return quads.revolution(profile, segments=24)


def _vase(rng: np.random.Generator) -> QuadMesh:
    scale = rng.uniform(0.9, 1.1)
    profile = [(0.06, 0.0), (0.09, 0.1), (0.05, 0.24), (0.065, 0.3)]
    return quads.revolution([(r * scale, z * scale) for r, z in profile], segments=16)


def _jittered_albedo(rng: np.random.Generator, albedo: tuple[float, float, float]) -> tuple[float, float, float]:
    return tuple(float(np.clip(v + rng.uniform(-0.04, 0.04), 0.0, 1.0)) for v in albedo)  # type: ignore[return-value]


def _object_texture(rng: np.random.Generator, cell: float) -> Texture:
    return CheckerTexture(
        cell=cell * rng.uniform(0.9, 1.1),
        dark_factor=0.6,
        offset=tuple(float(v) for v in rng.uniform(0.0, cell, size=3)),
        planar=False,  # type: ignore[arg-type]
    )


def _shell_texture(rng: np.random.Generator, low: float) -> CellNoiseTexture:
    # Half a cell off the cell boundaries: the sides are whole multiples of SHELL_CELL from the origin, so no
    # wall, floor or ceiling plane lies on a boundary, where rounding noise would flicker the texture.
    return CellNoiseTexture(SHELL_CELL, low, (SHELL_CELL / 2,) * 3, int(rng.integers(1 << 31)))


def build_room(seed: int) -> tuple[Scene, RoomLayout]:
    """The room of one seed (deterministic in ``seed``) and what its cameras need to know."""
    rng = np.random.default_rng(seed)
    w = _quantised(rng, ROOM_SIZE[0], 0.04)
    d = _quantised(rng, ROOM_SIZE[1], 0.04)
    h = _quantised(rng, ROOM_SIZE[2], 0.03)
    walls, floor, ceiling = _shell((w, d, h))

    table_x, table_y = w / 2 + rng.uniform(-0.25, 0.25), d / 2 + rng.uniform(-0.2, 0.15)
    table, top_centre, top_half = _table(rng, table_x, table_y)
    chairs = [
        _chair(rng, table_x + side * (top_half[0] + 0.08 + 0.23), table_y + rng.uniform(-0.15, 0.15), side)
        for side in (-1, 1)
    ]
    sofa = _sofa(rng, w / 2 + rng.uniform(-0.4, 0.4), d)
    cabinet_size = (0.45, 0.9 * rng.uniform(0.9, 1.1), 0.9 * rng.uniform(0.95, 1.08))
    cabinet_y = rng.uniform(0.9, d - 0.9)
    cabinet = _box_on(cabinet_size, WALL_GAP + cabinet_size[0] / 2, cabinet_y, 0.0)
    lamp_y = 0.35 if rng.uniform() < 0.5 else d - 0.35
    lamp = _lamp(rng).translated((w - 0.35, lamp_y, 0.0))
    book_size = (0.22 * rng.uniform(0.9, 1.1), 0.16 * rng.uniform(0.9, 1.1), 0.04 * rng.uniform(0.8, 1.2))
    book_x = top_centre[0] + rng.uniform(-1, 1) * (top_half[0] - 0.2)
    book_y = top_centre[1] + rng.uniform(-1, 1) * (top_half[1] - 0.15)
    book = _box_on(book_size, book_x, book_y, top_centre[2])
    vase = _vase(rng).translated(
        (WALL_GAP + cabinet_size[0] / 2 + rng.uniform(-0.08, 0.08), cabinet_y + rng.uniform(-0.2, 0.2), cabinet_size[2])
    )
    # On the wall opposite the sofa, away from the lamp's corner.
    plug_size = (0.08, 0.02, 0.12)
    plug = quads.box(plug_size, (rng.uniform(0.8, w - 1.2), plug_size[1] / 2, 0.3))

    shell_grey = rng.uniform(-0.03, 0.03)
    specs: list[tuple[str, QuadMesh, tuple[float, float, float], Texture, bool]] = [
        ("wall", walls, (0.84 + shell_grey, 0.80 + shell_grey, 0.72 + shell_grey), _shell_texture(rng, 0.55), False),
        (
            "floor",
            floor,
            (0.62, 0.43, 0.26),
            ProductTexture((CheckerTexture(0.3, 0.75, (0.15, 0.15, 0.0), planar=True), _shell_texture(rng, 0.6))),
            False,
        ),
        ("ceiling", ceiling, (0.93, 0.93, 0.95), _shell_texture(rng, 0.6), False),
        ("table", table, (0.45, 0.28, 0.15), _object_texture(rng, 0.04), True),
        ("chair", chairs[0], (0.72, 0.20, 0.16), _object_texture(rng, 0.03), True),
        ("chair", chairs[1], (0.72, 0.20, 0.16), _object_texture(rng, 0.03), True),
        ("sofa", sofa, (0.18, 0.30, 0.68), _object_texture(rng, 0.05), True),
        ("cabinet", cabinet, (0.32, 0.52, 0.38), _object_texture(rng, 0.04), True),
        ("lamp", lamp, (0.92, 0.80, 0.28), _object_texture(rng, 0.03), True),
        ("book", book, (0.52, 0.18, 0.62), _object_texture(rng, 0.02), True),
        ("vase", vase, (0.10, 0.62, 0.62), _object_texture(rng, 0.02), True),
        ("wall-plug", plug, (0.95, 0.52, 0.08), _object_texture(rng, 0.02), True),
    ]
    objects = []
    for instance_id, (name, mesh, albedo, texture, closed) in enumerate(specs, start=1):
        mesh = mesh.as_float32()
        objects.append(
            SceneObject(
                name=name,
                instance_id=instance_id,
                mesh=mesh.to_trimesh(),
                albedo=_jittered_albedo(rng, albedo),
                texture=texture,
                evaluate=True,
                quads=mesh,
                closed=closed,
            )
        )
    scene = Scene(seed=seed, objects=tuple(objects), centre=(w / 2, d / 2, h / 2))
    return scene, RoomLayout(size=(w, d, h), table_top_centre=top_centre)


def _clearance_height(xy: np.ndarray, boxes: np.ndarray) -> float:
    """The lowest camera height at ``xy`` that keeps MIN_CLEARANCE from every box ([B, 2, 3] bounds)."""
    gap = np.maximum(np.maximum(boxes[:, 0, :2] - xy, xy - boxes[:, 1, :2]), 0.0)
    horizontal = np.linalg.norm(gap, axis=1)
    close = horizontal < MIN_CLEARANCE
    if not close.any():
        return 0.0
    return float(np.max(boxes[close, 1, 2] + np.sqrt(MIN_CLEARANCE**2 - horizontal[close] ** 2)))


def room_trajectory(scene: Scene, layout: RoomLayout, num_views: int) -> Float[np.ndarray, "N 4 4"]:
    """Camera-to-world poses (OpenGL axes) of ``num_views`` views inside the room (deterministic in the seed).

    The cameras go once round an ellipse about the room's middle, their height oscillating in CAMERA_HEIGHTS and
    raised where furniture is below (MIN_CLEARANCE); they look across the room, the heading swinging +-70 deg
    and the pitch between -40 and +25 deg, and every TABLE_VIEW_EVERY-th view looks at the table top.
    """
    if num_views < 1:
        raise ValueError(f"num_views must be >= 1, got {num_views}")
    rng = np.random.default_rng([scene.seed, 1])
    w, d, _ = layout.size
    semi_axes = np.array([w / 2 - 1.05, d / 2 - 0.95])
    t = np.arange(num_views) / num_views
    phase = rng.uniform(0.0, 2 * np.pi, size=4)
    theta = 2 * np.pi * t + phase[0]
    xy = np.array([w / 2, d / 2]) + semi_axes * np.stack([np.cos(theta), np.sin(theta)], axis=1)
    xy += rng.uniform(-0.05, 0.05, size=xy.shape)
    low, high = CAMERA_HEIGHTS
    height = (low + high) / 2 + (high - low) / 2 * np.sin(4 * np.pi * t + phase[1])
    furniture = np.stack([obj.mesh.bounds for obj in scene.objects if obj.closed])
    required = np.array([_clearance_height(p, furniture) for p in xy])
    # Raise where needed, then smooth the raised heights along the (closed) loop and raise again.
    lifted = np.maximum(height, required)
    kernel = np.ones(5) / 5
    smoothed = np.convolve(np.concatenate([lifted[-2:], lifted, lifted[:2]]), kernel, mode="valid")
    height = np.maximum(smoothed[:num_views], required)
    if np.any(height > high + 1e-9):
        raise RuntimeError(f"room seed {scene.seed}: a camera would have to fly above {high} m to clear the furniture")
    yaw = theta + np.pi + np.radians(70.0) * np.sin(6 * np.pi * t + phase[2])
    pitch = np.radians(-7.5 + 32.5 * np.sin(10 * np.pi * t + phase[3]))
    table = np.asarray(layout.table_top_centre)
    poses = []
    for i in range(num_views):
        eye = np.array([xy[i, 0], xy[i, 1], height[i]])
        if i % TABLE_VIEW_EVERY == 0:
            target = table + np.array([*rng.uniform(-0.2, 0.2, size=2), 0.0])
        else:
            target = eye + np.array(
                [np.cos(pitch[i]) * np.cos(yaw[i]), np.cos(pitch[i]) * np.sin(yaw[i]), np.sin(pitch[i])]
            )
        poses.append(look_at(eye, target))
    return np.stack(poses)
