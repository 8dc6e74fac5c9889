"""Writing the synthetic scene as a nerfstudio dataset with ground truth, and reusing one already written.

Layout of the output folder::

    transforms.json        nerfstudio cameras (OPENCV model, zero distortion), per frame: file_path,
                           transform_matrix (camera-to-world, OpenGL axes), depth_file_path, instance_file_path
    images/frame_00000.png RGB uint8
    depth/frame_00000.png  uint16 z-depth in millimetres (0 = no surface), depth_unit_scale_factor 0.001
    instances/frame_00000.png  uint16 instance id per pixel (0 = background)
    labels.json            {"units": "metres", "classes": [{"id", "name", "mesh", "evaluate"}, ...]}
    meshes/<slug>.ply      one watertight ground-truth mesh per class, in the frame of transforms.json
    scene.json             the generation parameters; written last, so its presence marks a complete scene
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path
from typing import Any, Dict, List

import cv2
import numpy as np
import trimesh
from rich.console import Console
from rich.progress import track

from o3drf_eval.atomic import write_bytes_atomic
from o3drf_eval.synthetic.render import (
    CAMERA_DISTANCE,
    ELEVATION_RANGE_DEG,
    HORIZONTAL_FOV_DEG,
    PinholeIntrinsics,
    SceneRayCaster,
    hemisphere_poses,
)
from o3drf_eval.synthetic.scene import Scene, build_scene

FORMAT_VERSION = 1
"""Bump when the generator's output changes for the same parameters, so old folders are not silently reused."""
DEPTH_UNIT_SCALE_FACTOR = 0.001
SCENE_FILE = "scene.json"
GENERATED_ENTRIES = ("images", "depth", "instances", "meshes", "transforms.json", "labels.json", SCENE_FILE)

CONSOLE = Console()


class SceneFolderError(RuntimeError):
    """The output folder holds something other than a complete scene with the requested parameters."""


def _png_bytes(image: np.ndarray) -> bytes:
    if image.ndim == 3:
        image = cv2.cvtColor(image, cv2.COLOR_RGB2BGR)
    ok, encoded = cv2.imencode(".png", image)
    if not ok:
        raise RuntimeError(f"PNG encoding failed for an image of shape {image.shape} and dtype {image.dtype}")
    return encoded.tobytes()


def _json_bytes(content: Any) -> bytes:
    return (json.dumps(content, indent=2) + "\n").encode("utf-8")


def _parameters(seed: int, num_views: int, width: int, height: int) -> Dict[str, Any]:
    return {"format_version": FORMAT_VERSION, "seed": seed, "num_views": num_views, "width": width, "height": height}


def _expected_files(out_dir: Path) -> List[Path]:
    """Every file a complete scene has, read from its own transforms.json and labels.json."""
    files = [out_dir / "transforms.json", out_dir / "labels.json"]
    transforms = json.loads((out_dir / "transforms.json").read_text())
    for frame in transforms["frames"]:
        files += [out_dir / frame[key] for key in ("file_path", "depth_file_path", "instance_file_path")]
    labels = json.loads((out_dir / "labels.json").read_text())
    files += [out_dir / entry["mesh"] for entry in labels["classes"]]
    return files


def _check_reusable(out_dir: Path, parameters: Dict[str, Any]) -> None:
    """Raises unless ``out_dir`` holds a complete scene generated with ``parameters``."""
    how = "pass --overwrite (overwrite=True) to regenerate it, or choose another folder"
    try:
        recorded = json.loads((out_dir / SCENE_FILE).read_text())["parameters"]
    except (OSError, ValueError, KeyError) as error:
        raise SceneFolderError(f"'{out_dir / SCENE_FILE}' is unreadable ({error}); {how}") from error
    if recorded != parameters:
        raise SceneFolderError(
            f"'{out_dir}' holds a synthetic scene generated with {recorded}, not the requested {parameters}; {how}"
        )
    try:
        missing = [str(path) for path in _expected_files(out_dir) if not path.is_file()]
    except (OSError, ValueError, KeyError) as error:
        raise SceneFolderError(f"the synthetic scene in '{out_dir}' is incomplete ({error}); {how}") from error
    if missing:
        raise SceneFolderError(
            f"the synthetic scene in '{out_dir}' is incomplete: {len(missing)} files missing, e.g. {missing[:3]}; {how}"
        )


def _remove_generated(out_dir: Path) -> None:
    """Removes only what this generator writes, never anything else the folder holds."""
    for name in GENERATED_ENTRIES:
        path = out_dir / name
        if path.is_dir():
            shutil.rmtree(path)
        elif path.exists():
            path.unlink()


def _labels(scene: Scene) -> Dict[str, Any]:
    return {
        "units": "metres",
        "classes": [
            {"id": obj.instance_id, "name": obj.name, "mesh": f"meshes/{obj.slug}.ply", "evaluate": obj.evaluate}
            for obj in scene.objects
        ],
    }


