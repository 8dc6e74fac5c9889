"""Replica ground truth for the 3D protocol: one mesh per semantic class, in the dataset's metric frame.

Two sources are read:

* the original release: ``<scene>/habitat/mesh_semantic.ply`` (polygon faces with a per-face ``object_id``;
  trimesh drops face properties, hence plyfile) and ``<scene>/habitat/info_semantic.json``
  (``objects[]`` with ``id``, ``class_id``, ``class_name``);
* a mesh with one class id per vertex in a text file (OpenNeRF's ``semantic_labels_<scene>.txt`` for the
  NICE-SLAM ``<scene>_mesh.ply``) plus a class-id -> name table (``<id> <name>`` per line, OpenNeRF's
  ``replica_class_id_to_names.txt``). A triangle takes the class at least two of its vertices carry; a
  triangle whose three vertices disagree lies on a boundary and is left out.

Frames: the files of the original release are all in the Replica frame (z up; habitat-sim rotates to y-up only
when it loads a scene), and the iMAP/NICE-SLAM ``traj.txt`` poses and ``<scene>_mesh.ply`` are in that same
frame, so by default no transform is applied. ``gt_transform`` (a 4x4 text file) maps a mesh whose frame
differs into the trajectory's frame.
"""

from __future__ import annotations

import json
import logging
import re
from collections import Counter
from pathlib import Path

import numpy as np
import trimesh
from jaxtyping import Float, Int
from plyfile import PlyData

from o3drf_eval.atomic import write_bytes_atomic
from o3drf_nerfstudio.json_files import read_json_file

logger = logging.getLogger(__name__)

# The eight scenes of the paper's per-scene Replica table, in its column order.
REPLICA_SCENES = ("office0", "office1", "office2", "office3", "office4", "room0", "room1", "room2")
# Labels that name no object: scoring a query for them means nothing.
UNLABELLED_CLASS_NAMES = ("undefined",)
CLASS_INDEX_FILE = "classes.json"
SEMANTIC_MESH_FILE = "habitat/mesh_semantic.ply"
"""The original release's semantic mesh, relative to a scene folder: quad faces with a per-face ``object_id``."""
INFO_SEMANTIC_FILE = "habitat/info_semantic.json"
"""Its object table: ``objects[]`` (``id``, ``class_id``, ``class_name``), ``classes[]`` (``id``, ``name``)."""


def triangulate_polygons(
    polygons: list[np.ndarray] | np.ndarray,
) -> tuple[Int[np.ndarray, "T 3"], Int[np.ndarray, " T"]]:
    """Fan-triangulate polygon faces; returns the triangles and, for each, the index of its polygon."""
    lengths = np.fromiter((len(polygon) for polygon in polygons), dtype=np.int64, count=len(polygons))
    if np.any(lengths < 3):
        raise ValueError(f"faces need at least 3 vertices; face {int(np.argmax(lengths < 3))} has fewer")
    triangles, sources = [], []
    for length in np.unique(lengths):
        which = np.flatnonzero(lengths == length)
        corners = np.stack([np.asarray(polygons[i], dtype=np.int64) for i in which])  # [P, L]
        for k in range(1, int(length) - 1):
            triangles.append(np.stack([corners[:, 0], corners[:, k], corners[:, k + 1]], axis=1))
            sources.append(which)
    triangles = np.concatenate(triangles)
    sources = np.concatenate(sources)
    # Keep the file's face order so that a class mesh lists its faces in the order they were stored.
    order = np.argsort(sources, kind="stable")
    return triangles[order], sources[order]


def read_ply_mesh(
    path: Path, face_property: str | None = None
) -> tuple[Float[np.ndarray, "V 3"], Int[np.ndarray, "T 3"], np.ndarray | None]:
    """Vertices, triangles and (optionally) one per-face property carried over to each face's triangles."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"mesh {path} not found")
    ply = PlyData.read(str(path))
    names = [element.name for element in ply.elements]
    if "vertex" not in names or "face" not in names:
        raise ValueError(f"{path}: a mesh PLY needs 'vertex' and 'face' elements, found {names}")
    vertex = ply["vertex"].data
    vertices = np.stack([vertex["x"], vertex["y"], vertex["z"]], axis=1).astype(np.float64)
    face = ply["face"].data
    index_field = next((name for name in ("vertex_indices", "vertex_index") if name in face.dtype.names), None)
    if index_field is None:
        raise ValueError(f"{path}: the face element has no vertex_indices list ({face.dtype.names})")
    triangles, sources = triangulate_polygons(face[index_field])
    if triangles.size and (triangles.min() < 0 or triangles.max() >= len(vertices)):
        raise ValueError(f"{path}: faces index vertices outside 0..{len(vertices) - 1}")
    if face_property is None:
        return vertices, triangles, None
    if face_property not in face.dtype.names:
        raise ValueError(f"{path}: faces have no '{face_property}' property (they have {face.dtype.names})")
    return vertices, triangles, np.asarray(face[face_property])[sources]


def apply_transform(vertices: Float[np.ndarray, "V 3"], transform: Float[np.ndarray, "4 4"] | None):
    if transform is None:
        return vertices
    transform = np.asarray(transform, dtype=np.float64)
    if transform.shape != (4, 4):
        raise ValueError(f"a ground-truth transform is a 4x4 matrix, got shape {transform.shape}")
    return vertices @ transform[:3, :3].T + transform[:3, 3]


def load_transform(path: Path) -> Float[np.ndarray, "4 4"]:
    """A 4x4 matrix as text (16 numbers, row-major; whitespace or newlines between them)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"transform file {path} not found")
    values = np.loadtxt(path, dtype=np.float64).reshape(-1)
    if values.size != 16:
        raise ValueError(f"{path}: a 4x4 transform needs 16 numbers, found {values.size}")
    return values.reshape(4, 4)


