"""Export of a queried 3D volume from a trained o3drf run (the only place ``o3drf_eval`` touches nerfstudio).

``LoadedScene`` wraps a trained o3drf-nerf or o3drf-splat config: segmented points of a text query in the
dataset's ORIGINAL frame (the dataparser's orientation/centring/scale undone), their Poisson mesh, and
relevancy maps rendered at dataset cameras. ``o3drf-export`` is its command line.
"""

from __future__ import annotations

import re
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np
import trimesh
import tyro

from o3drf_eval.atomic import write_bytes_atomic
from o3drf_eval.frames import DataparserTransform, to_original_frame
from o3drf_eval.meshing import poisson_mesh, write_points_ply
from o3drf_eval.thresholds import paper_threshold
from o3drf_nerfstudio.point_cleanup import CleanupConfig

PAPER_NUM_POINTS = 30000
DEFAULT_NUM_RAYS = 1 << 20
"""Rays cast over the training cameras for the NeRF's surface-point pool."""
MIN_MESH_POINTS = 16


def slugify(text: str) -> str:
    slug = re.sub(r"[^a-z0-9]+", "_", text.strip().lower()).strip("_")
    return slug or "query"


@dataclass(frozen=True)
class CropBox:
    """An oriented box in the model's (dataparser) frame, given as ``ns-export pointcloud --obb-*`` takes it."""

    center: Tuple[float, float, float]
    rotation: Tuple[float, float, float]
    """Roll, pitch, yaw in radians."""
    scale: Tuple[float, float, float]
    """Side lengths."""

    def oriented_box(self):
        from nerfstudio.data.scene_box import OrientedBox

        return OrientedBox.from_params(self.center, self.rotation, self.scale)

    @classmethod
    def from_flags(cls, center, rotation, scale) -> Optional["CropBox"]:
        given = [value is not None for value in (center, rotation, scale)]
        if not any(given):
            return None
        if not all(given):
            raise ValueError("--obb-center, --obb-rotation and --obb-scale go together: give all three or none")
        if any(not s > 0 for s in scale):
            raise ValueError(f"--obb-scale must be positive side lengths, got {scale}")
        return cls(tuple(map(float, center)), tuple(map(float, rotation)), tuple(map(float, scale)))


@dataclass
class Segmented:
    query: str
    threshold: float
    points: np.ndarray
    """[N, 3] float32, original dataset frame."""
    colors: np.ndarray
    """[N, 3] float32 in [0, 1]."""
    view_points: np.ndarray
    """[N, 3] the camera centre (original frame) each point was seen from."""
    mesh: Optional[trimesh.Trimesh]
    """Poisson mesh of ``mesh_points``; None when fewer points than Poisson needs were found (or not asked for)."""
    mesh_points: Optional[np.ndarray] = None
    """[M, 3] what the export protocol meshes, original frame: the segmented points (NeRF), or samples on the
    segmented Gaussians (3DGS, ``O3DRFSplatModel.mesh_input``); None when too few points were found."""
    mesh_view_points: Optional[np.ndarray] = None
    """[M, 3] the camera centre each of ``mesh_points`` was seen from (orients the Poisson normals)."""


