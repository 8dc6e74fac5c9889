"""Export of a queried 3D volume from a trained o3drf run (the only place ``o3drf_eval`` touches nerfstudio).

``LoadedScene`` wraps a trained o3drf-nerf or o3drf-splat config: segmented points of a text query in the
dataset's ORIGINAL frame (the dataparser's orientation/centring/scale undone), their Poisson mesh, and
relevancy maps rendered at dataset cameras. ``o3drf-export`` is its command line; its files are named and
listed as ``o3drf_eval.export.files`` describes.
"""

from __future__ import annotations

import hashlib
import inspect
import sys
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
import trimesh
import tyro
from rich.console import Console

from o3drf_eval.atomic import write_bytes_atomic
from o3drf_eval.export.files import (
    FILE_KEYS,
    INSTANCE_FILE_KEYS,
    existing_instance_files,
    instance_paths,
    query_paths,
    read_export_folder,
    write_manifest,
)
from o3drf_eval.export.frames import DataparserTransform, to_original_frame
from o3drf_eval.export.instances import Instance, mesh_instances, split_instances
from o3drf_eval.export.meshing import export_mesh, write_points_ply
from o3drf_eval.export.volumes import (
    MESH_PROTOCOLS,
    DatasetVolume,
    MeshProtocol,
    check_protocols,
    in_dataset_frame,
    volume_bytes,
    volume_mesh,
)
from o3drf_eval.inputs import MissingInputError, check_output_dir, check_segmentation_numbers
from o3drf_nerfstudio.input_errors import InputError, shows_tracebacks
from o3drf_nerfstudio.paper_constants import PAPER_NUM_POINTS, paper_threshold
from o3drf_nerfstudio.point_cleanup import CleanupConfig
from o3drf_nerfstudio.progress import track
from o3drf_nerfstudio.volume_query import VolumeConfig

DEFAULT_NUM_RAYS = 1 << 20
"""Rays cast over the training cameras for the NeRF's surface-point pool."""
MIN_MESH_POINTS = 16
EXIT_BAD_INPUT = 2
EXIT_INCOMPLETE = 3
"""``o3drf-export``'s status when some query got too few points for a mesh (the manifest says which)."""


class RunConfigError(MissingInputError, ValueError):
    """A ``--load-config`` that is not the config.yml of a trained o3drf run (a ValueError too, as callers of
    ``LoadedScene.load`` caught before)."""


@dataclass(frozen=True)
class CropBox:
    """An oriented box in the model's (dataparser) frame, given as ``ns-export pointcloud --obb-*`` takes it."""

    center: tuple[float, float, float]
    rotation: tuple[float, float, float]
    """Roll, pitch, yaw in radians."""
    scale: tuple[float, float, float]
    """Side lengths."""

    def oriented_box(self):
        from nerfstudio.data.scene_box import OrientedBox

        return OrientedBox.from_params(self.center, self.rotation, self.scale)

    @classmethod
    def from_flags(cls, center, rotation, scale) -> "CropBox" | None:
        given = [value is not None for value in (center, rotation, scale)]
        if not any(given):
            return None
        if not all(given):
            raise MissingInputError("--obb-center, --obb-rotation and --obb-scale go together: give all three or none")
        if any(not s > 0 for s in scale):
            raise MissingInputError(f"--obb-scale must be positive side lengths, got {scale}")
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
    mesh: trimesh.Trimesh | None
    """Poisson mesh of ``mesh_points``; None when fewer points than Poisson needs were found (or not asked for)."""
    mesh_points: np.ndarray | None = None
    """[M, 3] what the export protocol meshes, original frame: the segmented points (NeRF), or samples on the
    segmented Gaussians (3DGS, ``O3DRFSplatModel.mesh_input``); None when too few points were found."""
    mesh_view_points: np.ndarray | None = None
    """[M, 3] the camera centre each of ``mesh_points`` was seen from (orients the Poisson normals)."""
    volume: DatasetVolume | None = None
    """The volumetric protocol's voxel occupancy (dataset frame); None when it was not asked for."""
    volume_mesh: trimesh.Trimesh | None = None
    """The volume's watertight marching-cubes mesh; None when the volume or meshing was not asked for."""
    relevancy: np.ndarray | None = None
    """[N] float32, the query's relevancy at each point; None where it was not kept."""

    def mesh_for(self, protocol: MeshProtocol) -> trimesh.Trimesh | None:
        """The mesh a protocol exports and scores (``o3drf_eval.export.volumes.MESH_PROTOCOLS``)."""
        return self.mesh if protocol == "poisson" else self.volume_mesh


