"""``o3drf-demo``: the whole product on an embedded synthetic scene, offline, end to end.

Two halves, one code path. The first (``segment``) generates (or reuses) the scene, trains o3drf-nerf with the
label backends (and o3drf-splat from it), queries every evaluated class in 3D, renders each method's pictures
(``o3drf_eval.demo.pictures``) and saves its segmented points (``o3drf_eval.export.segments``) with
``segments.json``. The second (``score``) meshes those points, scores each class against its ground truth by volume
F1 and its instances against the true instances (``instance_eval``), paints the meshes over the pictured view, and
writes ``report.json`` / ``report.md``. ``--segment-only`` stops after the first half (it needs no open3d or
libigl), ``--score-only <folder>`` runs the second on such a folder. ``--scene room``
trains through ``replica-data`` and scores as ``o3drf-eval replica`` does (``o3drf_eval.demo.room``), with the room's
geometry in the report.
"""

from __future__ import annotations

import json
import multiprocessing
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import tyro
from rich.console import Console

from o3drf_eval.atomic import write_text_atomic
from o3drf_eval.demo.report import METHODS, print_table, section, write_report
from o3drf_eval.demo.tabletop import SceneBoxCrop, crops_to_scene_box, scene_box_crop, score_classes
from o3drf_eval.export.segments import (
    MethodSegments,
    StoredSegments,
    load_segments,
    pool_sample,
    save_segments,
    segments_file,
)
from o3drf_eval.export.volumes import MESH_PROTOCOLS, PROTOCOL_NAMES, MeshProtocol, check_protocols
from o3drf_eval.inputs import MissingInputError
from o3drf_eval.metrics.instance_eval import score_segmented_instances, true_instances
from o3drf_eval.metrics.volume_mode import ShellMode
from o3drf_nerfstudio.paper_constants import PAPER_NERF_THRESHOLD, PAPER_NUM_POINTS, PAPER_SPLAT_THRESHOLD
from o3drf_nerfstudio.volume_query import VolumeConfig

CONSOLE = Console()
STAGE_FILE = "segments.json"
"""What the segment half did (settings, files, timings); the score half reads it."""
VOLUME_PITCH = 0.01
VOLUME_RADIUS = 0.02
"""``o3drf_eval.metrics.volume``'s defaults (a test keeps them equal): that module imports libigl, which the segment
half must not."""
ROOM_DEPTH_LOSS_MULT = 0.01
"""The room's default depth-loss weight (RGB-D input)."""


