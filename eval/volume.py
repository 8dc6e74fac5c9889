"""Volume F1 between a predicted and a ground-truth mesh (the paper's 3D semantic evaluation protocol).

Both volumes are approximated by the points of one regular grid that lie inside each mesh. A grid point is
inside when its generalized winding number exceeds 0.5, which stays meaningful for the non-watertight meshes
that Poisson trimming and Replica produce (a mesh with a hole still encloses most of its interior).
Precision is the share of predicted inside-points that have a ground-truth inside-point within ``radius``;
recall is the same the other way round; F1 is their harmonic mean.

Grid convention: the grid points are the centres of the cells of a ``pitch``-sized voxelisation of the union
of both bounding boxes, centred on that union (so the overhang, when the extent is not a multiple of the
pitch, is split evenly between both sides). Each inside-point therefore stands for ``pitch**3`` of volume,
and no grid point lies on a face of a box whose extent is a multiple of the pitch.

Memory: the union grid is never materialised. Each mesh is only tested on the grid points inside its own
bounding box (the same aligned grid), in chunks of ``chunk_size`` points; only the inside-points are kept.
A 5 m room at 1 cm is 1.25e8 grid points, but two 10 cm objects in it cost 2 x 1000 winding evaluations.

Defaults: ``DEFAULT_PITCH = 0.01`` (1 cm) and ``DEFAULT_RADIUS = 0.02`` (2 cm) for scenes in metres, which
Replica is, and so is the synthetic scene of ``o3drf_eval.synthetic``: the same defaults apply to both.
"""

from __future__ import annotations

import os
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator, NamedTuple, Tuple, Union

import igl
import numpy as np
import trimesh
from jaxtyping import Bool, Float, Int
from rich.progress import Progress
from scipy.spatial import cKDTree

DEFAULT_PITCH = 0.01
"""Grid spacing in scene units; 1 cm for metric scenes (Replica, the synthetic scene)."""
DEFAULT_RADIUS = 0.02
"""Match radius in scene units; 2 cm for metric scenes."""
INSIDE_WINDING_THRESHOLD = 0.5
DEFAULT_CHUNK_SIZE = 1 << 20
"""Points per winding-number / KD-tree batch: about 25 MB of float64 coordinates."""

# Tolerance, in cells, for counting cells and for admitting grid points on a bounding-box face: extents
# like 5.0 / 0.01 come out as 500.00000000000006 in floating point and must not grow an extra cell.
_CELL_EPS = 1e-6
# Show a progress bar only when a mesh needs this many chunks (about a second each on one core).
_PROGRESS_MIN_CHUNKS = 4

MeshLike = Union[trimesh.Trimesh, Tuple[np.ndarray, np.ndarray], str, os.PathLike]


class MeshInputError(ValueError):
    """A mesh argument or file that cannot be used for the volume protocol."""


class EmptyVolumeWarning(RuntimeWarning):
    """One side of a volume F1 has no inside-points, so the score is 0 by convention."""


class VolumeF1(NamedTuple):
    """Result of :func:`volume_f1` / :func:`volume_f1_points` (a NamedTuple: immutable, unpacks like a tuple).

    ``num_pred`` / ``num_gt`` are the numbers of inside grid points (or of given points), so
    ``num * pitch**3`` estimates each volume.
    """

    precision: float
    recall: float
    f1: float
    num_pred: int
    num_gt: int


