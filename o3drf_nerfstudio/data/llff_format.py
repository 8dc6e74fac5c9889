"""LLFF's ``poses_bounds.npy`` (the layout of the 3D-OVS scenes), read without nerfstudio.

Each row holds 17 numbers: a 3x5 matrix in row-major order whose first three columns are the camera-to-world
rotation with LLFF's camera axes [down, right, backwards], the fourth the camera centre and the fifth
``[height, width, focal]`` in pixels of the images COLMAP saw; then the near and far depth bounds. Rows are in
the sorted order of the image file names.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from jaxtyping import Float

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".JPG", ".JPEG", ".PNG")


@dataclass(frozen=True)
class LLFFPoses:
    camera_to_world: Float[np.ndarray, "N 4 4"]  # OpenGL camera axes (x right, y up, z backward)
    height: Float[np.ndarray, " N"]
    width: Float[np.ndarray, " N"]
    focal: Float[np.ndarray, " N"]
    near_far: Float[np.ndarray, "N 2"]


def llff_to_opengl(rotation_llff: Float[np.ndarray, "*batch 3 3"]) -> Float[np.ndarray, "*batch 3 3"]:
    """Columns [down, right, back] -> [right, up, back]."""
    rotation_llff = np.asarray(rotation_llff, dtype=np.float64)
    return np.stack([rotation_llff[..., 1], -rotation_llff[..., 0], rotation_llff[..., 2]], axis=-1)


def read_poses_bounds(path: Path) -> LLFFPoses:
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path} not found: an LLFF scene needs poses_bounds.npy (from imgs2poses.py)")
    data = np.load(path)
    if data.ndim != 2 or data.shape[1] != 17:
        raise ValueError(f"{path}: expected an [N, 17] array (3x5 pose with hwf, near, far), got {data.shape}")
    pose_hwf = data[:, :15].reshape(-1, 3, 5).astype(np.float64)
    camera_to_world = np.tile(np.eye(4), (data.shape[0], 1, 1))
    camera_to_world[:, :3, :3] = llff_to_opengl(pose_hwf[:, :, :3])
    camera_to_world[:, :3, 3] = pose_hwf[:, :, 3]
    return LLFFPoses(
        camera_to_world=camera_to_world,
        height=pose_hwf[:, 0, 4],
        width=pose_hwf[:, 1, 4],
        focal=pose_hwf[:, 2, 4],
        near_far=data[:, 15:17].astype(np.float64),
    )


def list_images(images_dir: Path) -> list[Path]:
    images_dir = Path(images_dir)
    if not images_dir.is_dir():
        raise FileNotFoundError(f"image folder {images_dir} not found")
    images = sorted(path for path in images_dir.iterdir() if path.suffix in IMAGE_SUFFIXES)
    if not images:
        raise FileNotFoundError(f"no images ({', '.join(IMAGE_SUFFIXES[:4])}) in {images_dir}")
    return images


def segmentation_view_indices(scene_dir: Path) -> list[int]:
    """3D-OVS names each labelled view's folder ``segmentations/<k>`` after its position ``k`` in the sorted
    image list; those are the evaluation views."""
    segmentations = Path(scene_dir) / "segmentations"
    if not segmentations.is_dir():
        return []
    return sorted(int(folder.name) for folder in segmentations.iterdir() if folder.is_dir() and folder.name.isdigit())
