"""Compact storage of the study's per-job results: what the GPU machine sends back for CPU scoring.

Results come back from the GPU machine as at most 8 files of at most 16 MiB each. Each job's segmented points
(every evaluated class, before any cleanup) are stored as uint16 coordinates quantised over the job's own
bounding box of points, plus the index of the camera each point was seen from (uint8 when there are at most 256
cameras, else uint16) into the job's table of camera centres (float32). A coordinate is then off by at most
half a quantisation step, ``extent / 65535 / 2`` per axis: 0.03 mm over a 4 m scene, 0.8 mm over 100 m (a stray
point far out in nerfacto's contracted space widens the box), two to three orders of magnitude below the 1 cm
grid of the volume F1. Each job's record (config, seed, steps, timings, device, 2D scores, diagnostics) rides
along as JSON.

Jobs are assigned to ``bundles`` by their position in the study's order; each bundle is one compressed
``.npz`` rewritten atomically whenever one of its jobs finishes, so a killed run leaves every finished job
readable, and the number of files never exceeds the bundle count plus the summary.
"""

from __future__ import annotations

import io
import json
import math
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from jaxtyping import Float, Integer, UInt16

from o3drf_eval.atomic import write_bytes_atomic

LEVELS = np.iinfo(np.uint16).max
MAX_FILE_BYTES = 16 * 1024 * 1024
BUNDLE_PREFIX = "study_bundle_"


def quantise(
    points: Float[np.ndarray, "N 3"], low: Float[np.ndarray, "3"], high: Float[np.ndarray, "3"]
) -> UInt16[np.ndarray, "N 3"]:
    extent = np.maximum(high - low, 1e-12)
    return np.round((np.asarray(points, dtype=np.float64) - low) / extent * LEVELS).clip(0, LEVELS).astype(np.uint16)


def dequantise(
    quantised: UInt16[np.ndarray, "N 3"], low: Float[np.ndarray, "3"], high: Float[np.ndarray, "3"]
) -> Float[np.ndarray, "N 3"]:
    return low + quantised.astype(np.float64) / LEVELS * np.maximum(high - low, 1e-12)


def quantisation_error_bound(low: Float[np.ndarray, "3"], high: Float[np.ndarray, "3"]) -> float:
    """The largest per-axis error of a stored coordinate (half a step)."""
    return float(np.max(high - low) / LEVELS / 2)


@dataclass
class JobPoints:
    """One job's segmented points: per class, positions and the camera each was seen from."""

    cameras: Float[np.ndarray, "C 3"]
    points: dict[str, Float[np.ndarray, "N 3"]] = field(default_factory=dict)
    camera_index: dict[str, Integer[np.ndarray, " N"]] = field(default_factory=dict)

    @classmethod
    def from_view_points(
        cls, points: dict[str, Float[np.ndarray, "N 3"]], view_points: dict[str, Float[np.ndarray, "N 3"]]
    ) -> "JobPoints":
        """Per-point camera centres (as ``Segmented.view_points``) -> one camera table and indices into it."""
        names = list(view_points)
        every = [np.asarray(view_points[name], dtype=np.float32).reshape(-1, 3) for name in names]
        cameras, inverse = np.unique(np.concatenate(every), axis=0, return_inverse=True)
        ends = np.cumsum([len(v) for v in every])
        index = dict(zip(names, np.split(inverse.reshape(-1).astype(np.int64), ends[:-1]), strict=True))
        return cls(cameras, {name: np.asarray(points[name]) for name in names}, index)

    def view_points(self, name: str) -> Float[np.ndarray, "N 3"]:
        return self.cameras[self.camera_index[name]].astype(np.float64)


