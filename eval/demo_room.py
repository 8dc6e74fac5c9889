"""``o3drf-demo --scene room``: the indoor room through the Replica commands' code, plus its geometry.

The room (``o3drf-synth --layout room``) is trained with the ``replica-data`` dataparser and scored by the code
``o3drf-eval replica`` runs (``replica_eval``: the ground truth from ``habitat/``, one query per class, volume
F1). Besides the volume F1 the report says what decides it indoors (``surface_metrics``): how far the 3D
query's surface pool lies from the true surfaces, and how much of each class's surface its points cover.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import cv2
import numpy as np
import trimesh

from o3drf_eval import replica_eval
from o3drf_eval.export import Segmented
from o3drf_eval.replica_ground_truth import load_ground_truth, resolve_ground_truth
from o3drf_eval.surface_metrics import DepthViews, class_coverage, distance_summary, distances_to_surface
from o3drf_nerfstudio.paper_constants import PAPER_NUM_POINTS

RELEVANCY_CLASSES = ("wall", "floor", "table")
"""The classes whose relevancy maps the report shows."""
MAX_POOL_POINTS = 200_000
"""The surface pool's distance to the true surfaces is measured on at most this many of its points."""


class RecordingScene(replica_eval.SegmentingScene):
    """What ``replica_eval.score_scene`` queries (a ``SegmentingScene``), with the demo's pool size, keeping each
    query's segmented points for the surface metrics."""

    def __init__(self, scene: replica_eval.SegmentingScene, num_rays: int, seed: int) -> None:
        self.scene = scene
        self.method = scene.method
        self.num_rays = num_rays
        self.seed = seed
        self.segmented: dict[str, Segmented] = {}

    def segment_many(
        self,
        queries,
        threshold: float | None = None,
        num_points: int = PAPER_NUM_POINTS,
        num_rays: int = replica_eval.DEFAULT_NUM_RAYS,
        seed: int = 0,
        mesh: bool = True,
        cleanup: bool = True,
    ) -> dict[str, Segmented]:
        """The wrapped scene's ``segment_many`` at the demo's ray count and seed (the caller's are the
        evaluation's defaults), recorded per query."""
        found = self.scene.segment_many(
            queries, threshold, num_points, num_rays=self.num_rays, seed=self.seed, mesh=mesh, cleanup=cleanup
        )
        self.segmented.update(found)
        return found


def ground_truth(scene_dir: Path) -> dict[str, trimesh.Trimesh]:
    """The room's per-class meshes, read from ``habitat/`` as for any Replica scene."""
    files = resolve_ground_truth(scene_dir.parent, scene_dir.name, "habitat")
    return load_ground_truth(files)


def dataset_views(scene_dir: Path) -> DepthViews:
    """Every view of the room with its exact depth (the nerfstudio files: OpenGL poses, millimetre PNGs)."""
    transforms = json.loads((scene_dir / "transforms.json").read_text())
    scale = float(transforms["depth_unit_scale_factor"])
    depth = np.stack(
        [
            cv2.imread(str(scene_dir / frame["depth_file_path"]), cv2.IMREAD_UNCHANGED).astype(np.float32) * scale
            for frame in transforms["frames"]
        ]
    )
    poses = np.array([frame["transform_matrix"] for frame in transforms["frames"]], dtype=np.float64)
    return DepthViews(poses, depth, transforms["fl_x"], transforms["fl_y"], transforms["cx"], transforms["cy"])


def surface_report(recorder: RecordingScene, gt: dict[str, trimesh.Trimesh], views: DepthViews) -> dict:
    """The pool's distance to all true surfaces, and each class's coverage by its segmented points."""
    pool = recorder.scene._pool(recorder.num_rays, recorder.seed)
    points = pool.points.numpy()
    if len(points) > MAX_POOL_POINTS:
        keep = np.random.default_rng(recorder.seed).choice(len(points), MAX_POOL_POINTS, replace=False)
        points = points[keep]
    everything = trimesh.util.concatenate(list(gt.values()))
    pool_distances = distances_to_surface(recorder.scene.frame.to_original(points), everything)
    per_class = {}
    for class_name, mesh in gt.items():
        part = recorder.segmented.get(replica_eval.class_query(class_name))
        class_points = np.zeros((0, 3)) if part is None else part.points
        per_class[class_name] = dataclasses.asdict(class_coverage(mesh, class_points, views, seed=recorder.seed))
    return {"pool_distance": distance_summary(pool_distances), "per_class": per_class}


def score_room(
    scene,
    scene_dir: Path,
    threshold: float,
    num_points: int,
    num_rays: int,
    pitch: float,
    radius: float,
    seed: int,
    mesh_dir: Path,
) -> dict:
    """``o3drf-eval replica``'s scoring of every class of the room, and the surface metrics."""
    gt = ground_truth(scene_dir)
    classes = replica_eval.select_classes(gt, None)
    recorder = RecordingScene(scene, num_rays, seed)
    score = replica_eval.score_scene(
        recorder, gt, classes, scene_dir.name, threshold, num_points, pitch, radius, mesh_folder=mesh_dir
    )
    per_class = {
        c.class_name: {
            "precision": float(c.precision),
            "recall": float(c.recall),
            "f1": float(c.f1),
            "num_points": c.num_segmented_points,
            "note": c.note,
        }
        for c in score.classes
    }
    return {"per_class": per_class, "surface": surface_report(recorder, gt, dataset_views(scene_dir))}