def _transforms(intrinsics: PinholeIntrinsics, poses: np.ndarray) -> Dict[str, Any]:
    frames = []
    for index, pose in enumerate(poses):
        stem = f"frame_{index:05d}"
        frames.append(
            {
                "file_path": f"images/{stem}.png",
                "transform_matrix": pose.tolist(),
                "depth_file_path": f"depth/{stem}.png",
                "instance_file_path": f"instances/{stem}.png",
            }
        )
    return {
        "camera_model": "OPENCV",
        "fl_x": intrinsics.fx,
        "fl_y": intrinsics.fy,
        "cx": intrinsics.cx,
        "cy": intrinsics.cy,
        "w": intrinsics.width,
        "h": intrinsics.height,
        "k1": 0.0,
        "k2": 0.0,
        "p1": 0.0,
        "p2": 0.0,
        "depth_unit_scale_factor": DEPTH_UNIT_SCALE_FACTOR,
        "frames": frames,
    }


def _depth_millimetres(depth: np.ndarray) -> np.ndarray:
    millimetres = np.round(depth / DEPTH_UNIT_SCALE_FACTOR)
    if millimetres.max(initial=0) > np.iinfo(np.uint16).max:
        raise ValueError(f"depth {depth.max():.3f} m does not fit a uint16 PNG in millimetres")
    return millimetres.astype(np.uint16)


def generate_scene(
    out_dir: Path | str,
    seed: int = 0,
    num_views: int = 64,
    width: int = 160,
    height: int = 120,
    overwrite: bool = False,
) -> Path:
    """Render the synthetic scene of ``seed`` into ``out_dir`` (a nerfstudio dataset with ground truth).

    A folder that already holds a complete scene with the same parameters is reused as it is. A folder with a
    different or incomplete scene, or with other files but no scene, is an error unless ``overwrite``, which
    replaces the generator's own files only. Same arguments give byte-identical files.

    Returns:
        ``out_dir`` as a Path.
    """
    out_dir = Path(out_dir)
    if num_views < 1 or width < 1 or height < 1:
        raise ValueError(f"num_views, width and height must be >= 1, got {num_views}, {width}, {height}")
    parameters = _parameters(seed, num_views, width, height)
    if out_dir.exists() and not out_dir.is_dir():
        raise SceneFolderError(f"'{out_dir}' exists and is not a folder")
    if out_dir.is_dir() and overwrite:
        _remove_generated(out_dir)
    elif (out_dir / SCENE_FILE).exists():
        _check_reusable(out_dir, parameters)
        CONSOLE.print(f"Reusing the synthetic scene in '{out_dir}' (seed {seed}).")
        return out_dir
    elif out_dir.is_dir() and any(out_dir.iterdir()):
        raise SceneFolderError(
            f"'{out_dir}' is not empty and holds no {SCENE_FILE} (a scene whose generation did not finish, or "
            "another dataset); pass --overwrite (overwrite=True) to write the synthetic scene there anyway, "
            "or choose an empty folder"
        )
    out_dir.mkdir(parents=True, exist_ok=True)

    scene = build_scene(seed)
    for obj in scene.objects:
        write_bytes_atomic(out_dir / "meshes" / f"{obj.slug}.ply", trimesh.exchange.ply.export_ply(obj.mesh))

    intrinsics = PinholeIntrinsics.from_fov(width, height)
    poses = hemisphere_poses(num_views, np.asarray(scene.centre))
    caster = SceneRayCaster(scene)
    for index in track(range(num_views), description="Rendering the synthetic scene", console=CONSOLE):
        view = caster.render(poses[index], intrinsics)
        stem = f"frame_{index:05d}"
        write_bytes_atomic(out_dir / "images" / f"{stem}.png", _png_bytes(view.rgb))
        write_bytes_atomic(out_dir / "depth" / f"{stem}.png", _png_bytes(_depth_millimetres(view.depth)))
        write_bytes_atomic(out_dir / "instances" / f"{stem}.png", _png_bytes(view.instance))

    write_bytes_atomic(out_dir / "transforms.json", _json_bytes(_transforms(intrinsics, poses)))
    write_bytes_atomic(out_dir / "labels.json", _json_bytes(_labels(scene)))
    scene_record = {
        "generator": "o3drf-synth",
        "parameters": parameters,
        "scene_centre": list(scene.centre),
        "camera_distance": CAMERA_DISTANCE,
        "elevation_range_deg": list(ELEVATION_RANGE_DEG),
        "horizontal_fov_deg": HORIZONTAL_FOV_DEG,
        "world_up": [0.0, 0.0, 1.0],
    }
    write_bytes_atomic(out_dir / SCENE_FILE, _json_bytes(scene_record))
    return out_dir