@dataclass
class DemoArgs:
    """Run o3drf end to end on a synthetic scene and score it in 3D."""

    out: Path = Path("demo_out")
    """Where the scene, the run, the segments, the meshes and the report go."""
    scene: Literal["tabletop", "room"] = "tabletop"
    """tabletop: objects on a floor seen from around; room: an indoor room scanned from inside, trained with
    replica-data and scored as o3drf-eval replica scores Replica."""
    scene_dir: Path | None = None
    """A scene folder o3drf-synth wrote (of --scene's layout), used as it is instead of generating one under
    --out (e.g. a GPU-sized room generated on a machine with embree); --num-views/--width/--height then do
    not apply."""
    outputs_dir: Path | None = None
    """Where nerfstudio's runs (checkpoints) go; default <out>/outputs."""
    segment_only: bool = False
    """Stop after the 3D query: --out then holds segments.json, segments_<method>.npz and the relevancy maps,
    for --score-only on another machine (this half needs no open3d or libigl)."""
    score_only: Path | None = None
    """Score the segments a --segment-only run left in this folder (its scene and settings; --scene-dir
    points at the scene folder where it is not where that run had it); the report goes to --out."""
    seed: int = 0
    """Scene seed (and training seed)."""
    device: Literal["auto", "cpu", "cuda"] = "auto"
    """auto: CUDA when available. On the CPU the small config (o3drf-nerf-small) is used."""
    steps: int | None = None
    """Training iterations; default on the CPU (small config) 1200 for the tabletop (sized for the 15-minute
    CPU demo: BENCHMARKS.md) and 2000 for the room, on a GPU 5000."""
    num_views: int | None = None
    """Views of the scene; default 64 (tabletop), 120 (room)."""
    width: int | None = None
    """Image width; default 160 (tabletop), 320 (room)."""
    height: int | None = None
    """Image height; default 120 (tabletop), 180 (room)."""
    embedding_dim: int = 64
    """Width of the label encoder's embeddings (CLIP's is 512; the CPU demo needs less)."""
    depth_loss_mult: float | None = None
    """Weight of the depth loss on the scene's depth maps (--pipeline.model.depth-loss-mult: RGB-D input); 0 is
    the paper's RGB-only training. Default: 0.01 for the room (RGB alone left its surfaces metres off in the CPU
    config; docs/decisions.md, "The room trains with depth"), 0 for the tabletop."""
    background_label: str | None = "sky"
    """Label the background (what no object covers: the tabletop's sky; the room's views have none) as one more class
    with this name, as SAM + CLIP would (--pipeline.backends.label-segmenter.background-label). It keeps the objects'
    labels off the opaque sky the NeRF builds (BENCHMARKS.md, "The background label"). None: no target there."""
    language_loss: Literal["pointwise", "rendered"] = "pointwise"
    """pointwise: the paper's loss on 3D samples; rendered: LERF's loss on rendered features."""
    threshold: float = PAPER_NERF_THRESHOLD
    """3D relevancy threshold (the paper's for the NeRF on Replica)."""
    num_points: int = PAPER_NUM_POINTS
    """At most this many segmented points per class (the paper exports 30K)."""
    num_rays: int | None = None
    """Rays for the surface-point pool; default 2^17 on the CPU, 2^20 on a GPU."""
    scene_box_crop: SceneBoxCrop = "auto"
    """Bound both methods' 3D query by the dataparser's scene box. auto: on for the tabletop (captured from
    outside: all there is to segment lies inside the box, the NeRF's sky geometry beyond it), off for the room
    (captured from inside: its walls lie beyond the cameras)."""
    pitch: float = VOLUME_PITCH
    """Volume-F1 grid spacing in metres."""
    radius: float = VOLUME_RADIUS
    """Volume-F1 match radius in metres."""
    shell: ShellMode = "auto"
    """Which volume F1 counts: auto, the winding-number inside where the ground truth is closed (every tabletop
    object: the paper's protocol) and that plus the surface shell where it encloses nothing (the room's walls,
    floor, ceiling); always / never: the shell for every class / for none."""
    load_config: Path | None = None
    """Skip training and score this trained o3drf-nerf run instead."""
    splat: bool = True
    """Also transfer the NeRF to o3drf-splat and score it (a "splat" section in the report)."""
    splat_steps: int | None = None
    """o3drf-splat iterations; default 100 on the CPU (the reference rasterizer is slow; the 3D query depends
    mostly on the frozen centres and baked features, only the opacity filter on these iterations), 5000 on a GPU."""
    num_gaussians: int | None = None
    """Gaussians initialised from the NeRF; default 20K on the CPU, 300K on a GPU."""
    splat_threshold: float = PAPER_SPLAT_THRESHOLD
    """3D relevancy threshold for the splat (the paper's for 3DGS on Replica)."""
    protocols: tuple[MeshProtocol, ...] = MESH_PROTOCOLS
    """How the segmented points become the scored volume: poisson (the paper's protocol, reported first) and/or
    volumetric (the occupancy carved from the training views)."""
    volume: VolumeConfig = field(default_factory=VolumeConfig)
    """The volumetric protocol's settings."""
    picture_width: int = 320
    """The pictures (pictures/, linked from report.md) are rendered at least this wide: the views' width times the
    smallest integer that reaches it."""
    eval_2d: bool = False
    """Also score the paper's 2D protocol on the same run: each method's relevancy at the views held out of
    training against their masks, mIoU at the paper's LERF and 3D-OVS thresholds and mAP, beside the 3D F1
    (demo_eval2d; relevancy2d_<method>.npz go with the segments)."""


class Timer:
    def __init__(self, seconds: dict[str, float] | None = None) -> None:
        self.seconds: dict[str, float] = dict(seconds or {})

    @contextmanager
    def __call__(self, name: str) -> Iterator[None]:
        start = time.perf_counter()
        CONSOLE.rule(f"[bold]{name}")
        try:
            yield
        finally:
            self.seconds[name] = round(time.perf_counter() - start, 2)


def _device(choice: str) -> str:
    import torch

    if choice == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    if choice == "cuda" and not torch.cuda.is_available():
        raise ValueError("--device cuda but no CUDA device is visible; use --device cpu")
    return choice