def check_method_registered(method_name: str) -> None:
    """RunConfigError unless nerfstudio knows ``method_name``: its eval_setup (1.1.5) looks the run's method up in
    the registry it fills from installed packages' entry points, and raises a bare KeyError when o3drf's code is
    importable (on PYTHONPATH) but the package is not installed."""
    from nerfstudio.configs.method_configs import all_methods

    if method_name not in all_methods:
        raise RunConfigError(
            f"nerfstudio does not know the method {method_name!r} of this run: the o3drf package is not installed "
            "in this environment (nerfstudio finds methods through installed entry points, not through PYTHONPATH); "
            "run `pip install -e .` (or `pip install --no-deps --no-build-isolation -e .` offline) in the o3drf "
            "checkout"
        )


def run_config_path(load_config: Path) -> Path:
    """The config.yml ``--load-config`` names (the file, or the one in a run folder); ``RunConfigError`` if none."""
    from o3drf_nerfstudio.input_errors import InputError
    from o3drf_nerfstudio.run_folders import run_config_file

    try:
        return run_config_file(load_config, "--load-config")
    except InputError as error:
        raise RunConfigError(str(error)) from None


def read_run_config(load_config: Path):
    """The nerfstudio ``TrainerConfig`` of an o3drf run (its config.yml or its folder), checked before anything is
    built: a readable YAML file, an o3drf method, a whole checkpoint to load. Raises ``RunConfigError`` saying what
    is wrong."""
    import yaml
    from nerfstudio.engine.trainer import TrainerConfig

    from o3drf_nerfstudio.input_errors import InputError
    from o3drf_nerfstudio.query_model import QueryModel
    from o3drf_nerfstudio.run_folders import latest_checkpoint

    load_config = run_config_path(load_config)
    try:
        # Read as nerfstudio 1.1.5's eval_setup reads it (yaml.Loader), which asserts instead of explaining.
        config = yaml.load(load_config.read_text(encoding="utf-8"), Loader=yaml.Loader)
    except (yaml.YAMLError, UnicodeDecodeError, AttributeError, TypeError) as error:
        raise RunConfigError(
            f"{load_config} is not a nerfstudio config.yml ({type(error).__name__}: {str(error).splitlines()[0]}); "
            "pass the config.yml that ns-train wrote in the run folder"
        ) from error
    if not isinstance(config, TrainerConfig):
        raise RunConfigError(
            f"{load_config} holds a {type(config).__name__}, not a nerfstudio training config; pass the config.yml "
            "that ns-train wrote in the run folder (outputs/<experiment>/<method>/<timestamp>/config.yml)"
        )
    model_class = getattr(config.pipeline.model, "_target", None)
    if not (isinstance(model_class, type) and issubclass(model_class, QueryModel)):
        raise RunConfigError(
            f"{load_config} is a {config.method_name} run, not o3drf-nerf or o3drf-splat: train one with "
            "ns-train o3drf-nerf (or o3drf-splat --load-nerf ...) to query it in 3D"
        )
    check_method_registered(config.method_name)
    try:  # where eval_setup loads from: it sys.exit()s without one, and torch fails on a truncated one
        latest_checkpoint(config.get_checkpoint_dir(), "--load-config")
    except InputError as error:
        raise RunConfigError(str(error)) from None
    return config