class LoadedScene:
    """A trained o3drf run, loaded for querying (no targets are built, no weights besides the text encoder's)."""

    def __init__(self, config_path: Path, pipeline) -> None:
        self.config_path = Path(config_path)
        self.pipeline = pipeline
        self.model = pipeline.model
        self.method = getattr(self.model, "o3drf_method", "nerf")
        self.default_threshold = paper_threshold(self.method, "replica")
        self.dataparser_transforms = self.config_path.parent / "dataparser_transforms.json"
        self.frame = DataparserTransform.load(self.dataparser_transforms)
        self._pools: Dict[tuple, object] = {}

    @classmethod
    def load(cls, load_config: Path) -> "LoadedScene":
        load_config = Path(load_config)
        if not load_config.is_file():
            raise FileNotFoundError(f"{load_config} not found: pass the config.yml of a trained run (outputs/.../config.yml)")
        from nerfstudio.utils.eval_utils import eval_setup

        _, pipeline, _, _ = eval_setup(load_config, test_mode="inference")
        if not hasattr(pipeline.model, "relevancy_at_points"):
            raise ValueError(f"{load_config} is a {type(pipeline.model).__name__} run, not o3drf-nerf or o3drf-splat")
        return cls(load_config, pipeline)

    # ------------------------------------------------------------------------------------------------ 3D
    def segment_many(
        self,
        queries: Sequence[str],
        threshold: Optional[float] = None,
        num_points: int = PAPER_NUM_POINTS,
        num_rays: int = DEFAULT_NUM_RAYS,
        seed: int = 0,
        mesh: bool = True,
        cleanup: bool = True,
        crop: Optional[CropBox] = None,
    ) -> Dict[str, Segmented]:
        """Each query's segmented points and (``mesh``) Poisson mesh; the queries are scored in one batched call.

        ``cleanup`` removes each query's stray points before meshing (``o3drf_nerfstudio.point_cleanup``; off is
        the paper's protocol). ``crop`` bounds the candidates by an oriented box in the model's frame.
        """
        threshold = self.default_threshold if threshold is None else float(threshold)
        found = self.model.segment_queries(self._pool(num_rays, seed, crop), queries, threshold=threshold,
                                           num_points=num_points, seed=seed,
                                           cleanup=CleanupConfig() if cleanup else None)
        result = {}
        for query, part in found.items():
            points = self._to_original(part.points.numpy())
            view_points = self._to_original(part.origins.numpy())
            mesh_points = mesh_view_points = surface = None
            if len(points) >= MIN_MESH_POINTS:
                # The 3DGS export protocol meshes samples on the segmented Gaussians, not their centres (README).
                source = self.model.mesh_input(part, num_points, seed) if self.method == "splat" else part
                mesh_points = self._to_original(source.points.numpy())
                mesh_view_points = self._to_original(source.origins.numpy())
                surface = poisson_mesh(mesh_points, view_points=mesh_view_points) if mesh else None
            colors = part.colors.numpy().clip(0, 1)
            result[query] = Segmented(query, threshold, points.astype(np.float32), colors, view_points, surface,
                                      mesh_points, mesh_view_points)
        return result

    def segment(self, query: str, threshold: Optional[float] = None, num_points: int = PAPER_NUM_POINTS,
                num_rays: int = DEFAULT_NUM_RAYS, seed: int = 0) -> Segmented:
        if not query.strip():
            raise ValueError("Empty query: give the text of the object to segment")
        return self.segment_many([query], threshold, num_points, num_rays, seed)[query.strip()]

    def _pool(self, num_rays: int, seed: int, crop: Optional[CropBox] = None):
        """The query-independent surface points (NeRF) or Gaussian centres (splat), computed once."""
        key = (num_rays, seed, crop)
        if key not in self._pools:
            cameras = self.pipeline.datamanager.train_dataset.cameras
            box = None if crop is None else crop.oriented_box()
            self._pools[key] = self.model.query_pool(cameras, num_rays=num_rays, seed=seed, crop=box)
        return self._pools[key]

    def _to_original(self, points: np.ndarray) -> np.ndarray:
        return to_original_frame(points, self.frame.transform, self.frame.scale)

    # ------------------------------------------------------------------------------------------------ 2D
    def image_names(self) -> List[str]:
        names = []
        for dataset in self._datasets():
            names += [Path(f).stem for f in dataset._dataparser_outputs.image_filenames]
        return names

    def _datasets(self):
        manager = self.pipeline.datamanager
        return [d for d in (manager.train_dataset, getattr(manager, "eval_dataset", None)) if d is not None]

    def camera_for_image(self, image_name: str):
        for dataset in self._datasets():
            for index, filename in enumerate(dataset._dataparser_outputs.image_filenames):
                if Path(filename).stem == Path(image_name).stem:
                    return dataset.cameras[index : index + 1]
        raise KeyError(f"no camera of {self.config_path} renders an image named '{image_name}'")

    def render_relevancy(self, camera, queries: Sequence[str]) -> np.ndarray:
        """[Q, H, W] float32 relevancy maps of ``queries`` at one camera."""
        import torch

        queries = [q for q in queries if q.strip()]
        if not queries:
            raise ValueError("Empty query list")
        self.model.set_queries(queries)
        try:
            with torch.no_grad():
                outputs = self.model.get_outputs_for_camera(camera.to(self.model.device))
        finally:
            self.model.set_queries([])
        return np.stack([outputs[f"relevancy_{i}"][..., 0].float().cpu().numpy() for i in range(len(queries))])

    def render_relevancy_at_image(self, image_name: str, queries: Sequence[str]) -> np.ndarray:
        return self.render_relevancy(self.camera_for_image(image_name), queries)