def evaluated_classes(scene_dir: Path) -> dict[str, Path]:
    """Each evaluated class's ground-truth mesh in the scene's nerfstudio files (one per class name)."""
    labels = json.loads((scene_dir / "labels.json").read_text())
    return {c["name"]: scene_dir / c["mesh"] for c in labels["classes"] if c.get("evaluate", True)}


def class_queries(scene_dir: Path) -> list[str]:
    """The text query of every evaluated class: its normalised name, as ``o3drf-eval replica`` asks it."""
    from o3drf_nerfstudio.encoders.labels import normalise_class_name

    return list(dict.fromkeys(normalise_class_name(name) for name in evaluated_classes(scene_dir)))


# -------------------------------------------------------------------------------------- the segment half


def _scene_folder(args: DemoArgs, out: Path) -> Path:
    if args.scene_dir is None:
        from o3drf_eval.synthetic.dataset import generate_scene

        # The demo's own scene folder: overwriting replaces only the generator's files, and is refused in a
        # folder it did not write.
        return generate_scene(
            out / ("room" if args.scene == "room" else "scene"),
            seed=args.seed,
            num_views=args.num_views,
            width=args.width,
            height=args.height,
            overwrite=True,
            layout=args.scene,
        )
    scene_dir = Path(args.scene_dir).resolve()
    needed = ["labels.json"] + (["traj.txt", "results"] if args.scene == "room" else ["transforms.json"])
    missing = [name for name in needed if not (scene_dir / name).exists()]
    if missing:
        raise FileNotFoundError(
            f"--scene-dir {scene_dir} lacks {missing}: pass a folder that o3drf-synth --layout {args.scene} wrote"
        )
    return scene_dir


def write_pictures(scene, scene_dir: Path, threshold: float, out: Path, min_width: int) -> dict:
    """The method's pictures (``o3drf_eval.demo.pictures``) of every evaluated class, asked as ``o3drf-eval`` asks
    (its normalised name; ``replica_eval.class_query`` imports the scorer's libigl, which this half must not)."""
    from o3drf_eval.demo.pictures import write_method_pictures
    from o3drf_nerfstudio.encoders.labels import normalise_class_name

    names = list(evaluated_classes(scene_dir))
    queries = [normalise_class_name(n) for n in names]
    return write_method_pictures(scene, scene_dir, names, queries, threshold, out, min_width=min_width)


def segment_method(scene, queries: list[str], args: DemoArgs, num_rays: int, threshold: float) -> MethodSegments:
    """The 3D query of every class in one batched call (cleaned up, not meshed, inside the scene box where
    ``--scene-box-crop`` says so), and a sample of the pool."""
    crop = scene_box_crop(scene.model) if crops_to_scene_box(args.scene_box_crop, args.scene) else None
    parts = scene.segment_many(
        queries,
        threshold=threshold,
        num_points=args.num_points,
        num_rays=num_rays,
        seed=args.seed,
        mesh=False,
        crop=crop,
        volume=args.volume if "volumetric" in args.protocols else None,
    )
    pool = scene._to_original(scene._pool(num_rays, args.seed, crop).points.numpy())
    return MethodSegments(scene.method, threshold, parts, pool_sample(pool, args.seed))


LATENCY_QUERY = "chair"
"""The query whose ``find`` answer time the report gives (the tabletop, without chairs, times its first class)."""


def find_latency(scene, queries: list[str], args: DemoArgs, num_rays: int, threshold: float) -> dict:
    """``scene.find``'s answer time on the loaded run (``objects.time_find``), with the segmentation's settings
    and without the volumetric protocol: what ``o3drf_eval.objects.object_scene`` and ``o3drf-serve`` take per query."""
    from o3drf_eval.export.loaded_scene import DEFAULT_NUM_RAYS
    from o3drf_eval.objects.object_scene import FindSettings, ObjectScene, time_find

    crop = scene_box_crop(scene.model) if crops_to_scene_box(args.scene_box_crop, args.scene) else None
    settings = FindSettings(
        num_points=args.num_points, num_rays=num_rays or DEFAULT_NUM_RAYS, seed=args.seed, crop=crop
    )  # a splat casts no rays
    objects = ObjectScene(scene, settings)
    try:
        return time_find(objects, LATENCY_QUERY if LATENCY_QUERY in queries else queries[0], threshold)
    finally:
        objects.forget_pool_features()
        scene.keep_pool_features = False