@dataclass(frozen=True)
class RegularGrid:
    """An axis-aligned lattice: grid point ``(i, j, k)`` is ``origin + pitch * (i, j, k)`` for
    ``0 <= (i, j, k) < shape``. Only its description is stored, never its points."""

    origin: Tuple[float, float, float]
    pitch: float
    shape: Tuple[int, int, int]

    @property
    def num_points(self) -> int:
        return int(np.prod(np.asarray(self.shape, dtype=np.int64)))

    def index_box(
        self, bounds_min: Float[np.ndarray, "3"], bounds_max: Float[np.ndarray, "3"]
    ) -> tuple[Int[np.ndarray, "3"], Int[np.ndarray, "3"]] | None:
        """Index range ``[lo, hi)`` of the grid points inside the closed box, or None when there are none."""
        origin = np.asarray(self.origin)
        lo = np.ceil((np.asarray(bounds_min, dtype=np.float64) - origin) / self.pitch - _CELL_EPS).astype(np.int64)
        hi = np.floor((np.asarray(bounds_max, dtype=np.float64) - origin) / self.pitch + _CELL_EPS).astype(np.int64) + 1
        lo = np.maximum(lo, 0)
        hi = np.minimum(hi, np.asarray(self.shape, dtype=np.int64))
        if np.any(hi <= lo):
            return None
        return lo, hi

    def points_at(self, indices: Int[np.ndarray, "N 3"]) -> Float[np.ndarray, "N 3"]:
        """Coordinates of grid points; the same index always maps to bit-identical coordinates."""
        return np.asarray(self.origin) + self.pitch * indices.astype(np.float64)

    def iter_box_points(
        self, lo: Int[np.ndarray, "3"], hi: Int[np.ndarray, "3"], chunk_size: int = DEFAULT_CHUNK_SIZE
    ) -> Iterator[Float[np.ndarray, "n 3"]]:
        """Grid points with ``lo <= index < hi``, in C order, at most ``chunk_size`` per chunk."""
        box_shape = tuple(int(n) for n in hi - lo)
        total = int(np.prod(np.asarray(box_shape, dtype=np.int64)))
        for start in range(0, total, chunk_size):
            flat = np.arange(start, min(start + chunk_size, total), dtype=np.int64)
            local = np.stack(np.unravel_index(flat, box_shape), axis=-1)
            yield self.points_at(local + lo)


def volume_grid(
    bounds_min: Float[np.ndarray, "3"], bounds_max: Float[np.ndarray, "3"], pitch: float
) -> RegularGrid:
    """The cell-centre grid of spacing ``pitch`` covering the box ``[bounds_min, bounds_max]``.

    Along each axis there are ``ceil(extent / pitch)`` points (at least one), centred in the box: an extent
    that is a multiple of the pitch gives points at ``bounds_min + pitch / 2 + k * pitch``.
    """
    _check_positive_finite("pitch", pitch)
    bounds_min = np.asarray(bounds_min, dtype=np.float64).reshape(3)
    bounds_max = np.asarray(bounds_max, dtype=np.float64).reshape(3)
    if not (np.all(np.isfinite(bounds_min)) and np.all(np.isfinite(bounds_max))):
        raise ValueError(f"grid bounds must be finite, got {bounds_min} .. {bounds_max}")
    extent = bounds_max - bounds_min
    if np.any(extent < 0):
        raise ValueError(f"grid bounds_max {bounds_max} is below bounds_min {bounds_min} on some axis")
    num_cells = np.maximum(1, np.ceil(extent / pitch - _CELL_EPS)).astype(np.int64)
    origin = (bounds_min + bounds_max) / 2 - (num_cells - 1) / 2 * pitch
    return RegularGrid(
        origin=tuple(float(x) for x in origin), pitch=float(pitch), shape=tuple(int(n) for n in num_cells)
    )