class LoadedScene:
    """A trained o3drf run, loaded for querying (no targets are built, no weights besides the text encoder's)."""

    def __init__(self, config_path: Path, pipeline, checkpoint_path: Path | None = None) -> None:
        self.config_path = Path(config_path)
        self.pipeline = pipeline
        self.model = pipeline.model
        self.checkpoint_path = None if checkpoint_path is None else Path(checkpoint_path)
        """The checkpoint the weights came from; keys the on-disk pool cache (None: no cache)."""
        self.method = self.model.o3drf_method
        self.default_threshold = paper_threshold(self.method, "replica")
        self.dataparser_transforms = self.config_path.parent / "dataparser_transforms.json"
        self.frame = DataparserTransform.load(self.dataparser_transforms)
        self._pools: dict[tuple, object] = {}
        self.keep_pool_features = False
        """NeRF: keep the field's features at the last pool scored (``pool_relevancy``): each query then costs a
        product with its text embedding instead of a pass of the field over the pool (N x D floats held on the
        model's device: 1.8 GB for 900K points of 512)."""
        self._pool_features: tuple[object, object] | None = None

    @classmethod
    def load(cls, load_config: Path) -> "LoadedScene":
        """Load a run (its config.yml or its folder); a missing, garbage or non-o3drf config, or a run without a
        whole checkpoint, raises ``RunConfigError`` before any model is built."""
        from nerfstudio.utils.eval_utils import eval_setup

        from o3drf_nerfstudio.query_model import QueryModel

        load_config = run_config_path(load_config)
        read_run_config(load_config)
        _, pipeline, checkpoint_path, _ = eval_setup(Path(load_config), test_mode="inference")
        if not isinstance(pipeline.model, QueryModel):
            raise RunConfigError(
                f"{load_config} is a {type(pipeline.model).__name__} run, not o3drf-nerf or o3drf-splat"
            )
        return cls(load_config, pipeline, checkpoint_path)

    # ------------------------------------------------------------------------------------------------ 3D
    def segment(
        self,
        query: str,
        threshold: float | None = None,
        num_points: int = PAPER_NUM_POINTS,
        num_rays: int = DEFAULT_NUM_RAYS,
        seed: int = 0,
        **options,
    ) -> Segmented:
        """One query's segment (``segment_many``'s options: mesh, cleanup, crop, volume)."""
        if not query.strip():
            raise ValueError("Empty query: give the text of the object to segment")
        return self.segment_many([query], threshold, num_points, num_rays, seed, **options)[query.strip()]

    def segment_many(
        self,
        queries: Sequence[str],
        threshold: float | None = None,
        num_points: int = PAPER_NUM_POINTS,
        num_rays: int = DEFAULT_NUM_RAYS,
        seed: int = 0,
        mesh: bool = True,
        cleanup: bool = True,
        crop: CropBox | None = None,
        volume: VolumeConfig | None = None,
    ) -> dict[str, Segmented]:
        """Each query's segmented points and (``mesh``) Poisson mesh; the queries are scored in one batched call.

        ``cleanup`` removes each query's stray points before meshing (``o3drf_nerfstudio.point_cleanup``; off is
        the paper's protocol). ``crop`` bounds the candidates by an oriented box in the model's frame. ``volume``
        adds the volumetric protocol's occupancy (``o3drf_nerfstudio.volume_query``) and, with ``mesh``, its
        marching-cubes mesh.
        """
        import torch

        from o3drf_nerfstudio.surface_query import segment_queries

        threshold = self.default_threshold if threshold is None else float(threshold)
        pool = self._pool(num_rays, seed, crop)
        with torch.no_grad():
            found = segment_queries(
                lambda texts: self.pool_relevancy(pool, texts),
                pool,
                queries,
                threshold=threshold,
                num_points=num_points,
                seed=seed,
                cleanup=CleanupConfig() if cleanup else None,
            )
        volumes = {} if volume is None else self._volumes(pool, found, threshold, volume)
        result = {}
        for query, part in track(
            found.items(),
            "Poisson meshing",
            total=len(found),
            transient=True,
            disable=not mesh,
            console=Console(stderr=True),
        ):
            points = self._to_original(part.points.numpy())
            view_points = self._to_original(part.origins.numpy())
            mesh_points = mesh_view_points = surface = None
            if len(points) >= MIN_MESH_POINTS:
                # The 3DGS export protocol meshes samples on the segmented Gaussians, not their centres (README).
                source = self.model.mesh_input(part, num_points, seed)
                mesh_points = self._to_original(source.points.numpy())
                mesh_view_points = self._to_original(source.origins.numpy())
                surface = export_mesh(self.method, mesh_points, mesh_view_points) if mesh else None
            colors = part.colors.numpy().clip(0, 1)
            occupied = volumes.get(query)
            result[query] = Segmented(
                query,
                threshold,
                points.astype(np.float32),
                colors,
                view_points,
                surface,
                mesh_points,
                mesh_view_points,
                occupied,
                volume_mesh(occupied) if mesh and occupied is not None else None,
                None if part.relevancy is None else part.relevancy.numpy().astype(np.float32),
            )
        return result

    def _volumes(self, pool, found: dict, threshold: float, config: VolumeConfig) -> dict[str, DatasetVolume]:
        """Each query's volumetric occupancy in the dataset frame, carved with the depth maps of its pool in the
        training cameras (``o3drf_nerfstudio.volume_query.segment_volumes``)."""
        from o3drf_nerfstudio.volume_query import segment_volumes

        cameras = self.pipeline.datamanager.train_dataset.cameras
        scores = self.pool_relevancy(pool, list(found))
        carved = segment_volumes(
            pool.to(self.model.device), scores, found, cameras, threshold, config, self.frame.scale
        )
        header = {"protocol": "volumetric", "threshold": threshold, **vars(config)}
        return {
            query: in_dataset_frame(v.occupancy, v.index_to_model(), self.frame, {**header, "query": query})
            for query, v in carved.items()
        }

    def pool_relevancy(self, pool, queries: Sequence[str]):
        """[Q, N] every query's relevancy at the pool's points (``QueryModel.pool_relevancy``); with
        ``keep_pool_features``, a NeRF's from the field's features at the pool, computed once per pool (paper eq. 3
        on the same features: the same numbers)."""
        import torch

        from o3drf_nerfstudio.relevancy import relevancy

        if not (self.keep_pool_features and self.model.pool_is_costly):
            return self.model.pool_relevancy(pool, queries)
        with torch.no_grad():
            if self._pool_features is None or self._pool_features[0] is not pool:
                self._pool_features = None  # the last pool's features go before the next's are made
                self._pool_features = (pool, self.model.language_at_points(pool.points))
            return relevancy(self._pool_features[1], *self.model.texts.encode_now(queries, self.model.device))

    def _pool(self, num_rays: int, seed: int, crop: CropBox | None = None):
        """The query-independent surface points (NeRF) or Gaussian centres (splat) inside the optional ``crop``,
        computed once per process and, for a NeRF, cached on disk next to the run (``o3drf_eval.export.pool_cache``)."""
        key = (num_rays, seed, crop)
        if key not in self._pools:
            cameras = self.pipeline.datamanager.train_dataset.cameras
            if not self.model.pool_is_costly or self.checkpoint_path is None:
                # A splat's pool is its Gaussians, read in milliseconds: nothing to cache.
                box = None if crop is None else crop.oriented_box()
                self._pools[key] = self.model.query_pool(cameras, num_rays=num_rays, seed=seed, crop=box)
            else:
                self._pools[key] = self._cached_pool(cameras, num_rays, seed, crop)
        return self._pools[key]

    def cached_ray_counts(self, seed: int = 0, crop: CropBox | None = None) -> list[int]:
        """The ray counts (ascending) whose NeRF pool needs no ray casting: held by this scene, or cached on disk
        for this run (``o3drf_eval.export.pool_cache``; only with a checkpoint to key it by). Empty for a splat."""
        from o3drf_eval.export.pool_cache import CACHE_FOLDER, cached_ray_counts

        if not self.model.pool_is_costly:
            return []
        held = {rays for rays, held_seed, held_crop in self._pools if (held_seed, held_crop) == (seed, crop)}
        if self.checkpoint_path is None:
            return sorted(held)
        cameras = self.pipeline.datamanager.train_dataset.cameras
        key = self._pool_key(cameras, 0, seed, crop)
        return sorted(held.union(cached_ray_counts(self.config_path.parent / CACHE_FOLDER, key)))

    def _pool_key(self, cameras, num_rays: int, seed: int, crop: CropBox | None) -> dict:
        from o3drf_eval.export.pool_cache import pool_key
        from o3drf_nerfstudio import surface_query

        code = inspect.getsource(surface_query) + inspect.getsource(type(self.model).query_pool)
        return pool_key(
            self.checkpoint_path,
            self.config_path.read_text(encoding="utf-8"),
            _cameras_digest(cameras),
            hashlib.sha256(code.encode("utf-8")).hexdigest(),
            num_rays,
            seed,
            None if crop is None else (crop.center, crop.rotation, crop.scale),
        )

    def _cached_pool(self, cameras, num_rays: int, seed: int, crop: CropBox | None):
        from o3drf_eval.export.pool_cache import CACHE_FOLDER, load_pool, save_pool
        from o3drf_nerfstudio import surface_query

        key = self._pool_key(cameras, num_rays, seed, crop)
        folder = self.config_path.parent / CACHE_FOLDER
        stored = load_pool(folder, key)
        if stored is not None:
            return surface_query.SurfacePoints.from_arrays(stored)
        pool = self.model.query_pool(
            cameras, num_rays=num_rays, seed=seed, crop=None if crop is None else crop.oriented_box()
        )
        save_pool(folder, key, pool.as_arrays())
        return pool

    def _to_original(self, points: np.ndarray) -> np.ndarray:
        return to_original_frame(points, self.frame.transform, self.frame.scale)

    # ------------------------------------------------------------------------------------------------ 2D
    def image_names(self) -> list[str]:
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
        return self.render_view(camera, queries)[1]

    def render_view(self, camera, queries: Sequence[str]) -> tuple[np.ndarray, np.ndarray]:
        """One render of a camera: its [H, W, 3] RGB in [0, 1] and the [Q, H, W] relevancy maps of ``queries``
        (float32)."""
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
        rgb = outputs["rgb"].float().clamp(0.0, 1.0).cpu().numpy()
        return rgb, relevancy_maps(outputs, queries).float().cpu().numpy()

    def render_relevancy_at_image(self, image_name: str, queries: Sequence[str]) -> np.ndarray:
        return self.render_relevancy(self.camera_for_image(image_name), queries)


