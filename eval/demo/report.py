"""``o3drf-demo``'s report: ``report.json`` / ``report.md`` under ``--out`` and the console tables."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
from rich.console import Console
from rich.table import Table

from o3drf_eval.atomic import write_text_atomic
from o3drf_eval.demo import eval2d as demo_eval2d
from o3drf_eval.export.volumes import PROTOCOL_NAMES
from o3drf_eval.metrics.volume_mode import VOLUME_NAMES

METHODS = ("nerf", "splat")


def section(scored: dict, threshold: float, **extra) -> dict:
    """One method's report section: per protocol its scores and their mean F1 over the classes (``protocols``), the
    surface metrics where measured, the threshold and the settings."""
    protocols = {
        protocol: {**part, "mean_f1": float(np.mean([s["f1"] for s in part["per_class"].values()]))}
        for protocol, part in scored["protocols"].items()
    }
    return {**scored, "protocols": protocols, "threshold": threshold, **extra}


def _number(value: float | None, scale: float = 1.0, digits: int = 3) -> str:
    return "n/a" if value is None else f"{scale * value:.{digits}f}"


def _geometry_lines(surface: dict) -> list[str]:
    pool = surface["pool_distance"]
    lines = [
        f"Surface pool: {pool['num_points']} points, median distance to the true surfaces "
        f"{_number(pool['median'], 100, 1)} cm (share within 2 cm {_number(pool['within_2cm'])}, within 5 cm "
        f"{_number(pool['within_5cm'])}).",
        "",
        "| class | surface covered within 5 cm | seen by the views | seen surface covered | points within 5 cm |",
        "|---|---|---|---|---|",
    ]
    for name, c in surface["per_class"].items():
        lines.append(
            f"| {name} | {_number(c['coverage'])} | {_number(c['seen_share'])} | "
            f"{_number(c['seen_coverage'])} | {_number(c['accuracy'])} |"
        )
    return lines + [""]


def _instance_lines(method: str, instances: dict) -> list[str]:
    """The instance score (``o3drf_eval.metrics.instance_eval``): per class its true instances found, their centroid
    errors and box IoUs (axis-aligned), and the instances that match none."""
    lines = [
        f"### o3drf-{method}: instances (centroid: the centre of the oriented box; box IoU: axis-aligned)",
        "",
        "| class | true | instances | found | extra | centroid error (cm) | box IoU |",
        "|---|---|---|---|---|---|---|",
    ]
    for name, s in instances["per_class"].items():
        found = [i for i in s["per_instance"] if i["found"]]
        errors = ", ".join(_number(i["centroid_error"], 100, 1) for i in found) or "n/a"
        ious = ", ".join(_number(i["box_iou"], digits=2) for i in found) or "n/a"
        lines.append(
            f"| {name} | {s['true_instances']} | {s['instances']} | {s['found']} | {s['extra']} | {errors} | {ious} |"
        )
    return lines + [""]


def _latency_lines(method: str, latency: dict) -> list[str]:
    """``find``'s answer time on the loaded run (``o3drf_eval.objects.object_scene.time_find``)."""
    return [
        f'o3drf-{method} `find("{latency["query"]}")` on {latency["device"]}: {latency["median_ms"]:.1f} ms '
        f"(median of {latency['repeats']}; {latency['min_ms']:.1f} to {latency['max_ms']:.1f}), "
        f"{latency['instances']} instances",
        "",
    ]


def _picture_lines(method: str, pictures: dict) -> list[str]:
    """The method's pictures (``o3drf_eval.demo.pictures``), linked relative to the report."""
    lines = [
        f"### o3drf-{method}: pictures",
        "",
        f"All classes at view {pictures['view']} (each pixel in the colour of its most relevant class, where that "
        "relevancy exceeds the threshold), and each protocol's meshes over the same view:",
        "",
        f"![o3drf-{method}: all classes]({pictures['composite']})",
        "",
    ]
    for protocol, link in pictures["meshes"].items():
        lines += [f"![o3drf-{method}: {protocol} meshes]({link})", ""]
    lines += ["| class | view | RGB and relevancy |", "|---|---|---|"]
    for name, entry in pictures["per_class"].items():
        lines.append(f"| {name} | {entry['view']} | ![{name}]({entry['file']}) |")
    if pictures["not_shown"]:
        lines += ["", f"Not in the pictured views: {', '.join(pictures['not_shown'])}."]
    return lines + [""]


def write_report(report: dict, out: Path) -> None:
    lines = [
        f"# o3drf demo: synthetic {report['scene']} (seed {report['seed']})",
        "",
        f"Volume F1 at pitch {report['pitch']} m, radius {report['radius']} m; volume: "
        f"{VOLUME_NAMES[report.get('shell', 'auto')]}.",
        "",
    ]
    for method in (m for m in METHODS if m in report):
        method_part = report[method]
        for protocol, part in method_part["protocols"].items():
            lines += [
                f"## o3drf-{method} (threshold {method_part['threshold']}): {PROTOCOL_NAMES[protocol]}",
                "",
                "| class | precision | recall | F1 | points |",
                "|---|---|---|---|---|",
            ]
            for name, s in part["per_class"].items():
                lines.append(
                    f"| {name} | {s['precision']:.3f} | {s['recall']:.3f} | {s['f1']:.3f} | {s['num_points']} |"
                )
            lines += [f"| **mean** | | | **{part['mean_f1']:.3f}** | |", ""]
        if "surface" in method_part:
            lines += _geometry_lines(method_part["surface"])
        if "instances" in method_part:
            lines += _instance_lines(method, method_part["instances"])
        if "find_ms" in method_part:
            lines += _latency_lines(method, method_part["find_ms"])
        if "pictures" in method_part:
            lines += _picture_lines(method, method_part["pictures"])
    lines += demo_eval2d.markdown_lines(report)  # nothing without --eval-2d
    lines += ["Timings (s): " + ", ".join(f"{k} {v}" for k, v in report["timings"].items())]
    write_text_atomic(out / "report.md", "\n".join(lines) + "\n")
    write_text_atomic(out / "report.json", json.dumps(report, indent=2))


def print_table(part: dict, method: str, console: Console) -> None:
    table = Table(title=f"o3drf-{method} volume F1 (mean {part['mean_f1']:.3f})")
    for column in ("class", "precision", "recall", "F1", "points"):
        table.add_column(column)
    for name, s in part["per_class"].items():
        table.add_row(name, f"{s['precision']:.3f}", f"{s['recall']:.3f}", f"{s['f1']:.3f}", str(s["num_points"]))
    console.print(table)
