"""``o3drf-eval replica`` / ``replica-all`` / ``replica-gt``: the paper's 3D protocol on Replica.

For each class of a scene, the class name is the text query; the trained model segments the queried volume
(``LoadedScene.segment``: points above the relevancy threshold, Poisson-meshed, returned in the dataset's
original frame, i.e. with ``dataparser_transforms.json`` undone) and the mesh is scored against the class's
ground-truth mesh by volume F1. A scene's score is the mean over its classes; the paper's table 1 number is
the mean over its eight scenes.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Literal, Optional, Protocol, Sequence

import numpy as np
import trimesh
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

from o3drf_eval.datasets.replica import (
    REPLICA_SCENES,
    class_meshes_from_habitat,
    class_meshes_from_vertex_labels,
    find_habitat_files,
    load_transform,
    read_class_name_table,
    write_class_meshes,
)
from o3drf_eval.paper_results import BACKBONE_NAMES, METHOD_NAMES, REPLICA_F1
from o3drf_eval.reports import (
    MissingInputError,
    fail,
    format_number,
    markdown_table,
    require_dir,
    require_file,
    rich_table,
    write_report,
)
from o3drf_eval.thresholds import paper_threshold
from o3drf_eval.volume import DEFAULT_PITCH, DEFAULT_RADIUS, EmptyVolumeWarning, volume_f1

GroundTruthSource = Literal["auto", "habitat", "vertex-labels"]
PAPER_NUM_POINTS = 30000
"""Points the paper exports per query for the NeRF meshes."""


class SegmentingScene(Protocol):
    """What the 3D evaluation needs from a trained model (``o3drf_eval.export.LoadedScene``)."""

    method: str

    def segment(self, query: str, threshold: float | None = None, num_points: int = PAPER_NUM_POINTS): ...


def load_scene(load_config: Path) -> SegmentingScene:
    """The trained model of a nerfstudio ``config.yml`` (nerfstudio is imported only here)."""
    from o3drf_eval.export import LoadedScene

    return LoadedScene.load(load_config)


def class_query(class_name: str) -> str:
    """The text query of a ground-truth class: its normalised name (Replica's ``wall-plug`` -> "wall plug"),
    the same form the label encoder embeds, so that a query and its class's label vector agree."""
    from o3drf_nerfstudio.encoders.labels import normalise_class_name

    return normalise_class_name(class_name)


# ---------------------------------------------------------------------------------------------- ground truth


@dataclass(frozen=True)
class GroundTruthFiles:
    """Where one scene's per-class ground truth comes from."""

    source: Literal["habitat", "vertex-labels"]
    mesh: Path
    labels: Path  # info_semantic.json or the per-vertex class-id file
    class_names: Optional[Path] = None  # the class-id -> name table of the per-vertex source


def resolve_ground_truth(
    root: Path,
    scene: str,
    source: GroundTruthSource = "auto",
    mesh: Optional[Path] = None,
    vertex_labels: Optional[Path] = None,
    class_names: Optional[Path] = None,
) -> GroundTruthFiles:
    """Find the files of ``source`` (``auto``: the habitat files when present, else the per-vertex ones).

    Per-vertex defaults follow the NICE-SLAM + OpenNeRF layout: ``<root>/<scene>_mesh.ply``,
    ``<root>/semantic_labels_<scene>.txt`` and ``<root>/replica_class_id_to_names.txt``.
    """
    root = require_dir(root, "Replica root folder")
    problems = []
    if source in ("auto", "habitat"):
        try:
            habitat_mesh, info = find_habitat_files(root, scene)
            return GroundTruthFiles("habitat", habitat_mesh, info)
        except FileNotFoundError as error:
            problems.append(str(error))
    if source in ("auto", "vertex-labels"):
        files = GroundTruthFiles(
            "vertex-labels",
            mesh if mesh is not None else root / f"{scene}_mesh.ply",
            vertex_labels if vertex_labels is not None else root / f"semantic_labels_{scene}.txt",
            class_names if class_names is not None else root / "replica_class_id_to_names.txt",
        )
        missing = [str(path) for path in (files.mesh, files.labels, files.class_names) if not path.is_file()]
        if not missing:
            return files
        problems.append(f"per-vertex labels: missing {missing}")
    raise MissingInputError(
        f"no ground truth for Replica scene {scene!r}: " + "; ".join(problems)
        + ". Point --replica-root at the folder holding the scene (original release: <scene>/habitat/), or pass "
        "--gt-mesh/--gt-vertex-labels/--gt-class-names"
    )


def load_ground_truth(files: GroundTruthFiles, transform: Optional[np.ndarray] = None) -> dict[str, trimesh.Trimesh]:
    try:
        with Console(stderr=True).status(f"reading ground truth {files.mesh}"):
            if files.source == "habitat":
                meshes = class_meshes_from_habitat(files.mesh, files.labels, transform)
            else:
                meshes = class_meshes_from_vertex_labels(
                    files.mesh, files.labels, read_class_name_table(files.class_names), transform
                )
    except (FileNotFoundError, ValueError) as error:
        # The readers' messages name the file and what is wrong with it.
        raise MissingInputError(f"cannot read the ground truth: {error}") from error
    if not meshes:
        raise MissingInputError(f"{files.mesh} has no labelled faces: nothing to score")
    return meshes


def select_classes(ground_truth: dict[str, trimesh.Trimesh], requested: Optional[Sequence[str]]) -> list[str]:
    if not requested:
        return sorted(ground_truth)
    unknown = [name for name in requested if name not in ground_truth]
    if unknown:
        raise MissingInputError(
            f"classes {unknown} are not in this scene's ground truth; it has: {', '.join(sorted(ground_truth))}"
        )
    return list(dict.fromkeys(requested))


# ---------------------------------------------------------------------------------------------- scoring


@dataclass(frozen=True)
class ClassScore:
    class_name: str
    query: str
    precision: float
    recall: float
    f1: float
    num_pred_inside: int  # grid points inside the predicted mesh
    num_gt_inside: int
    num_segmented_points: int
    note: str = ""


@dataclass(frozen=True)
class SceneScore:
    scene: str
    method: str
    threshold: float
    pitch: float
    radius: float
    num_points: int
    classes: list[ClassScore] = field(default_factory=list)

    def mean(self, metric: Literal["precision", "recall", "f1"]) -> float:
        values = [getattr(score, metric) for score in self.classes]
        return float(np.mean(values)) if values else math.nan

    def as_record(self) -> dict:
        record = asdict(self)
        record["mean"] = {metric: self.mean(metric) for metric in ("precision", "recall", "f1")}
        return record


def _scene_bounds(meshes: Sequence[trimesh.Trimesh]) -> tuple[np.ndarray, np.ndarray]:
    bounds = np.stack([mesh.bounds for mesh in meshes])
    return bounds[:, 0].min(axis=0), bounds[:, 1].max(axis=0)


def _outside_scene(mesh: trimesh.Trimesh, scene_low: np.ndarray, scene_high: np.ndarray) -> bool:
    margin = 0.1 * (scene_high - scene_low)
    low, high = mesh.bounds
    return bool(np.any(high < scene_low - margin) or np.any(low > scene_high + margin))


def score_scene(
    model: SegmentingScene,
    ground_truth: dict[str, trimesh.Trimesh],
    classes: Sequence[str],
    scene: str,
    threshold: float,
    num_points: int = PAPER_NUM_POINTS,
    pitch: float = DEFAULT_PITCH,
    radius: float = DEFAULT_RADIUS,
    mesh_folder: Optional[Path] = None,
) -> SceneScore:
    """Segment each class's query, mesh it (inside ``segment``) and score it against the class's mesh."""
    scene_low, scene_high = _scene_bounds(list(ground_truth.values()))
    scores, predicted = [], {}
    columns = (TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn())
    with Progress(*columns, console=Console(stderr=True)) as progress:
        task = progress.add_task(f"{scene}: segment + volume F1", total=len(classes))
        for class_name in classes:
            query = class_query(class_name)
            progress.update(task, description=f"{scene}: {query}")
            segmented = model.segment(query, threshold=threshold, num_points=num_points)
            mesh = segmented.mesh
            notes = []
            if len(mesh.faces) == 0:
                notes.append("nothing segmented")
            elif _outside_scene(mesh, scene_low, scene_high):
                notes.append("mesh outside the ground-truth scene bounds: not in the dataset frame?")
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", EmptyVolumeWarning)
                result = volume_f1(mesh, ground_truth[class_name], pitch=pitch, radius=radius)
            if len(mesh.faces) and result.num_pred == 0:
                notes.append("mesh encloses no grid point")
            scores.append(
                ClassScore(
                    class_name=class_name,
                    query=query,
                    precision=result.precision,
                    recall=result.recall,
                    f1=result.f1,
                    num_pred_inside=result.num_pred,
                    num_gt_inside=result.num_gt,
                    num_segmented_points=int(len(segmented.points)),
                    note="; ".join(notes),
                )
            )
            predicted[class_name] = mesh
            progress.advance(task)
    if mesh_folder is not None:
        write_class_meshes(predicted, mesh_folder)
    return SceneScore(scene, model.method, threshold, pitch, radius, num_points, scores)


def scene_markdown(score: SceneScore, load_config: Path) -> str:
    headers = ["class", "query", "precision", "recall", "F1", "pred inside", "gt inside", "note"]
    rows = [
        [c.class_name, c.query, format_number(c.precision), format_number(c.recall), format_number(c.f1),
         str(c.num_pred_inside), str(c.num_gt_inside), c.note]
        for c in score.classes
    ]
    rows.append(["**mean**", "", format_number(score.mean("precision")), format_number(score.mean("recall")),
                 f"**{format_number(score.mean('f1'))}**", "", "", ""])
    return (
        f"# Replica {score.scene}: volume F1 ({METHOD_NAMES.get(score.method, score.method)})\n\n"
        f"model `{load_config}`; relevancy threshold {score.threshold:g}; {score.num_points} points per query; "
        f"grid pitch {score.pitch:g} m, match radius {score.radius:g} m\n\n"
        + markdown_table(headers, rows)
    )


# ---------------------------------------------------------------------------------------------- commands


@dataclass(kw_only=True)
class _ReplicaGroundTruthOptions:
    replica_root: Path
    """Folder holding the scenes' ground truth: the original release (<scene>/habitat/mesh_semantic.ply and
    info_semantic.json; office0 or office_0) or the NICE-SLAM meshes with per-vertex labels."""
    gt_source: GroundTruthSource = "auto"
    """habitat: per-face object ids of the original release; vertex-labels: mesh + per-vertex class ids;
    auto: habitat when present."""
    gt_mesh: Optional[Path] = None
    """vertex-labels: the mesh (default <replica-root>/<scene>_mesh.ply)."""
    gt_vertex_labels: Optional[Path] = None
    """vertex-labels: one class id per vertex (default <replica-root>/semantic_labels_<scene>.txt)."""
    gt_class_names: Optional[Path] = None
    """vertex-labels: '<id> <name>' lines (default <replica-root>/replica_class_id_to_names.txt)."""
    gt_transform: Optional[Path] = None
    """4x4 matrix (text) taking the ground-truth mesh into the frame of the training poses (traj.txt).
    None: the identity (the release's meshes and the NICE-SLAM trajectories share the Replica frame)."""

    def ground_truth(self, scene: str) -> dict[str, trimesh.Trimesh]:
        files = resolve_ground_truth(
            self.replica_root, scene, self.gt_source, self.gt_mesh, self.gt_vertex_labels, self.gt_class_names
        )
        transform = None
        if self.gt_transform is not None:
            transform = load_transform(require_file(self.gt_transform, "ground-truth transform"))
        return load_ground_truth(files, transform)


@dataclass(kw_only=True)
class _ReplicaScoringOptions(_ReplicaGroundTruthOptions):
    classes: Optional[tuple[str, ...]] = None
    """Classes to score (ground-truth class names); default: every labelled class of the scene."""
    threshold: Optional[float] = None
    """Relevancy threshold; default: the paper's (0.55 for o3drf-nerf, 0.6 for o3drf-splat)."""
    num_points: int = PAPER_NUM_POINTS
    """Points segmented per query (the paper exports 30K)."""
    pitch: float = DEFAULT_PITCH
    """Volume-F1 grid spacing in metres."""
    radius: float = DEFAULT_RADIUS
    """Volume-F1 match radius in metres."""
    save_meshes: bool = True
    """Also write the predicted per-class meshes (PLY) next to the report."""

    def check_numbers(self) -> None:
        if not (math.isfinite(self.pitch) and self.pitch > 0):
            raise MissingInputError(f"--pitch must be a positive number, got {self.pitch}")
        if not (math.isfinite(self.radius) and self.radius >= 0):
            raise MissingInputError(f"--radius must be >= 0, got {self.radius}")
        if self.num_points < 1:
            raise MissingInputError(f"--num-points must be >= 1, got {self.num_points}")

    def evaluate(
        self, load_config: Path, scene: str, ground_truth: dict, out: Path, run_name: Optional[str] = None
    ) -> tuple[SceneScore, Path]:
        """Score one trained run on one scene; writes ``<out>/replica_<scene>_<run>.md/.json`` (run: the
        method folder, or the model's method) and returns the score and the markdown path."""
        classes = select_classes(ground_truth, self.classes)
        model = load_scene(require_file(load_config, "nerfstudio config (--load-config)"))
        threshold = self.threshold if self.threshold is not None else paper_threshold(model.method, "replica")
        stem = f"replica_{scene}_{run_name or model.method}"
        meshes = out / f"{stem}_meshes" if self.save_meshes else None
        score = score_scene(model, ground_truth, classes, scene, threshold, self.num_points, self.pitch,
                            self.radius, meshes)
        record = {"load_config": str(load_config), **score.as_record()}
        markdown_path, _ = write_report(out, stem, scene_markdown(score, load_config), record)
        return score, markdown_path


@dataclass(kw_only=True)
class ReplicaCommand(_ReplicaScoringOptions):
    """Volume F1 per class of one Replica scene for a trained o3drf-nerf / o3drf-splat model."""

    load_config: Path
    """config.yml of the trained run."""
    scene: str = "office0"
    """Scene name (office0 ... room2)."""
    out: Optional[Path] = None
    """Report folder (default: <run folder>/eval)."""

    def main(self) -> int:
        out = self.out if self.out is not None else self.load_config.parent / "eval"
        try:
            self.check_numbers()
            require_file(self.load_config, "nerfstudio config (--load-config)")
            score, report = self.evaluate(self.load_config, self.scene, self.ground_truth(self.scene), out)
        except MissingInputError as error:
            return fail(str(error))
        headers = ["class", "precision", "recall", "F1", "note"]
        rows = [[c.class_name, format_number(c.precision), format_number(c.recall), format_number(c.f1), c.note]
                for c in score.classes]
        rows.append(["mean", format_number(score.mean("precision")), format_number(score.mean("recall")),
                     format_number(score.mean("f1")), ""])
        console = Console()
        title = f"Replica {self.scene} ({score.method}, threshold {score.threshold:g})"
        console.print(rich_table(title, headers, rows))
        console.print(f"report: {report}")
        return 0


def find_run_configs(configs_dir: Path, scene: str) -> dict[str, Path]:
    """``{method folder: newest config.yml}`` under ``<configs_dir>/<scene>/`` (nerfstudio's
    ``<experiment>/<method>/<timestamp>/config.yml`` layout, the experiment named after the scene)."""
    found: dict[str, Path] = {}
    for config in sorted((Path(configs_dir) / scene).glob("**/config.yml")):
        method_folder = config.parent.parent.name
        if method_folder not in found or config.parent.name > found[method_folder].parent.name:
            found[method_folder] = config
    return found


@dataclass(kw_only=True)
class ReplicaAllCommand(_ReplicaScoringOptions):
    """The paper's eight Replica scenes: volume F1 per scene and their mean (table 1 layout), for every trained
    method found under <configs-dir>/<scene>/<method>/<timestamp>/config.yml."""

    configs_dir: Path
    """Folder of nerfstudio runs, one experiment folder per scene (ns-train ... --experiment-name office0)."""
    scenes: tuple[str, ...] = REPLICA_SCENES
    """Scenes to evaluate (default: the paper's eight)."""
    out: Optional[Path] = None
    """Report folder (default: <configs-dir>/eval_replica)."""

    def main(self) -> int:
        out = self.out if self.out is not None else self.configs_dir / "eval_replica"
        try:
            self.check_numbers()
            require_dir(self.configs_dir, "runs folder (--configs-dir)")
            runs = {scene: find_run_configs(self.configs_dir, scene) for scene in self.scenes}
            missing = [scene for scene, found in runs.items() if not found]
            if missing:
                raise MissingInputError(
                    f"no trained run (config.yml) for scenes {missing} under {self.configs_dir}/<scene>/; train them "
                    "(ns-train o3drf-nerf --experiment-name <scene> replica-data --data <Replica>/<scene>) or pass "
                    "--scenes with the ones you have"
                )
            results: dict[str, dict[str, SceneScore]] = {}
            for scene in self.scenes:
                ground_truth = self.ground_truth(scene)
                for method_folder, config in sorted(runs[scene].items()):
                    score, _ = self.evaluate(config, scene, ground_truth, out / scene, run_name=method_folder)
                    results.setdefault(method_folder, {})[scene] = score
            incomplete = {run: sorted(set(self.scenes) - set(per)) for run, per in results.items()
                          if len(per) != len(self.scenes)}
            if incomplete:
                raise MissingInputError(
                    f"runs missing for some scenes: {incomplete}; every method needs a run per scene for the "
                    "table (or pass --scenes)"
                )
        except MissingInputError as error:
            return fail(str(error))
        markdown, record = summary_tables(results, self.scenes)
        write_report(out, "replica_all", markdown, record)
        Console().print(markdown)
        return 0


def summary_tables(results: dict[str, dict[str, SceneScore]], scenes: Sequence[str]) -> tuple[str, dict]:
    """Table 1 (backbone, method, mean F1 over the scenes) and the per-scene table, with the paper's rows.

    ``results`` maps a run name (the method folder, e.g. ``o3drf-nerf``) to its scores per scene.
    """
    table1, per_scene, record = [], [], {"scenes": list(scenes), "runs": {}}
    paper_rows_done = set()
    for run in sorted(results):
        method = results[run][scenes[0]].method
        per = [results[run][scene].mean("f1") for scene in scenes]
        mean = float(np.mean(per))
        table1.append([BACKBONE_NAMES.get(method, method), run, format_number(mean)])
        per_scene.append([run, *map(format_number, per), format_number(mean)])
        record["runs"][run] = {"method": method, "per_scene_f1": dict(zip(scenes, per)), "mean_f1": mean}
        if method in REPLICA_F1 and method not in paper_rows_done and all(s in REPLICA_F1[method] for s in scenes):
            paper_rows_done.add(method)
            paper = [REPLICA_F1[method][scene] for scene in scenes]
            paper_name = f"{METHOD_NAMES[method]} (paper)"
            table1.append([BACKBONE_NAMES[method], paper_name, format_number(float(np.mean(paper)))])
            per_scene.append([paper_name, *map(format_number, paper), format_number(float(np.mean(paper)))])
    markdown = (
        "# Replica: 3D segmentation, volume F1\n\n"
        + markdown_table(["Backbone", "Method", "Replica F1"], table1)
        + "\n\n## Per scene\n\n"
        + markdown_table(["Method", *scenes, "mean"], per_scene)
    )
    return markdown, record


@dataclass(kw_only=True)
class ReplicaGroundTruthCommand(_ReplicaGroundTruthOptions):
    """Write one Replica scene's per-class ground-truth meshes (PLY + classes.json), e.g. to view them or to
    score a mesh with ``o3drf-eval f1``."""

    scene: str = "office0"
    out: Path = Path("replica_gt")
    """Output folder (the meshes go to <out>/<scene>/)."""

    def main(self) -> int:
        try:
            meshes = self.ground_truth(self.scene)
        except MissingInputError as error:
            return fail(str(error))
        index = write_class_meshes(meshes, self.out / self.scene)
        Console().print(f"{len(meshes)} class meshes of {self.scene} written; index {index}")
        return 0