def segment(args: DemoArgs, out: Path, device: str) -> dict:
    """Scene, training, the 3D query of both methods and the relevancy maps; writes ``segments.json``."""
    from o3drf_eval.export.loaded_scene import LoadedScene

    small = device == "cpu"
    room = args.scene == "room"
    steps = args.steps if args.steps is not None else ((2000 if room else 1200) if small else 5000)
    num_rays = args.num_rays if args.num_rays is not None else (1 << 17 if small else 1 << 20)
    depth_loss_mult = args.depth_loss_mult
    if depth_loss_mult is None:
        depth_loss_mult = ROOM_DEPTH_LOSS_MULT if room else 0.0
    timer = Timer()
    with timer("scene"):
        scene_dir = _scene_folder(args, out)
    queries = class_queries(scene_dir)
    config_path = args.load_config
    outputs = Path(args.outputs_dir).resolve() if args.outputs_dir is not None else out / "outputs"
    if config_path is None:
        from o3drf_nerfstudio.training import synthetic_config, train

        config = synthetic_config(
            scene_dir,
            outputs,
            steps=steps,
            device=device,
            small=small,
            embedding_dim=args.embedding_dim,
            language_loss=args.language_loss,
            seed=args.seed,
            data_format="replica" if room else "nerfstudio",
            depth_loss_mult=depth_loss_mult,
            background_label=args.background_label,
        )
        with timer("train"):
            config_path = train(config)
    with timer("load"):
        scene = LoadedScene.load(config_path)
    with timer("query"):
        save_segments(segments_file(out, "nerf"), segment_method(scene, queries, args, num_rays, args.threshold))
    with timer("find_latency"):
        find_ms = find_latency(scene, queries, args, num_rays, args.threshold)
    with timer("pictures"):
        pictures = write_pictures(scene, scene_dir, args.threshold, out, args.picture_width)
    methods = {
        "nerf": {
            "threshold": args.threshold,
            "language_loss": args.language_loss,
            "depth_loss_mult": depth_loss_mult,
            "find_ms": find_ms,
            "pictures": pictures,
        }
    }
    if args.splat:
        methods["splat"] = segment_splat(
            Path(config_path), scene_dir, queries, args, out, outputs, device, small, timer
        )
    stage = {
        "scene": args.scene,
        "seed": args.seed,
        "device": device,
        "steps": steps,
        "num_rays": num_rays,
        "scene_box_crop": crops_to_scene_box(args.scene_box_crop, args.scene),
        "config": str(config_path),
        "scene_dir": str(scene_dir),
        "methods": methods,
        "timings": timer.seconds,
    }
    if args.eval_2d:
        from o3drf_eval.demo.eval2d import render_for_stage

        stage["eval_2d"] = render_for_stage(stage, queries, out, timer)
    write_text_atomic(out / STAGE_FILE, json.dumps(stage, indent=2))
    return stage


def segment_splat(
    nerf_config: Path,
    scene_dir: Path,
    queries: list[str],
    args: DemoArgs,
    out: Path,
    outputs: Path,
    device: str,
    small: bool,
    timer: Timer,
) -> dict:
    """o3drf-splat from the trained NeRF, queried the same way."""
    from o3drf_eval.export.loaded_scene import LoadedScene
    from o3drf_nerfstudio.training import train
    from o3drf_splat.training import splat_config_from_nerf

    steps = args.splat_steps if args.splat_steps is not None else (100 if small else 5000)
    num_gaussians = args.num_gaussians if args.num_gaussians is not None else (20_000 if small else 300_000)
    config = splat_config_from_nerf(
        nerf_config,
        outputs,
        steps,
        num_gaussians,
        init_max_rays=max(8 * num_gaussians, 1 << 16),
        device=device,
        seed=args.seed,
    )
    with timer("splat_train"):
        splat_config = train(config)
    with timer("splat_query"):
        splat = LoadedScene.load(splat_config)
        save_segments(segments_file(out, "splat"), segment_method(splat, queries, args, 0, args.splat_threshold))
    with timer("splat_find_latency"):
        find_ms = find_latency(splat, queries, args, 0, args.splat_threshold)
    with timer("splat_pictures"):
        pictures = write_pictures(splat, scene_dir, args.splat_threshold, out, args.picture_width)
    return {
        "threshold": args.splat_threshold,
        "steps": steps,
        "num_gaussians": num_gaussians,
        "config": str(splat_config),
        "find_ms": find_ms,
        "pictures": pictures,
    }