def _cameras_digest(cameras) -> str:
    """SHA-256 over the cameras' poses and intrinsics (the pool is cast from them)."""
    hasher = hashlib.sha256()
    for name in ("camera_to_worlds", "fx", "fy", "cx", "cy", "width", "height", "camera_type"):
        hasher.update(getattr(cameras, name).detach().cpu().contiguous().numpy().tobytes())
    if cameras.distortion_params is not None:
        hasher.update(cameras.distortion_params.detach().cpu().contiguous().numpy().tobytes())
    return hasher.hexdigest()


def write_segmented(
    segmented: Segmented,
    output_dir: Path,
    protocols: Sequence[MeshProtocol] = ("poisson",),
    instances: list[Instance] | None = None,
) -> dict:
    """Write the query's points and each protocol's files (``o3drf_eval.export.files`` names them), and with
    ``instances`` (``o3drf_eval.export.instances``, meshed by ``mesh_instances``) each instance's points and meshes;
    return what was written.

    A file of the query that this export does not write (no mesh, or a protocol not asked for) is removed, so that
    no earlier file outlives its query's result; the returned ``note`` says why a protocol's mesh is missing and
    ``complete`` whether every asked protocol got one. It checks nothing: ``write_export`` writes a folder safely
    (only files o3drf-export wrote are replaced) and keeps its manifest.
    """
    query = segmented.query
    paths = query_paths(output_dir, query)
    written: dict[str, Any] = {
        "query": query,
        "threshold": segmented.threshold,
        "num_points": int(len(segmented.points)),
        "protocols": list(protocols),
        "points": str(write_points_ply(paths["points"], segmented.points, segmented.colors)),
    }
    contents: dict[str, bytes] = {}
    notes = []
    if "poisson" in protocols:
        if segmented.mesh is not None:
            contents["mesh"] = trimesh.exchange.ply.export_ply(segmented.mesh)
        else:
            notes.append(
                f"only {written['num_points']} points above the threshold {segmented.threshold:g}, "
                f"fewer than the {MIN_MESH_POINTS} a mesh needs; lower --threshold or check the query"
            )
    if "volumetric" in protocols:
        volume = segmented.volume
        if volume is not None:
            contents["volume"] = volume_bytes(volume)
            written["volume_size"] = volume.volume
            written["voxels"] = volume.num_voxels
        if volume is not None and volume.num_voxels and segmented.volume_mesh is not None:
            contents["volume_mesh"] = trimesh.exchange.ply.export_ply(segmented.volume_mesh)
        else:
            notes.append(
                "no voxel is the query's (docs/export.md, the volumetric protocol): lower --threshold or check the "
                "query"
            )
    removed = []
    for key in ("mesh", "volume", "volume_mesh"):
        if key in contents:
            written[key] = str(write_bytes_atomic(paths[key], contents[key]))
        elif paths[key].exists():
            paths[key].unlink()
            removed.append(str(paths[key]))
    kept: set[Path] = set()
    if instances is not None:
        written["instances"] = [_write_instance(instance, output_dir, protocols) for instance in instances]
        kept = {Path(entry[key]) for entry in written["instances"] for key in INSTANCE_FILE_KEYS if entry.get(key)}
    for path in existing_instance_files(output_dir, query):  # an earlier export's instances this one lacks
        if path not in kept:
            path.unlink()
            removed.append(str(path))
    if notes:
        written["note"] = "; ".join(notes)
    if removed:
        written["removed"] = removed
    written["complete"] = not notes
    return written


