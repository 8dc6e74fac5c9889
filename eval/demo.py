"""``o3drf-demo``: the whole product on the embedded synthetic scene, offline, end to end.

Generates (or reuses) the synthetic scene, trains o3drf-nerf with the label backends, queries every evaluated
class in 3D, meshes and scores each against its ground-truth mesh by volume F1, and writes ``report.json``,
``report.md`` and relevancy maps of one view for three classes under ``--out``.
"""

from __future__ import annotations

import json
import logging
import sys
import time
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Dict, Iterator, List, Literal, Optional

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
    """Run o3drf end to end on the synthetic scene and score it in 3D."""

    out: Path = Path("demo_out")
    """Where the scene, the run, the meshes and the report go."""
    seed: int = 0
    """Scene seed (and training seed)."""
    device: Literal["auto", "cpu", "cuda"] = "auto"
    """auto: CUDA when available. On the CPU the small config is used."""
    steps: Optional[int] = None
    """Training iterations; default 1200 with the small CPU config (the demo stays within 15 minutes on 2
    cores), 5000 on a GPU."""
    num_views: int = 64
    width: int = 160
    height: int = 120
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


def write_report(report: dict, out: Path) -> None:
    lines = [f"# o3drf demo: synthetic scene (seed {report['seed']})", "",
             f"Volume F1 at pitch {report['pitch']} m, radius {report['radius']} m.", ""]
    for method in (m for m in METHODS if m in report):
        section = report[method]
        lines += [f"## o3drf-{method} (threshold {section['threshold']})", "",
                  "| class | precision | recall | F1 | points |", "|---|---|---|---|---|"]
        for name, s in section["per_class"].items():
            lines.append(f"| {name} | {s['precision']:.3f} | {s['recall']:.3f} | {s['f1']:.3f} | {s['num_points']} |")
        lines += [f"| **mean** | | | **{section['mean_f1']:.3f}** | |", ""]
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


def _section(per_class: Dict[str, dict], threshold: float, **extra) -> dict:
    mean_f1 = float(np.mean([s["f1"] for s in per_class.values()]))
    return {"per_class": per_class, "mean_f1": mean_f1, "threshold": threshold, **extra}


def run_splat(nerf_config: Path, classes: Dict[str, Path], args: DemoArgs, out: Path, device: str, small: bool,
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
        scene = LoadedScene.load(splat_config)
        per_class = score_classes(scene, classes, args, out / "meshes_splat", 0, args.splat_threshold)
    return _section(per_class, args.splat_threshold, steps=steps, num_gaussians=num_gaussians, config=str(splat_config))


def run(args: DemoArgs) -> dict:
    from o3drf_eval.synthetic.dataset import generate_scene

    device = _device(args.device)
    small = device == "cpu"
    steps = args.steps if args.steps is not None else (1200 if small else 5000)
    num_rays = args.num_rays if args.num_rays is not None else (1 << 17 if small else 1 << 20)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    timer = Timer()
    with timer("scene"):
        scene_dir = generate_scene(out / "scene", seed=args.seed, num_views=args.num_views, width=args.width,
                                   height=args.height)
    classes = evaluated_classes(scene_dir)
    config_path = args.load_config
    if config_path is None:
        from o3drf_nerfstudio.training import synthetic_config, train

        config = synthetic_config(scene_dir, out / "outputs", steps=steps, device=device, small=small,
                                  embedding_dim=args.embedding_dim, language_loss=args.language_loss, seed=args.seed)
        with timer("train"):
            config_path = train(config)
    from o3drf_eval.export import LoadedScene

    with timer("load"):
        scene = LoadedScene.load(config_path)
    with timer("query_mesh_score"):
        per_class = score_classes(scene, classes, args, out / "meshes", num_rays, args.threshold)
    with timer("relevancy_maps"):
        pngs = write_relevancy_pngs(scene, list(classes)[:3], out)
    report = {
        "seed": args.seed,
        "device": device,
        "steps": steps,
        "config": str(config_path),
        "pitch": args.pitch,
        "radius": args.radius,
        "nerf": _section(per_class, args.threshold, language_loss=args.language_loss),
        "relevancy_maps": pngs,
        "timings": timer.seconds,
    }
    if args.splat:
        report["splat"] = run_splat(config_path, classes, args, out, device, small, timer)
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