# ---------------------------------------------------------------------------------------- the score half


def score(stage: dict, segments_dir: Path, scene_dir: Path, args: DemoArgs, out: Path) -> dict:
    """Mesh and score every method's saved segments; writes ``report.json`` / ``report.md`` under ``out``."""
    timer = Timer(stage["timings"])
    report = {key: stage[key] for key in ("scene", "seed", "device", "steps", "config")}
    report.update(pitch=args.pitch, radius=args.radius, shell=args.shell)
    protocols = check_protocols(args.protocols)
    report["protocols"] = list(protocols)
    truth = true_instances(scene_dir, stage["scene"])
    for method, settings in stage["methods"].items():
        stored = StoredSegments(load_segments(segments_file(segments_dir, method)))
        stored_protocols = [p for p in protocols if p == "poisson" or stored.has_volumes]
        mesh_dirs = {p: out / mesh_folder(method, p) for p in stored_protocols}
        with timer("mesh_score" if method == "nerf" else f"{method}_mesh_score"):
            if stage["scene"] == "room":
                from o3drf_eval.demo.room import score_room

                scored = score_room(
                    stored,
                    scene_dir,
                    settings["threshold"],
                    args.pitch,
                    args.radius,
                    stage["seed"],
                    mesh_dirs,
                    args.shell,
                    stored_protocols,
                )
            else:
                segmented = stored.segment_many(class_queries(scene_dir))
                classes = evaluated_classes(scene_dir)
                scored = {
                    "protocols": {
                        p: {
                            "per_class": score_classes(
                                segmented, classes, mesh_dirs[p], args.pitch, args.radius, args.shell, p
                            )
                        }
                        for p in stored_protocols
                    }
                }
            scored["instances"] = score_segmented_instances(stored.segments.parts, truth)
        settings = dict(settings)
        record = settings.pop("pictures", None)
        if record is not None:
            with timer("mesh_pictures" if method == "nerf" else f"{method}_mesh_pictures"):
                scored["pictures"] = report_pictures(method, record, segments_dir, mesh_dirs, out)
        report[method] = section(scored, **settings)
    if stage.get("eval_2d"):
        from o3drf_eval.demo.eval2d import add_to_report

        add_to_report(report, stage, segments_dir, scene_dir, CONSOLE)
    report["timings"] = timer.seconds
    write_report(report, out)
    for method in (m for m in METHODS if m in report):
        for protocol, part in report[method]["protocols"].items():
            print_table(part, f"{method}, {PROTOCOL_NAMES[protocol]}", CONSOLE)
    CONSOLE.print(f"[bold green]report: {out / 'report.json'}, {out / 'report.md'}")
    return report


def report_pictures(method: str, record: dict, segments_dir: Path, mesh_dirs: dict, out: Path) -> dict:
    """The segment half's pictures of a method, linked from ``out``, and per protocol its meshes over the scene."""
    from o3drf_eval.demo.pictures import relative, write_mesh_picture

    meshes = {}
    for protocol, folder in mesh_dirs.items():
        found = scored_meshes(folder, list(record["colours"]))
        title = f"o3drf-{method}: the {protocol} meshes over the scene"
        written = write_mesh_picture(record, segments_dir, found, out, f"{method}_meshes_{protocol}.png", title)
        meshes[protocol] = written
    return {
        "view": record["view"],
        "per_class": {
            name: {**entry, "file": relative(segments_dir / entry["file"], out)}
            for name, entry in record["per_class"].items()
        },
        "composite": relative(segments_dir / record["composite"], out),
        "meshes": meshes,
        "not_shown": [name for name in record["colours"] if name not in record["per_class"]],
    }


def scored_meshes(folder: Path, names: list[str]) -> dict[str, object]:
    """The meshes the score half wrote into ``folder``, per class name (None where a class has none): the Replica
    commands' folder (``classes.json``, the room) or ``o3drf-export``'s files (the tabletop)."""
    import trimesh

    from o3drf_eval.datasets.replica import CLASS_INDEX_FILE, read_class_meshes
    from o3drf_eval.export.files import mesh_path
    from o3drf_eval.protocols.replica_eval import class_query

    if (Path(folder) / CLASS_INDEX_FILE).is_file():
        meshes = read_class_meshes(folder)
        return {name: meshes.get(name) for name in names}
    paths = {name: mesh_path(folder, class_query(name)) for name in names}
    return {name: trimesh.load(path, force="mesh") if path.is_file() else None for name, path in paths.items()}