def _write_instance(instance: Instance, output_dir: Path, protocols: Sequence[MeshProtocol]) -> dict:
    """One instance's points file and its mesh by each protocol (None where it has none), with its numbers."""
    paths = instance_paths(output_dir, instance.query, instance.rank)
    written = {key: value for key, value in instance.as_json().items() if key != "query"}
    written["points"] = str(write_points_ply(paths["points"], instance.points, instance.colors))
    for protocol, key in (("poisson", "mesh"), ("volumetric", "volume_mesh")):
        if protocol in protocols:
            mesh = instance.meshes.get(protocol)
            written[key] = (
                None if mesh is None else str(write_bytes_atomic(paths[key], trimesh.exchange.ply.export_ply(mesh)))
            )
    return written


class WrittenExport(NamedTuple):
    """What ``write_export`` did."""

    results: list[dict]
    """``write_segmented``'s result per query, in order."""
    replaced: list[Path]
    """Files of an earlier export of the run that were replaced or removed."""
    manifest: Path


def default_export_dir(load_config: Path) -> Path:
    """Where a run's exports go by default (the viewer's Export button writes there too): its own folder."""
    return Path(load_config).parent / "exports"


def write_export(
    output_dir: Path,
    load_config: Path,
    segmented: dict[str, Segmented],
    settings: dict[str, Any],
    protocols: Sequence[MeshProtocol] = ("poisson",),
    instances: dict[str, list[Instance]] | None = None,
) -> WrittenExport:
    """Write each query's files into ``output_dir`` and record them in its manifest, replacing only files an
    earlier export of the same run wrote there (``o3drf_eval.export.files``: anything else is an
    ``ExportFolderError`` before a file is written). ``settings`` (num_points, num_rays, seed, cleanup, ...) are
    recorded with the run and with each query; the manifest keeps the earlier export's other queries. Each query
    gets the files of ``protocols`` (``write_segmented``), and its instances' where ``instances`` holds them."""
    folder = read_export_folder(output_dir, load_config)
    replaced = folder.check_queries(list(segmented))
    results = [
        write_segmented(part, output_dir, protocols, None if instances is None else instances[query])
        for query, part in segmented.items()
    ]
    kept = [entry for entry in folder.earlier_entries if entry["query"] not in segmented]
    entries = kept + [{**_relative_names(result), "settings": settings} for result in results]
    manifest = write_manifest(output_dir, {"load_config": str(folder.load_config), **settings}, entries)
    return WrittenExport(results, replaced, manifest)


