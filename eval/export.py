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
from typing import Dict, List, Optional, Sequence

import numpy as np
import trimesh
import tyro

from o3drf_eval.atomic import write_bytes_atomic
from o3drf_eval.frames import DataparserTransform, to_original_frame
from o3drf_eval.meshing import poisson_mesh, write_points_ply
from o3drf_eval.thresholds import paper_threshold

PAPER_NUM_POINTS = 30000
DEFAULT_NUM_RAYS = 1 << 20
"""Rays cast over the training cameras for the NeRF's surface-point pool."""
MIN_MESH_POINTS = 16


def slugify(text: str) -> str:
    slug = re.sub(r"[^a-z0-9]+", "_", text.strip().lower()).strip("_")
    return slug or "query"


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
    """Poisson mesh of the points; None when fewer points than Poisson needs were found."""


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
    ) -> Dict[str, Segmented]:
        """Each query's segmented points and (``mesh``) Poisson mesh; the queries are scored in one batched call."""
        threshold = self.default_threshold if threshold is None else float(threshold)
        found = self.model.segment_queries(self._pool(num_rays, seed), queries, threshold=threshold,
                                           num_points=num_points, seed=seed)
        result = {}
        for query, part in found.items():
            points = self._to_original(part.points.numpy())
            view_points = self._to_original(part.origins.numpy())
            surface = poisson_mesh(points, view_points=view_points) if mesh and len(points) >= MIN_MESH_POINTS else None
            colors = part.colors.numpy().clip(0, 1)
            result[query] = Segmented(query, threshold, points.astype(np.float32), colors, view_points, surface)
        return result

    def segment(self, query: str, threshold: Optional[float] = None, num_points: int = PAPER_NUM_POINTS,
                num_rays: int = DEFAULT_NUM_RAYS, seed: int = 0) -> Segmented:
        if not query.strip():
            raise ValueError("Empty query: give the text of the object to segment")
        return self.segment_many([query], threshold, num_points, num_rays, seed)[query.strip()]

    def _pool(self, num_rays: int, seed: int):
        """The query-independent surface points (NeRF) or Gaussian centres (splat), computed once."""
        key = (num_rays, seed)
        if key not in self._pools:
            cameras = self.pipeline.datamanager.train_dataset.cameras
            self._pools[key] = self.model.query_pool(cameras, num_rays=num_rays, seed=seed)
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

        from o3drf_nerfstudio.queries import relevancy_maps

        queries = [q.strip() for q in queries if q.strip()]
        if not queries:
            raise ValueError("Empty query list")
        self.model.set_queries(queries)
        try:
            with torch.no_grad():
                outputs = self.model.get_outputs_for_camera(camera.to(self.model.device))
        finally:
            self.model.set_queries([])
        return relevancy_maps(outputs, queries).float().cpu().numpy()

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


def main(args: ExportArgs) -> List[dict]:
    from rich.console import Console

    from o3drf_nerfstudio.relevancy import parse_queries

    console = Console()
    queries = parse_queries(args.query)
    if not queries:
        raise ValueError("--query is empty: give the text of the object to segment, e.g. --query 'chair'")
    scene = LoadedScene.load(args.load_config)
    results = []
    for query, segmented in scene.segment_many(queries, args.threshold, args.num_points, args.num_rays).items():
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