def read_info_semantic(path: Path) -> dict[int, str]:
    """``info_semantic.json`` -> {object id: class name}."""
    data = read_json_file(path, "Replica's habitat/info_semantic.json")
    if not isinstance(data, dict) or not isinstance(data.get("objects"), list):
        raise ValueError(f"{path}: expected an 'objects' list of {{id, class_id, class_name}}")
    class_names = {int(entry["id"]): str(entry["name"]) for entry in data.get("classes", [])}
    object_classes = {}
    for entry in data["objects"]:
        if "class_name" in entry:
            object_classes[int(entry["id"])] = str(entry["class_name"])
        elif int(entry.get("class_id", -1)) in class_names:
            object_classes[int(entry["id"])] = class_names[int(entry["class_id"])]
        else:
            raise ValueError(f"{path}: object {entry.get('id')} has neither class_name nor a known class_id")
    return object_classes


def read_class_name_table(path: Path) -> dict[int, str]:
    """``<id> <name>`` per line (the name may hold spaces) -> {id: name}."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"class-id table {path} not found ('<id> <name>' per line)")
    table = {}
    for line_number, line in enumerate(path.read_text(encoding="utf-8").splitlines(), start=1):
        if not line.strip():
            continue
        parts = line.split(maxsplit=1)
        if len(parts) != 2 or not re.fullmatch(r"-?\d+", parts[0]):
            raise ValueError(f"{path}:{line_number}: expected '<integer id> <class name>', got {line!r}")
        table[int(parts[0])] = parts[1].strip()
    return table


def read_vertex_labels(path: Path) -> Int[np.ndarray, " V"]:
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"per-vertex label file {path} not found (one class id per line)")
    return np.loadtxt(path, dtype=np.int64, ndmin=1)


def majority_vertex_label(triangle_labels: Int[np.ndarray, "T 3"]) -> tuple[Int[np.ndarray, " T"], np.ndarray]:
    """The label at least two corners share; the mask says which triangles have one."""
    a, b, c = triangle_labels[:, 0], triangle_labels[:, 1], triangle_labels[:, 2]
    label = np.where(a == b, a, np.where(b == c, b, c))
    agreed = (a == b) | (b == c) | (a == c)
    return label, agreed


def meshes_by_class(
    vertices: Float[np.ndarray, "V 3"],
    triangles: Int[np.ndarray, "T 3"],
    triangle_class: list[str | None],
    exclude: tuple[str, ...] = UNLABELLED_CLASS_NAMES,
) -> dict[str, trimesh.Trimesh]:
    """One mesh per class name from the triangles labelled with it (``None`` = no class)."""
    groups: dict[str, list[int]] = {}
    for index, name in enumerate(triangle_class):
        if name is not None and name not in exclude:
            groups.setdefault(name, []).append(index)
    meshes = {}
    for name in sorted(groups):
        mesh = trimesh.Trimesh(vertices=vertices, faces=triangles[groups[name]], process=False)
        mesh.remove_unreferenced_vertices()
        meshes[name] = mesh
    return meshes


def class_meshes_from_habitat(
    mesh_path: Path,
    info_path: Path,
    transform: Float[np.ndarray, "4 4"] | None = None,
    exclude: tuple[str, ...] = UNLABELLED_CLASS_NAMES,
) -> dict[str, trimesh.Trimesh]:
    """Per-class meshes from ``mesh_semantic.ply`` (per-face ``object_id``) and ``info_semantic.json``."""
    vertices, triangles, object_ids = read_ply_mesh(mesh_path, face_property="object_id")
    object_classes = read_info_semantic(info_path)
    unknown = Counter(int(i) for i in object_ids if int(i) not in object_classes)
    if unknown:
        logger.warning(
            "%s: %d faces carry object ids missing from %s (%s); they belong to no class",
            mesh_path,
            sum(unknown.values()),
            info_path,
            sorted(unknown)[:10],
        )
    names = [object_classes.get(int(i)) for i in object_ids]
    return meshes_by_class(apply_transform(vertices, transform), triangles, names, exclude)


def instance_meshes_from_habitat(
    mesh_path: Path,
    info_path: Path,
    transform: Float[np.ndarray, "4 4"] | None = None,
    exclude: tuple[str, ...] = UNLABELLED_CLASS_NAMES,
) -> dict[str, list[tuple[int, trimesh.Trimesh]]]:
    """Per class, its instances' meshes with their object ids (ascending): the faces of ``mesh_semantic.ply``
    that carry each object id of ``info_semantic.json``."""
    vertices, triangles, object_ids = read_ply_mesh(mesh_path, face_property="object_id")
    object_classes = read_info_semantic(info_path)
    vertices = apply_transform(vertices, transform)
    object_ids = np.asarray(object_ids, dtype=np.int64)
    instances: dict[str, list[tuple[int, trimesh.Trimesh]]] = {}
    for object_id in np.unique(object_ids):
        name = object_classes.get(int(object_id))
        if name is None or name in exclude:
            continue
        mesh = trimesh.Trimesh(vertices=vertices, faces=triangles[object_ids == object_id], process=False)
        mesh.remove_unreferenced_vertices()
        instances.setdefault(name, []).append((int(object_id), mesh))
    return dict(sorted(instances.items()))


def class_meshes_from_vertex_labels(
    mesh_path: Path,
    labels_path: Path,
    class_names: dict[int, str],
    transform: Float[np.ndarray, "4 4"] | None = None,
    exclude: tuple[str, ...] = UNLABELLED_CLASS_NAMES,
) -> dict[str, trimesh.Trimesh]:
    """Per-class meshes from a mesh and one class id per vertex (see the module note on boundaries)."""
    vertices, triangles, _ = read_ply_mesh(mesh_path)
    labels = read_vertex_labels(labels_path)
    if len(labels) != len(vertices):
        raise ValueError(f"{labels_path} has {len(labels)} labels but {mesh_path} has {len(vertices)} vertices")
    label, agreed = majority_vertex_label(labels[triangles])
    unknown = sorted({int(i) for i in np.unique(label[agreed])} - set(class_names))
    if unknown:
        logger.warning(
            "class ids %s of %s are not in the class-id table; their faces belong to no class",
            unknown[:10],
            labels_path,
        )
    names = [class_names.get(int(i)) if ok else None for i, ok in zip(label, agreed, strict=True)]
    return meshes_by_class(apply_transform(vertices, transform), triangles, names, exclude)


def find_habitat_files(root: Path, scene: str) -> tuple[Path, Path]:
    """``<root>/<scene>/habitat/`` for ``office0`` or the original release's ``office_0`` spelling."""
    spellings = [scene, re.sub(r"(\D)(\d+)$", r"\1_\2", scene)]
    tried = []
    for spelling in dict.fromkeys(spellings):
        mesh, info = Path(root) / spelling / SEMANTIC_MESH_FILE, Path(root) / spelling / INFO_SEMANTIC_FILE
        if mesh.is_file() and info.is_file():
            return mesh, info
        tried.append(str(mesh.parent))
    raise FileNotFoundError(f"no {SEMANTIC_MESH_FILE} + {INFO_SEMANTIC_FILE} for scene {scene!r}; looked in {tried}")