@dataclass(kw_only=True)
class SegmentationOptions:
    """The flags of a command that segments queries in 3D (``LoadedScene.segment_many``): o3drf-export's and the
    Replica evaluation's."""

    threshold: float | None = None
    """Relevancy threshold in (0, 1); default: the paper's (0.55 for o3drf-nerf, 0.6 for o3drf-splat)."""
    num_points: int = PAPER_NUM_POINTS
    """At most this many segmented points per query (the paper exports 30K)."""
    num_rays: int = DEFAULT_NUM_RAYS
    """NeRF: rays cast over the training cameras for the surface-point pool (one pool per run, cached next to it)."""
    seed: int = 0
    """Seed of the rays and of the subset of points kept."""
    cleanup: bool = True
    """Remove each query's stray points before meshing (statistical outliers, negligible clusters);
    --no-cleanup is the paper's protocol."""
    protocols: tuple[MeshProtocol, ...] = MESH_PROTOCOLS
    """How the segmented points become a volume: poisson, the paper's (a Poisson surface of the points); volumetric,
    the occupancy carved from the training views (docs/export.md). Both by default."""
    volume: VolumeConfig = field(default_factory=VolumeConfig)
    """The volumetric protocol's settings."""

    def check_segmentation(self) -> None:
        """Refuse out-of-range numbers before anything is loaded."""
        check_segmentation_numbers(self.threshold, self.num_points, self.num_rays)
        try:
            check_protocols(self.protocols)
        except ValueError as error:
            raise MissingInputError(f"--protocols: {error}") from error

    @property
    def volume_config(self) -> VolumeConfig | None:
        """The volumetric settings when that protocol is asked for (``LoadedScene.segment_many``'s ``volume``)."""
        return self.volume if "volumetric" in self.protocols else None


