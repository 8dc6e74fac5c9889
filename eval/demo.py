"""``o3drf-demo``: the whole product on an embedded synthetic scene, offline, end to end.

Generates (or reuses) the synthetic scene, trains o3drf-nerf with the label backends, queries every evaluated
class in 3D, meshes and scores each against its ground-truth mesh by volume F1, and writes ``report.json``,
``report.md`` and relevancy maps of one view for three classes under ``--out``. ``--scene room`` does the same
on the indoor room through the Replica commands' code (``demo_room``), with the room's geometry in the report.
"""

from __future__ import annotations

import json
import logging
import sys
import time
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Dict, Iterator, List, Literal, Optional

import numpy as np
import tyro
from rich.console import Console
from rich.table import Table

from o3drf_eval.atomic import write_text_atomic
from o3drf_eval.volume import DEFAULT_PITCH, DEFAULT_RADIUS, volume_f1

CONSOLE = Console()
LOGGER = logging.getLogger(__name__)


@dataclass
class DemoArgs:
    """Run o3drf end to end on a synthetic scene and score it in 3D."""

    out: Path = Path("demo_out")
    """Where the scene, the run, the meshes and the report go."""
    scene: Literal["tabletop", "room"] = "tabletop"
    """tabletop: objects on a floor seen from around; room: an indoor room scanned from inside, trained with
    replica-data and scored as o3drf-eval replica scores Replica."""
    seed: int = 0
    """Scene seed (and training seed)."""
    device: Literal["auto", "cpu", "cuda"] = "auto"
    """auto: CUDA when available. On the CPU the small config (o3drf-nerf-small) is used."""
    steps: Optional[int] = None
    """Training iterations; default on the CPU (small config) 1200 for the tabletop (the demo stays within 15
    minutes on 2 cores) and 2000 for the room, on a GPU 5000."""
    num_views: Optional[int] = None
    """Views of the scene; default 64 (tabletop), 120 (room)."""
    width: Optional[int] = None
    """Image width; default 160 (tabletop), 320 (room)."""
    height: Optional[int] = None
    """Image height; default 120 (tabletop), 180 (room)."""
    embedding_dim: int = 64
    """Width of the label encoder's embeddings (CLIP's is 512; the CPU demo needs less)."""
    language_loss: Literal["pointwise", "rendered"] = "pointwise"
    threshold: float = 0.55
    """3D relevancy threshold (the paper's for the NeRF on Replica)."""
    num_points: int = 30000
    """At most this many segmented points per class (the paper exports 30K)."""
    num_rays: Optional[int] = None
    """Rays for the surface-point pool; default 2^17 on the CPU, 2^20 on a GPU."""
    pitch: float = DEFAULT_PITCH
    radius: float = DEFAULT_RADIUS
    load_config: Optional[Path] = None
    """Skip training and score this trained o3drf-nerf run instead."""
    splat: bool = True
    """Also transfer the NeRF to o3drf-splat and score it (a "splat" section in the report)."""
    splat_steps: Optional[int] = None
    """o3drf-splat iterations; default 100 on the CPU (the reference rasterizer is slow; the 3D query depends
    mostly on the frozen centres and baked features, only the opacity filter on these iterations), 5000 on a GPU."""
    num_gaussians: Optional[int] = None
    """Gaussians initialised from the NeRF; default 20K on the CPU, 300K on a GPU."""
    splat_threshold: float = 0.6
    """3D relevancy threshold for the splat (the paper's for 3DGS on Replica)."""


class Timer:
    def __init__(self) -> None:
        self.seconds: Dict[str, float] = {}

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


def evaluated_classes(scene_dir: Path) -> Dict[str, Path]:
    labels = json.loads((scene_dir / "labels.json").read_text())
    return {c["name"]: scene_dir / c["mesh"] for c in labels["classes"] if c.get("evaluate", True)}


def score_classes(
    scene, classes: Dict[str, Path], args: DemoArgs, mesh_dir: Path, num_rays: int, threshold: float
) -> Dict[str, dict]:
    """Segment every class in one batched query, mesh, write, and score against its GT mesh."""
    from o3drf_eval.export import write_segmented

    segmented = scene.segment_many(list(classes), threshold=threshold, num_points=args.num_points,
                                   num_rays=num_rays, seed=args.seed)
    per_class = {}
    for name, gt_mesh in classes.items():
        part = segmented[name]
        written = write_segmented(part, mesh_dir)
        if part.mesh is None:
            LOGGER.warning("'%s': %d points above %.2f, too few for a mesh; F1 = 0", name, len(part.points), threshold)
            score = {"precision": 0.0, "recall": 0.0, "f1": 0.0}
        else:
            result = volume_f1(part.mesh, gt_mesh, pitch=args.pitch, radius=args.radius)
            score = {"precision": float(result.precision), "recall": float(result.recall), "f1": float(result.f1)}
        per_class[name] = {**score, "num_points": written["num_points"]}
    return per_class