def write_segmented(segmented: Segmented, output_dir: Path) -> dict:
    """Write ``<query>_points.ply`` and ``<query>_mesh.ply``; return what was written."""
    query = segmented.query
    slug = slugify(query)
    written = {"query": query, "threshold": segmented.threshold, "num_points": int(len(segmented.points))}
    written["points"] = str(write_points_ply(output_dir / f"{slug}_points.ply", segmented.points, segmented.colors))
    if segmented.mesh is not None:
        mesh_path = write_bytes_atomic(output_dir / f"{slug}_mesh.ply", trimesh.exchange.ply.export_ply(segmented.mesh))
        written["mesh"] = str(mesh_path)
    return written


@dataclass
class ExportArgs:
    """Segment a text query in 3D and write its points and Poisson mesh (original dataset frame)."""

    load_config: Path
    """config.yml of a trained o3drf-nerf or o3drf-splat run."""
    query: str
    """The text to segment; several separated by ';'."""
    output_dir: Path = Path("exports")
    threshold: Optional[float] = None
    """Relevancy threshold; default the paper's (0.55 NeRF, 0.6 3DGS)."""
    num_points: int = PAPER_NUM_POINTS
    """At most this many segmented points per query (the paper exports 30K)."""
    num_rays: int = DEFAULT_NUM_RAYS
    """NeRF: rays cast over the training cameras for the surface-point pool."""
    cleanup: bool = True
    """Remove each query's stray points before meshing (statistical outliers, negligible clusters);
    --no-cleanup is the paper's protocol."""
    obb_center: Optional[Tuple[float, float, float]] = None
    """Optional crop box centre, in the model's frame (as ns-export pointcloud --obb-center)."""
    obb_rotation: Optional[Tuple[float, float, float]] = None
    """Crop box rotation (roll, pitch, yaw in radians)."""
    obb_scale: Optional[Tuple[float, float, float]] = None
    """Crop box side lengths."""


def main(args: ExportArgs) -> List[dict]:
    from rich.console import Console

    from o3drf_nerfstudio.relevancy import parse_queries

    console = Console()
    queries = parse_queries(args.query)
    if not queries:
        raise ValueError("--query is empty: give the text of the object to segment, e.g. --query 'chair'")
    crop = CropBox.from_flags(args.obb_center, args.obb_rotation, args.obb_scale)
    scene = LoadedScene.load(args.load_config)
    results = []
    segmented_all = scene.segment_many(queries, args.threshold, args.num_points, args.num_rays,
                                       cleanup=args.cleanup, crop=crop)
    for query, segmented in segmented_all.items():
        result = write_segmented(segmented, args.output_dir)
        if "mesh" not in result:
            console.print(f"[yellow]'{query}': only {result['num_points']} points above {result['threshold']}; no mesh")
        console.print(f"[green]'{query}'[/green]: {result['num_points']} points -> {result['points']} {result.get('mesh', '')}")
        results.append(result)
    return results


def entrypoint() -> None:
    args = tyro.cli(ExportArgs)
    try:
        main(args)
    except (FileNotFoundError, ValueError, KeyError) as error:
        print(f"o3drf-export: {error}", file=sys.stderr)
        sys.exit(2)