def mesh_folder(method: str, protocol: MeshProtocol) -> str:
    """The report's mesh folder of a method and protocol: ``meshes``, ``meshes_splat``, ``meshes_volumetric``, ..."""
    return "meshes" + ("" if method == "nerf" else f"_{method}") + ("" if protocol == "poisson" else f"_{protocol}")


def read_stage(folder: Path) -> dict:
    path = Path(folder) / STAGE_FILE
    if not path.is_file():
        raise FileNotFoundError(
            f"--score-only {folder}: no {STAGE_FILE} in it; pass the --out folder of an o3drf-demo --segment-only run"
        )
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as error:
        raise ValueError(f"{path} is not valid JSON ({error}): run the --segment-only stage again") from error


def run(args: DemoArgs) -> dict:
    """Both halves (or the one ``--segment-only`` / ``--score-only`` asks for); returns the report (the
    segment half's record with ``--segment-only``)."""
    if args.segment_only and args.score_only is not None:
        raise ValueError("--segment-only and --score-only exclude each other: give one")
    # Absolute: the saved configs then work from any working directory (o3drf-export --load-config ...).
    out = Path(args.out).resolve()
    out.mkdir(parents=True, exist_ok=True)
    if args.score_only is not None:
        segments_dir = Path(args.score_only).resolve()
        stage = read_stage(segments_dir)
        scene_dir = Path(args.scene_dir).resolve() if args.scene_dir is not None else Path(stage["scene_dir"])
        if not (scene_dir / "labels.json").is_file():
            raise FileNotFoundError(
                f"the scene folder {scene_dir} (with labels.json) is not here: pass it with --scene-dir"
            )
        return score(stage, segments_dir, scene_dir, args, out)
    stage = segment(args, out, _device(args.device))
    if args.segment_only:
        CONSOLE.print(f"[bold green]segments: {out / STAGE_FILE}; score them with o3drf-demo --score-only {out}")
        return stage
    return score_in_own_process(stage, out, Path(stage["scene_dir"]), args, out)


EXPECTED_ERRORS = (FileNotFoundError, ValueError, MissingInputError)
"""What the command reports as a message instead of a traceback."""


class ScoringStopped(RuntimeError):
    """The score half's process ended without a report."""


def _score_child(stage: dict, segments_dir: Path, scene_dir: Path, args: DemoArgs, out: Path) -> None:
    import faulthandler

    faulthandler.enable()  # a crash in native meshing code prints where it happened
    try:
        score(stage, segments_dir, scene_dir, args, out)
    except EXPECTED_ERRORS as error:
        print(f"o3drf-demo: {error}", file=sys.stderr)
        sys.exit(2)


def score_in_own_process(stage: dict, segments_dir: Path, scene_dir: Path, args: DemoArgs, out: Path) -> dict:
    """``score`` in a fresh (spawned) process, which has trained nothing: one demo run died of a segmentation
    fault inside the meshing, in the process that had trained (BENCHMARKS.md; open3d and libigl bring OpenMP
    runtimes of their own). The saved segments are complete by then, so a crash there loses nothing, prints where
    it happened, and the message says how to finish."""
    report_file = out / "report.json"
    report_file.unlink(missing_ok=True)
    child = multiprocessing.get_context("spawn").Process(
        target=_score_child, args=(stage, segments_dir, scene_dir, args, out), name="o3drf-demo score"
    )
    child.start()
    child.join()
    if child.exitcode != 0 or not report_file.is_file():
        raise ScoringStopped(
            f"the scoring half stopped (exit code {child.exitcode}) before writing {report_file}; the segments are "
            f"saved: finish with o3drf-demo --score-only {segments_dir} --out {out}"
        )
    return json.loads(report_file.read_text())


def entrypoint() -> None:
    args = tyro.cli(DemoArgs)
    try:
        run(args)
    except (*EXPECTED_ERRORS, ScoringStopped) as error:
        print(f"o3drf-demo: {error}", file=sys.stderr)
        sys.exit(2)


if __name__ == "__main__":
    entrypoint()