def write_relevancy_pngs(scene, classes: List[str], out: Path) -> List[str]:
    """One view (the first training image) for three classes: RGB | relevancy maps, turbo colour map."""
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib import colormaps
    from PIL import Image

    camera = scene.pipeline.datamanager.train_dataset.cameras[0:1]
    maps = scene.render_relevancy(camera, classes)
    written = []
    for name, relevancy in zip(classes, maps):
        heat = (colormaps["turbo"](np.clip(relevancy, 0, 1))[..., :3] * 255).astype(np.uint8)
        path = out / f"relevancy_{name.replace(' ', '_')}.png"
        Image.fromarray(heat).save(path)
        written.append(str(path))
    return written


METHODS = ("nerf", "splat")


def _number(value: Optional[float], scale: float = 1.0, digits: int = 3) -> str:
    return "n/a" if value is None else f"{scale * value:.{digits}f}"


def _geometry_lines(surface: dict) -> List[str]:
    pool = surface["pool_distance"]
    lines = [
        f"Surface pool: {pool['num_points']} points, median distance to the true surfaces "
        f"{_number(pool['median'], 100, 1)} cm (share within 2 cm {_number(pool['within_2cm'])}, within 5 cm "
        f"{_number(pool['within_5cm'])}).", "",
        "| class | surface covered within 5 cm | seen by the views | seen surface covered | points within 5 cm |",
        "|---|---|---|---|---|",
    ]
    for name, c in surface["per_class"].items():
        lines.append(f"| {name} | {_number(c['coverage'])} | {_number(c['seen_share'])} | "
                     f"{_number(c['seen_coverage'])} | {_number(c['accuracy'])} |")
    return lines + [""]


def write_report(report: dict, out: Path) -> None:
    lines = [f"# o3drf demo: synthetic {report['scene']} (seed {report['seed']})", "",
             f"Volume F1 at pitch {report['pitch']} m, radius {report['radius']} m.", ""]
    for method in (m for m in METHODS if m in report):
        section = report[method]
        lines += [f"## o3drf-{method} (threshold {section['threshold']})", "",
                  "| class | precision | recall | F1 | points |", "|---|---|---|---|---|"]
        for name, s in section["per_class"].items():
            lines.append(f"| {name} | {s['precision']:.3f} | {s['recall']:.3f} | {s['f1']:.3f} | {s['num_points']} |")
        lines += [f"| **mean** | | | **{section['mean_f1']:.3f}** | |", ""]
        if "surface" in section:
            lines += _geometry_lines(section["surface"])
    lines += ["Timings (s): " + ", ".join(f"{k} {v}" for k, v in report["timings"].items())]
    write_text_atomic(out / "report.md", "\n".join(lines) + "\n")
    write_text_atomic(out / "report.json", json.dumps(report, indent=2))


def print_table(section: dict, method: str) -> None:
    table = Table(title=f"o3drf-{method} volume F1 (mean {section['mean_f1']:.3f})")
    for column in ("class", "precision", "recall", "F1", "points"):
        table.add_column(column)
    for name, s in section["per_class"].items():
        table.add_row(name, f"{s['precision']:.3f}", f"{s['recall']:.3f}", f"{s['f1']:.3f}", str(s["num_points"]))
    CONSOLE.print(table)


def _section(scored: Dict[str, dict], threshold: float, **extra) -> dict:
    mean_f1 = float(np.mean([s["f1"] for s in scored["per_class"].values()]))
    return {**scored, "mean_f1": mean_f1, "threshold": threshold, **extra}


Scorer = Callable[..., Dict[str, dict]]
"""``scorer(scene, mesh_dir, num_rays, threshold)`` -> ``{"per_class": ...}`` (the room adds ``"surface"``)."""


