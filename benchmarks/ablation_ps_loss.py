"""Ablation of the point-wise semantic loss (paper table 5): the demo trained twice, point-wise vs rendered.

    python benchmarks/ablation_ps_loss.py --out ablation_ps_loss.json                      # CPU: 2 x o3drf-demo
    python benchmarks/ablation_ps_loss.py --steps 3 --num-views 4 --width 32 --height 24 --num-rays 4096 \
        --num-points 2000 --work-dir /tmp/ablation_smoke --out smoke.json                   # smoke (~30 s)

Both runs use the same synthetic scene (generated once under ``--work-dir``, default ``outputs/ablation_ps_loss``;
each run's ``scene`` links to it; a folder holding a scene of other sizes is refused, so give the smoke its own),
the same seed, steps and settings; only ``language_loss`` differs. Each run is ``o3drf_eval.demo.run``: train,
query every class in 3D, mesh, volume F1 against the ground-truth mesh. The paper's claim: point-wise 0.1532 vs
rendered 0.0537 mean F1 on Replica; the target here is point-wise >= 1.5x rendered.
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path
from typing import Any, Dict, List, Optional

import torch
from _timing import environment, print_table, write_json

from o3drf_eval.demo import DemoArgs, run
from o3drf_eval.synthetic.dataset import generate_scene

LOSSES = ("pointwise", "rendered")
TARGET_RATIO = 1.5
PAPER_MEAN_F1 = {"pointwise": 0.1532, "rendered": 0.0537, "dataset": "Replica (table 5)"}


def parse_args(argv: Optional[List[str]] = None) -> argparse.Namespace:
    defaults = DemoArgs()
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, help="write the results as JSON to this path")
    parser.add_argument("--work-dir", type=Path, default=Path("outputs/ablation_ps_loss"),
                        help="the shared scene and both runs go here")  # fmt: skip
    parser.add_argument("--steps", type=int, default=defaults.steps, help="training iterations (demo default)")
    parser.add_argument("--seed", type=int, default=defaults.seed)
    parser.add_argument("--device", choices=("auto", "cpu", "cuda"), default=defaults.device)
    parser.add_argument("--num-views", type=int, default=defaults.num_views)
    parser.add_argument("--width", type=int, default=defaults.width)
    parser.add_argument("--height", type=int, default=defaults.height)
    parser.add_argument("--num-rays", type=int, default=defaults.num_rays, help="surface-point pool (demo default)")
    parser.add_argument("--num-points", type=int, default=defaults.num_points)
    return parser.parse_args(argv)


def demo_args(args: argparse.Namespace, language_loss: str) -> DemoArgs:
    return DemoArgs(
        out=args.work_dir / language_loss, seed=args.seed, device=args.device, steps=args.steps,
        num_views=args.num_views, width=args.width, height=args.height, language_loss=language_loss,
        num_points=args.num_points, num_rays=args.num_rays,
    )  # fmt: skip


def share_scene(args: argparse.Namespace) -> Path:
    """Generate the scene once; each run's ``<run>/scene`` is a link to it (the demo reuses a complete scene)."""
    scene = generate_scene(args.work_dir / "scene", seed=args.seed, num_views=args.num_views, width=args.width,
                           height=args.height)  # fmt: skip
    for loss in LOSSES:
        link = args.work_dir / loss / "scene"
        link.parent.mkdir(parents=True, exist_ok=True)
        if not link.exists():
            os.symlink(os.path.relpath(scene, link.parent), link, target_is_directory=True)
    return scene


def compare(reports: Dict[str, Dict[str, Any]]) -> Dict[str, Any]:
    """Per-class F1 of both runs, their means and the ratio (None when the rendered run scores 0)."""
    sections = {loss: reports[loss]["nerf"] for loss in LOSSES}
    classes = list(sections["pointwise"]["per_class"])
    per_class = {name: {loss: sections[loss]["per_class"][name]["f1"] for loss in LOSSES} for name in classes}
    means = {loss: sections[loss]["mean_f1"] for loss in LOSSES}
    ratio = means["pointwise"] / means["rendered"] if means["rendered"] > 0 else None
    return {"per_class_f1": per_class, "mean_f1": means, "ratio_pointwise_over_rendered": ratio}


def print_comparison(comparison: Dict[str, Any]) -> None:
    rows = [[name, scores["pointwise"], scores["rendered"]] for name, scores in comparison["per_class_f1"].items()]
    means = comparison["mean_f1"]
    rows.append(["**mean**", means["pointwise"], means["rendered"]])
    ratio = comparison["ratio_pointwise_over_rendered"]
    print_table("3D volume F1: point-wise vs rendered language loss", ["class", "point-wise", "rendered"], rows)
    print(f"point-wise / rendered mean F1: {'undefined (rendered 0)' if ratio is None else f'{ratio:.2f}'} "
          f"(target >= {TARGET_RATIO}; paper {PAPER_MEAN_F1['pointwise']} vs {PAPER_MEAN_F1['rendered']})")  # fmt: skip


def main(argv: Optional[List[str]] = None) -> Dict[str, Any]:
    args = parse_args(argv)
    share_scene(args)
    reports = {loss: run(demo_args(args, loss)) for loss in LOSSES}
    comparison = compare(reports)
    print_comparison(comparison)
    ratio = comparison["ratio_pointwise_over_rendered"]
    device = torch.device(reports["pointwise"]["device"])
    payload = {
        "benchmark": "ablation_ps_loss",
        "environment": environment(device),
        "settings": {key: str(value) if isinstance(value, Path) else value for key, value in vars(args).items()},
        "steps": reports["pointwise"]["steps"],
        **comparison,
        "target_ratio": TARGET_RATIO,
        "within_target": ratio is not None and ratio >= TARGET_RATIO,
        "paper_mean_f1": PAPER_MEAN_F1,
        "runs": {loss: {"nerf": reports[loss]["nerf"], "timings": reports[loss]["timings"],
                        "config": reports[loss]["config"]} for loss in LOSSES},  # fmt: skip
    }
    write_json(args.out, payload)
    return payload


if __name__ == "__main__":
    main()
