"""A compact file of per-class segmented points, to carry a GPU run's 3D queries to a CPU machine for meshing.

One ``.npz`` (compressed). Every point is stored as three uint16 coordinates on a grid over the bounding box of
all the file's points (so each coordinate is off by at most half a grid step: ``box extent / 65535 / 2``, 31 um
for a 4 m scene), and each point that will be meshed carries the uint16 index of the camera centre it was seen
from, in a float32 table (the camera centres orient the Poisson normals). The file is written atomically and
refused when it would exceed ``MAX_BYTES``.
"""

from __future__ import annotations

import io
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from jaxtyping import Float
from scipy.spatial import cKDTree

from o3drf_eval.atomic import write_bytes_atomic

MAX_BYTES = 16 << 20
LEVELS = 65535
CAMERA_MATCH_TOLERANCE = 1e-4
"""A view point farther than this from every camera centre is not a camera centre: refuse rather than guess."""


@dataclass
class ClassPoints:
    """One method's answer to one class query, in the dataset's original frame."""

    points: Float[np.ndarray, "N 3"]
    """The segmented points (NeRF surface points, or Gaussian centres)."""
    mesh_points: Float[np.ndarray, "M 3"] | None
    """What the export protocol meshes (None: too few points for a mesh); stored once when it is ``points``."""
    mesh_view_points: Float[np.ndarray, "M 3"] | None


def write_points_file(
    path: Path,
    cameras: Float[np.ndarray, "C 3"],
    methods: dict[str, dict[str, ClassPoints]],
    meta: dict,
) -> int:
    """Write ``methods[method][class]``; return the file's size in bytes."""
    cameras = np.asarray(cameras, dtype=np.float64)
    if len(cameras) > LEVELS:
        raise ValueError(f"{len(cameras)} cameras do not fit a uint16 index")
    every = [cameras] + [a for classes in methods.values() for c in classes.values()
                         for a in (c.points, c.mesh_points) if a is not None and len(a)]  # fmt: skip
    stacked = np.concatenate([np.asarray(a, dtype=np.float64).reshape(-1, 3) for a in every])
    low, high = stacked.min(axis=0), stacked.max(axis=0)
    step = np.maximum(high - low, 1e-12) / LEVELS
    tree = cKDTree(cameras)

    def quantise(points: np.ndarray) -> np.ndarray:
        return np.round((np.asarray(points, dtype=np.float64).reshape(-1, 3) - low) / step).astype(np.uint16)

    arrays: dict[str, np.ndarray] = {"cameras": cameras.astype(np.float32)}
    index = {}
    for method, classes in methods.items():
        index[method] = list(classes)
        for number, (name, found) in enumerate(classes.items()):
            key = f"{method}/{number}"
            arrays[f"{key}/points"] = quantise(found.points)
            if found.mesh_points is not None:
                distance, camera = tree.query(np.asarray(found.mesh_view_points, dtype=np.float64).reshape(-1, 3))
                if len(distance) and distance.max() > CAMERA_MATCH_TOLERANCE:
                    raise ValueError(f"{method} '{name}': a view point is {distance.max():.3g} from every camera")
                if not _same_points(found.mesh_points, found.points):  # a NeRF meshes its segmented points
                    arrays[f"{key}/mesh_points"] = quantise(found.mesh_points)
                arrays[f"{key}/mesh_cameras"] = camera.astype(np.uint16)
    header = {**meta, "classes": index, "low": low.tolist(), "step": step.tolist(),
              "max_coordinate_error": (step / 2).tolist()}  # fmt: skip
    arrays["header"] = np.frombuffer(json.dumps(header).encode(), dtype=np.uint8)
    buffer = io.BytesIO()
    np.savez_compressed(buffer, **arrays)
    size = buffer.getbuffer().nbytes
    if size > MAX_BYTES:
        raise ValueError(
            f"the points file would take {size / 2**20:.1f} MiB (> {MAX_BYTES >> 20} MiB): lower --num-points"
        )
    write_bytes_atomic(Path(path), buffer.getvalue())
    return size


def _same_points(a: np.ndarray, b: np.ndarray) -> bool:
    return np.shape(a) == np.shape(b) and np.allclose(a, b, rtol=0, atol=1e-6)


def read_points_file(path: Path) -> tuple[dict, dict[str, dict[str, ClassPoints]]]:
    """The header (with the run's ``meta``) and ``methods[method][class]`` as written (to the grid's precision)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path} not found: pass the --points-out file of a gpu_e2e run")
    with np.load(path) as data:
        header = json.loads(bytes(data["header"]).decode())
        low, step = np.asarray(header["low"]), np.asarray(header["step"])
        cameras = data["cameras"].astype(np.float64)

        def restore(key: str) -> np.ndarray:
            return low + data[key].astype(np.float64) * step

        methods: dict[str, dict[str, ClassPoints]] = {}
        for method, names in header["classes"].items():
            methods[method] = {}
            for number, name in enumerate(names):
                key = f"{method}/{number}"
                points = restore(f"{key}/points")
                meshed = f"{key}/mesh_cameras" in data
                mesh_points = restore(f"{key}/mesh_points") if f"{key}/mesh_points" in data else points
                methods[method][name] = ClassPoints(
                    points,
                    mesh_points if meshed else None,
                    cameras[data[f"{key}/mesh_cameras"].astype(np.int64)] if meshed else None,
                )
    return header, methods