def pack(job_name: str, record: dict, result: JobPoints | None) -> dict[str, np.ndarray]:
    """The arrays of one job under ``<job>__...`` keys; the record lists the classes in storage order."""
    record = dict(record)
    arrays: dict[str, np.ndarray] = {}
    if result is not None:
        names = list(result.points)
        every = [p for p in result.points.values() if len(p)]
        stacked = np.concatenate(every) if every else np.zeros((1, 3))
        low, high = stacked.min(axis=0).astype(np.float64), stacked.max(axis=0).astype(np.float64)
        index_dtype = np.uint8 if len(result.cameras) <= 256 else np.uint16
        record["stored_classes"] = names
        record["quantisation_error_bound"] = quantisation_error_bound(low, high)
        arrays[f"{job_name}__bounds"] = np.stack([low, high])
        arrays[f"{job_name}__cameras"] = result.cameras.astype(np.float32)
        for k, name in enumerate(names):
            arrays[f"{job_name}__class{k}__points"] = quantise(result.points[name], low, high)
            arrays[f"{job_name}__class{k}__camera"] = result.camera_index[name].astype(index_dtype)
    arrays[f"{job_name}__record"] = np.array(json.dumps(record, sort_keys=True))
    return arrays


def unpack(arrays: dict[str, np.ndarray]) -> dict[str, tuple[dict, JobPoints | None]]:
    """Every job of a bundle: its record and (for finished jobs) its points."""
    jobs = {}
    for key in arrays:
        if not key.endswith("__record"):
            continue
        job_name = key[: -len("__record")]
        record = json.loads(str(arrays[key]))
        points = None
        if f"{job_name}__bounds" in arrays:
            low, high = arrays[f"{job_name}__bounds"]
            points = JobPoints(arrays[f"{job_name}__cameras"])
            for k, name in enumerate(record["stored_classes"]):
                points.points[name] = dequantise(arrays[f"{job_name}__class{k}__points"], low, high)
                points.camera_index[name] = arrays[f"{job_name}__class{k}__camera"].astype(np.int64)
        jobs[job_name] = (record, points)
    return jobs


def bundle_of(position: int, num_jobs: int, num_bundles: int) -> int:
    """Consecutive jobs of the study's order share a bundle."""
    per_bundle = max(1, math.ceil(num_jobs / max(1, num_bundles)))
    return position // per_bundle


def bundle_path(out_dir: Path, bundle: int) -> Path:
    return Path(out_dir) / f"{BUNDLE_PREFIX}{bundle}.npz"


def write_bundle(path: Path, arrays: dict[str, np.ndarray]) -> int:
    """Atomically write one bundle; returns its size in bytes."""
    buffer = io.BytesIO()
    np.savez_compressed(buffer, **arrays)
    write_bytes_atomic(path, buffer.getvalue())
    return buffer.tell()


# Settings that say where or how a run was kept, not what was trained: two copies of a job that differ only in
# these are the same experiment.
_BOOKKEEPING_SETTINGS = ("work_dir", "keep_runs")


def _trained_settings(record: dict) -> dict:
    return {k: v for k, v in record.get("settings", {}).items() if k not in _BOOKKEEPING_SETTINGS}


def read_bundles(folders: Iterable[Path]) -> dict[str, tuple[dict, JobPoints | None]]:
    """Every job of every bundle in ``folders``; a job found twice keeps its finished copy (the first of two).

    Two finished copies of one job trained with different settings (say, 600 and 1000 steps, or another depth
    loss) are two experiments under one name: they raise, rather than one silently standing in for the other.
    """
    jobs: dict[str, tuple[dict, JobPoints | None]] = {}
    origin: dict[str, Path] = {}
    paths: list[Path] = []
    for folder in folders:
        found = sorted(Path(folder).glob(f"{BUNDLE_PREFIX}*.npz"))
        if not found:
            raise FileNotFoundError(f"no {BUNDLE_PREFIX}*.npz in '{folder}': pass the train stage's --out folder")
        paths += found
    for path in paths:
        with np.load(path, allow_pickle=False) as bundle:
            for name, (record, points) in unpack({key: bundle[key] for key in bundle.files}).items():
                if name in jobs and points is not None and jobs[name][1] is not None:
                    first, second = _trained_settings(jobs[name][0]), _trained_settings(record)
                    if first != second:
                        differ = sorted(k for k in first.keys() | second.keys() if first.get(k) != second.get(k))
                        raise ValueError(
                            f"job '{name}' is in '{origin[name].parent}' and '{path.parent}' with different "
                            f"settings ({', '.join(f'{k}: {first.get(k)!r} / {second.get(k)!r}' for k in differ)}):"
                            " score each experiment in its own score run"
                        )
                if name not in jobs or (points is not None and jobs[name][1] is None):
                    jobs[name] = (record, points)
                    origin[name] = path
    return jobs