@dataclass(kw_only=True)
class _ExportInputs:
    """What o3drf-export must be given (a base of ``ExportArgs`` so that its help lists them first)."""

    load_config: Path
    """config.yml of a trained o3drf-nerf or o3drf-splat run, or its run folder."""
    query: str
    """The text to segment; several separated by ';'."""


@dataclass(kw_only=True)
class ExportArgs(SegmentationOptions, _ExportInputs):
    """Segment a text query in 3D and write its points, its Poisson mesh and its carved volume (original dataset
    frame)."""

    output_dir: Path | None = None
    """Folder for <slug>_<hash>_points.ply / _mesh.ply per query and manifest.json; default <run folder>/exports.
    Only files an earlier o3drf-export of the same run wrote there are ever replaced."""
    obb_center: tuple[float, float, float] | None = None
    """Optional crop box centre, in the model's frame (as ns-export pointcloud --obb-center)."""
    obb_rotation: tuple[float, float, float] | None = None
    """Crop box rotation (roll, pitch, yaw in radians)."""
    obb_scale: tuple[float, float, float] | None = None
    """Crop box side lengths."""
    instances: bool = False
    """Also split each query into its instances (docs/objects.md) and write each one's points and meshes
    (<slug>_<hash>_instance<rank>_points.ply, _mesh.ply, _volume_mesh.ply), listed in manifest.json with its box."""