def as_vertices_faces(mesh: MeshLike) -> tuple[Float[np.ndarray, "V 3"], Int[np.ndarray, "F 3"]]:
    """``(vertices float64 [V, 3], faces int64 [F, 3])`` of a Trimesh, a ``(V, F)`` pair or a mesh file.

    A mesh with no faces is returned as is (an empty prediction is a valid result); a file that holds a
    point cloud is an error, since it has no volume to score.
    """
    if isinstance(mesh, (str, os.PathLike)):
        vertices, faces = _load_mesh_file(Path(mesh))
    elif isinstance(mesh, trimesh.Trimesh):
        vertices, faces = mesh.vertices, mesh.faces
    elif isinstance(mesh, (tuple, list)) and len(mesh) == 2:
        vertices, faces = mesh
    else:
        raise TypeError(
            f"expected a trimesh.Trimesh, a (vertices, faces) pair or a mesh file path, got {type(mesh).__name__}"
        )
    vertices = np.ascontiguousarray(np.asarray(vertices, dtype=np.float64))
    faces_array = np.asarray(faces)
    if vertices.ndim != 2 or vertices.shape[1] != 3:
        raise MeshInputError(f"mesh vertices must have shape [V, 3], got {vertices.shape}")
    if faces_array.size == 0:
        return vertices, np.zeros((0, 3), dtype=np.int64)
    if faces_array.ndim != 2 or faces_array.shape[1] != 3 or not np.issubdtype(faces_array.dtype, np.integer):
        raise MeshInputError(
            f"mesh faces must be integer triangles of shape [F, 3], got {faces_array.shape} {faces_array.dtype}"
        )
    faces_array = np.ascontiguousarray(faces_array, dtype=np.int64)
    if faces_array.min() < 0 or faces_array.max() >= len(vertices):
        raise MeshInputError(f"mesh faces index vertices outside [0, {len(vertices)})")
    if not np.all(np.isfinite(vertices[faces_array])):
        raise MeshInputError("mesh has non-finite vertex coordinates")
    return vertices, faces_array


def _load_mesh_file(path: Path) -> tuple[np.ndarray, np.ndarray]:
    if not path.is_file():
        raise FileNotFoundError(f"mesh file not found: {path}")
    try:
        loaded = trimesh.load(path, process=False)
        if isinstance(loaded, trimesh.Scene):
            loaded = trimesh.load(path, force="mesh", process=False)
    except ValueError as error:
        raise MeshInputError(f"could not read a mesh from {path}: {error}") from error
    if isinstance(loaded, trimesh.PointCloud):
        raise MeshInputError(
            f"{path} holds a point cloud ({len(loaded.vertices)} points, no faces); the volume protocol needs a "
            "triangle mesh: mesh the points first (o3drf_eval.meshing.poisson_mesh)"
        )
    if not isinstance(loaded, trimesh.Trimesh):
        raise MeshInputError(f"{path} does not hold a triangle mesh (trimesh read a {type(loaded).__name__})")
    return loaded.vertices, loaded.faces


def _winding_numbers(
    vertices: np.ndarray, faces: np.ndarray, points: np.ndarray, exact: bool = False
) -> np.ndarray:
    wind = igl.winding_number if exact else igl.fast_winding_number
    return wind(vertices, faces, np.ascontiguousarray(points, dtype=np.float64))


def _warn_if_inside_out(num_inverted: int, num_inside: int) -> None:
    # An inward-facing mesh has winding -1 inside; the protocol counts only +1, so say why it came out empty.
    if num_inverted > num_inside:
        warnings.warn(
            f"{num_inverted} query points have winding number < -0.5 but only {num_inside} > 0.5: the mesh looks "
            "inside-out (faces oriented inward); flip its faces (trimesh: mesh.invert()) before scoring",
            RuntimeWarning,
            stacklevel=3,
        )


def inside_mesh(
    vertices: Float[np.ndarray, "V 3"],
    faces: Int[np.ndarray, "F 3"],
    points: Float[np.ndarray, "P 3"],
    chunk_size: int = DEFAULT_CHUNK_SIZE,
    exact: bool = False,
) -> Bool[np.ndarray, "P"]:
    """Whether each point's generalized winding number w.r.t. the triangle mesh exceeds 0.5.

    Uses libigl's fast (Barnes-Hut) winding number, ``chunk_size`` points at a time; ``exact=True`` uses the
    exact per-triangle sum instead (O(P F), the reference the fast path is tested against).
    """
    vertices, faces = as_vertices_faces((vertices, faces))
    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"query points must have shape [P, 3], got {points.shape}")
    _check_chunk_size(chunk_size)
    if len(faces) == 0 or len(points) == 0:
        return np.zeros(len(points), dtype=bool)
    inside = np.empty(len(points), dtype=bool)
    num_inverted = 0
    for start in range(0, len(points), chunk_size):
        winding = _winding_numbers(vertices, faces, points[start : start + chunk_size], exact)
        inside[start : start + len(winding)] = winding > INSIDE_WINDING_THRESHOLD
        num_inverted += int(np.count_nonzero(winding < -INSIDE_WINDING_THRESHOLD))
    _warn_if_inside_out(num_inverted, int(np.count_nonzero(inside)))
    return inside