def _scorer(args: DemoArgs, scene_dir: Path) -> Scorer:
    if args.scene == "room":
        from o3drf_eval.demo_room import score_room

        return lambda scene, mesh_dir, num_rays, threshold: score_room(
            scene, scene_dir, threshold, args.num_points, num_rays, args.pitch, args.radius, args.seed, mesh_dir
        )
    classes = evaluated_classes(scene_dir)
    return lambda scene, mesh_dir, num_rays, threshold: {
        "per_class": score_classes(scene, classes, args, mesh_dir, num_rays, threshold)
    }


def _relevancy_queries(args: DemoArgs, scene_dir: Path) -> List[str]:
    if args.scene == "room":
        from o3drf_eval.demo_room import RELEVANCY_CLASSES
        from o3drf_eval.replica_eval import class_query

        return [class_query(name) for name in RELEVANCY_CLASSES]
    return list(evaluated_classes(scene_dir))[:3]


def run_splat(nerf_config: Path, score: Scorer, args: DemoArgs, out: Path, device: str, small: bool,
              timer: Timer) -> dict:
    """o3drf-splat from the trained NeRF, scored the same way."""
    from o3drf_eval.export import LoadedScene
    from o3drf_splat.training import splat_config_from_nerf, train_splat

    steps = args.splat_steps if args.splat_steps is not None else (100 if small else 5000)
    num_gaussians = args.num_gaussians if args.num_gaussians is not None else (20_000 if small else 300_000)
    config = splat_config_from_nerf(nerf_config, out / "outputs", steps, num_gaussians,
                                    init_max_rays=max(8 * num_gaussians, 1 << 16), device=device, seed=args.seed)
    with timer("splat_train"):
        splat_config = train_splat(config)
    with timer("splat_query_mesh_score"):
        scored = score(LoadedScene.load(splat_config), out / "meshes_splat", 0, args.splat_threshold)
    return _section(scored, args.splat_threshold, steps=steps, num_gaussians=num_gaussians, config=str(splat_config))


def run(args: DemoArgs) -> dict:
    from o3drf_eval.synthetic.dataset import generate_scene

    device = _device(args.device)
    small = device == "cpu"
    room = args.scene == "room"
    steps = args.steps if args.steps is not None else ((2000 if room else 1200) if small else 5000)
    num_rays = args.num_rays if args.num_rays is not None else (1 << 17 if small else 1 << 20)
    # Absolute: the saved configs then work from any working directory (o3drf-export --load-config ...).
    out = Path(args.out).resolve()
    out.mkdir(parents=True, exist_ok=True)
    timer = Timer()
    with timer("scene"):
        # The demo's own scene folder: overwriting replaces only the generator's files, and is refused in a
        # folder it did not write.
        scene_dir = generate_scene(out / ("room" if room else "scene"), seed=args.seed, num_views=args.num_views,
                                   width=args.width, height=args.height, overwrite=True, layout=args.scene)
    score = _scorer(args, scene_dir)
    config_path = args.load_config
    if config_path is None:
        from o3drf_nerfstudio.training import synthetic_config, train

        config = synthetic_config(scene_dir, out / "outputs", steps=steps, device=device, small=small,
                                  embedding_dim=args.embedding_dim, language_loss=args.language_loss, seed=args.seed,
                                  data_format="replica" if room else "nerfstudio")
        with timer("train"):
            config_path = train(config)
    from o3drf_eval.export import LoadedScene

    with timer("load"):
        scene = LoadedScene.load(config_path)
    with timer("query_mesh_score"):
        scored = score(scene, out / "meshes", num_rays, args.threshold)
    with timer("relevancy_maps"):
        pngs = write_relevancy_pngs(scene, _relevancy_queries(args, scene_dir), out)
    report = {
        "scene": args.scene,
        "seed": args.seed,
        "device": device,
        "steps": steps,
        "config": str(config_path),
        "pitch": args.pitch,
        "radius": args.radius,
        "nerf": _section(scored, args.threshold, language_loss=args.language_loss),
        "relevancy_maps": pngs,
        "timings": timer.seconds,
    }
    if args.splat:
        report["splat"] = run_splat(config_path, score, args, out, device, small, timer)
    write_report(report, out)
    for method in (m for m in METHODS if m in report):
        print_table(report[method], method)
    CONSOLE.print(f"[bold green]report: {out / 'report.json'}, {out / 'report.md'}")
    return report


def entrypoint() -> None:
    args = tyro.cli(DemoArgs)
    try:
        run(args)
    except (FileNotFoundError, ValueError) as error:
        print(f"o3drf-demo: {error}", file=sys.stderr)
        sys.exit(2)