def _slug(name: str) -> str:
    return re.sub(r"[^A-Za-z0-9._-]+", "_", name).strip("_") or "class"


def write_class_meshes(meshes: dict[str, trimesh.Trimesh], folder: Path) -> Path:
    """``<folder>/<class>.ply`` per class plus ``classes.json`` ({class name: file name}); returns the index."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    index, used = {}, set()
    for name, mesh in meshes.items():
        stem, suffix = _slug(name), 1
        while stem.lower() in used:
            suffix += 1
            stem = f"{_slug(name)}_{suffix}"
        used.add(stem.lower())
        write_bytes_atomic(folder / f"{stem}.ply", trimesh.exchange.ply.export_ply(mesh, encoding="binary"))
        index[name] = f"{stem}.ply"
    index_path = folder / CLASS_INDEX_FILE
    write_bytes_atomic(index_path, json.dumps(index, indent=2, sort_keys=True).encode("utf-8"))
    return index_path


def read_class_meshes(folder: Path) -> dict[str, trimesh.Trimesh]:
    """Read what ``write_class_meshes`` wrote."""
    index_path = Path(folder) / CLASS_INDEX_FILE
    index = read_json_file(index_path, "write per-class meshes with write_class_meshes first")
    meshes = {}
    for name, file_name in index.items():
        path = Path(folder) / file_name
        if not path.is_file():
            raise FileNotFoundError(f"{path} listed in {index_path} is missing")
        meshes[name] = trimesh.load(path, process=False, force="mesh")
    return meshes