def main(args: ExportArgs) -> list[dict]:
    """Export every query; returns what was written per query (also in ``<output-dir>/manifest.json``)."""
    from o3drf_nerfstudio.relevancy import parse_queries, repeated_queries

    console = Console(soft_wrap=True)  # paths stay on one line, copy-pasteable
    queries = parse_queries(args.query)
    if not queries:
        raise MissingInputError("--query is empty: give the text of the object to segment, e.g. --query 'chair'")
    for query, count in repeated_queries(queries).items():
        console.print(f"[yellow]'{query}' is given {count} times in --query: it is segmented and written once")
    queries = list(dict.fromkeys(queries))
    args.check_segmentation()
    # A run folder stands for its config.yml; the file itself is checked when the run loads.
    load_config = run_config_path(args.load_config) if Path(args.load_config).is_dir() else Path(args.load_config)
    output_dir = default_export_dir(load_config) if args.output_dir is None else args.output_dir
    check_output_dir(output_dir, "--output-dir")
    read_export_folder(output_dir, load_config).check_queries(queries)  # before the model loads
    crop = CropBox.from_flags(args.obb_center, args.obb_rotation, args.obb_scale)
    scene = LoadedScene.load(load_config)
    segmented = scene.segment_many(
        queries,
        args.threshold,
        args.num_points,
        args.num_rays,
        args.seed,
        cleanup=args.cleanup,
        crop=crop,
        volume=args.volume_config,
    )
    protocols = check_protocols(args.protocols)
    settings = {"num_points": args.num_points, "num_rays": args.num_rays, "seed": args.seed, "cleanup": args.cleanup}
    if "volumetric" in protocols:
        settings["volume"] = vars(args.volume)
    instances = None
    if args.instances:
        instances = {}
        for query, part in track(segmented.items(), "instances", len(segmented), console=Console(stderr=True)):
            instances[query] = split_instances(part)
            mesh_instances(instances[query], part, scene.method, protocols)
    written = write_export(output_dir, load_config, segmented, settings, protocols, instances)
    if written.replaced:
        names = ", ".join(path.name for path in written.replaced)
        console.print(f"[yellow]replaced {len(written.replaced)} files an earlier export of this run wrote: {names}")
    for result in written.results:
        query = result["query"]
        if "note" in result:
            console.print(f"[yellow]'{query}': {result['note']}")
        files = " ".join(result[key] for key in FILE_KEYS if result.get(key))
        volume = f" (volume {result['volume_size']:.4g} cubic dataset units)" if "volume_size" in result else ""
        console.print(f"[green]'{query}'[/green]: {result['num_points']} points{volume} -> {files}")
        for instance in result.get("instances", []):
            names = " ".join(instance[key] for key in INSTANCE_FILE_KEYS if instance.get(key))
            centre = ", ".join(f"{c:.3f}" for c in instance["centroid"])
            console.print(f"  instance {instance['rank']}: {instance['num_points']} points at ({centre}) -> {names}")
    console.print(f"manifest: {written.manifest}")
    return written.results


def _relative_names(result: dict) -> dict:
    """A ``write_segmented`` result with its files as names in the output folder (the folder may move); a file
    key of an asked protocol that got no file is None."""
    entry = {**result}
    if "poisson" in result["protocols"]:
        entry.setdefault("mesh", None)
    if "volumetric" in result["protocols"]:
        entry.setdefault("volume_mesh", None)
    for name in FILE_KEYS:
        if entry.get(name) is not None:
            entry[name] = Path(entry[name]).name
    if "removed" in result:
        entry["removed"] = [Path(path).name for path in result["removed"]]
    if "instances" in result:
        entry["instances"] = [
            {
                key: Path(value).name if key in INSTANCE_FILE_KEYS and value is not None else value
                for key, value in i.items()
            }
            for i in result["instances"]
        ]
    return entry


def entrypoint() -> None:
    args = tyro.cli(ExportArgs)
    try:
        results = main(args)
    except (FileNotFoundError, ValueError, KeyError, InputError) as error:
        if shows_tracebacks():
            raise
        print(f"o3drf-export: {error}", file=sys.stderr)
        sys.exit(EXIT_BAD_INPUT)
    missing = [r["query"] for r in results if not r["complete"]]
    if missing:
        print(
            f"o3drf-export: no mesh for {missing} (see manifest.json); exit status {EXIT_INCOMPLETE}", file=sys.stderr
        )
        sys.exit(EXIT_INCOMPLETE)