def inside_grid_points(
    mesh: MeshLike, grid: RegularGrid, chunk_size: int = DEFAULT_CHUNK_SIZE
) -> Float[np.ndarray, "K 3"]:
    """The grid points inside the mesh, testing only those in the mesh's bounding box.

    Restricting to the bounding box loses nothing: a point outside the convex hull of the surface sees it
    within a half-space of directions, so its winding number is at most 0.5 in magnitude.
    """
    vertices, faces = as_vertices_faces(mesh)
    _check_chunk_size(chunk_size)
    bounds = mesh_bounds((vertices, faces))
    box = None if bounds is None else grid.index_box(*bounds)
    if box is None:
        return np.zeros((0, 3), dtype=np.float64)
    lo, hi = box
    num_chunks = -(-int(np.prod(hi - lo)) // chunk_size)
    kept: list[np.ndarray] = []
    num_inverted = 0
    with Progress(transient=True, disable=num_chunks < _PROGRESS_MIN_CHUNKS) as progress:
        task = progress.add_task("winding numbers on the grid", total=num_chunks)
        for points in grid.iter_box_points(lo, hi, chunk_size):
            winding = _winding_numbers(vertices, faces, points)
            kept.append(points[winding > INSIDE_WINDING_THRESHOLD])
            num_inverted += int(np.count_nonzero(winding < -INSIDE_WINDING_THRESHOLD))
            progress.advance(task)
    inside = np.concatenate(kept, axis=0)
    _warn_if_inside_out(num_inverted, len(inside))
    return inside


def mesh_bounds(mesh: MeshLike) -> tuple[Float[np.ndarray, "3"], Float[np.ndarray, "3"]] | None:
    """Bounding box of the vertices the faces use, or None for a mesh without faces."""
    vertices, faces = as_vertices_faces(mesh)
    if len(faces) == 0:
        return None
    used = vertices[np.unique(faces)]
    return used.min(axis=0), used.max(axis=0)


def volume_f1(
    pred_mesh: MeshLike,
    gt_mesh: MeshLike,
    pitch: float = DEFAULT_PITCH,
    radius: float = DEFAULT_RADIUS,
    chunk_size: int = DEFAULT_CHUNK_SIZE,
) -> VolumeF1:
    """Volume precision / recall / F1 of a predicted mesh against a ground-truth mesh.

    The grid spans the union of both bounding boxes (see the module docstring for its convention);
    inside-points are those with winding number > 0.5; matching is as in :func:`volume_f1_points`.
    Returns zeros with an :class:`EmptyVolumeWarning` when either mesh has no inside grid point.
    """
    _check_positive_finite("pitch", pitch)
    _check_radius(radius)
    pred = as_vertices_faces(pred_mesh)
    gt = as_vertices_faces(gt_mesh)
    boxes = [box for box in (mesh_bounds(pred), mesh_bounds(gt)) if box is not None]
    if not boxes:
        warnings.warn("both meshes have no faces: volume F1 is 0", EmptyVolumeWarning, stacklevel=2)
        return VolumeF1(0.0, 0.0, 0.0, 0, 0)
    grid = volume_grid(
        np.min([box[0] for box in boxes], axis=0), np.max([box[1] for box in boxes], axis=0), pitch
    )
    pred_points = inside_grid_points(pred, grid, chunk_size)
    gt_points = inside_grid_points(gt, grid, chunk_size)
    return _f1_of_point_sets(pred_points, gt_points, radius, chunk_size, stacklevel=3)


def volume_f1_points(
    pred_points: Float[np.ndarray, "N 3"],
    gt_points: Float[np.ndarray, "M 3"],
    radius: float = DEFAULT_RADIUS,
    chunk_size: int = DEFAULT_CHUNK_SIZE,
) -> VolumeF1:
    """Precision / recall / F1 between two point sets (e.g. inside-points already sampled).

    A predicted point is correct when some ground-truth point lies within ``radius`` (distance <= radius);
    a ground-truth point is covered when some predicted point does. Precision = correct / N,
    recall = covered / M, F1 = 2 P R / (P + R) (0 when both are 0). Returns zeros with an
    :class:`EmptyVolumeWarning` when either set is empty.
    """
    _check_radius(radius)
    _check_chunk_size(chunk_size)
    pred_points = _as_points(pred_points, "pred_points")
    gt_points = _as_points(gt_points, "gt_points")
    return _f1_of_point_sets(pred_points, gt_points, radius, chunk_size, stacklevel=3)


def _f1_of_point_sets(
    pred_points: np.ndarray, gt_points: np.ndarray, radius: float, chunk_size: int, stacklevel: int
) -> VolumeF1:
    num_pred, num_gt = len(pred_points), len(gt_points)
    if num_pred == 0 or num_gt == 0:
        empty = " and ".join(name for name, n in (("prediction", num_pred), ("ground truth", num_gt)) if n == 0)
        warnings.warn(
            f"volume F1: the {empty} has no inside-points (pred {num_pred}, gt {num_gt}); scoring 0",
            EmptyVolumeWarning,
            stacklevel=stacklevel,
        )
        return VolumeF1(0.0, 0.0, 0.0, num_pred, num_gt)
    precision = _share_with_neighbour(pred_points, gt_points, radius, chunk_size)
    recall = _share_with_neighbour(gt_points, pred_points, radius, chunk_size)
    f1 = 0.0 if precision + recall == 0 else 2 * precision * recall / (precision + recall)
    return VolumeF1(precision, recall, f1, num_pred, num_gt)


def _share_with_neighbour(queries: np.ndarray, references: np.ndarray, radius: float, chunk_size: int) -> float:
    """Share of ``queries`` with a reference point at distance <= radius."""
    tree = cKDTree(references)
    # The bound only prunes the search; it is strict (d < bound), and the protocol's "within radius"
    # includes the radius itself, hence the margin and the explicit comparison.
    search_bound = 2 * radius if radius > 0 else np.inf
    matched = 0
    for start in range(0, len(queries), chunk_size):
        distances, _ = tree.query(queries[start : start + chunk_size], k=1, distance_upper_bound=search_bound)
        matched += int(np.count_nonzero(distances <= radius))
    return matched / len(queries)


def _as_points(points: np.ndarray, name: str) -> np.ndarray:
    points = np.asarray(points, dtype=np.float64)
    if points.size == 0:
        return np.zeros((0, 3), dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"{name} must have shape [N, 3], got {points.shape}")
    if not np.all(np.isfinite(points)):
        raise ValueError(f"{name} has non-finite coordinates")
    return points


def _check_positive_finite(name: str, value: float) -> None:
    if not (np.isfinite(value) and value > 0):
        raise ValueError(f"{name} must be a positive finite number (scene units, metres for Replica), got {value}")


def _check_radius(radius: float) -> None:
    if not (np.isfinite(radius) and radius >= 0):
        raise ValueError(f"radius must be a finite number >= 0 (scene units), got {radius}")


def _check_chunk_size(chunk_size: int) -> None:
    if int(chunk_size) != chunk_size or chunk_size < 1:
        raise ValueError(f"chunk_size must be a positive integer, got {chunk_size}")
