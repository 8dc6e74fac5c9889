"""What our dataparsers share with nerfstudio's own: orient, centre and scale the poses, split train/eval.

The recorded ``(transform, scale)`` follows nerfstudio's convention (``x_dp = scale * (T @ [x; 1])``) so that
``dataparser_transforms.json`` can be undone by ``o3drf_eval.frames.to_original_frame`` and by nerfstudio's
``transform_poses_to_original_space``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np
import torch
from jaxtyping import Float, Int

from nerfstudio.cameras import camera_utils
from nerfstudio.data.utils.dataparsers_utils import get_train_eval_split_all, get_train_eval_split_interval

OrientationMethod = Literal["pca", "up", "vertical", "none"]
CenterMethod = Literal["poses", "focus", "none"]


@dataclass(frozen=True)
class NormalisedPoses:
    camera_to_world: Float[torch.Tensor, "N 3 4"]
    transform: Float[torch.Tensor, "3 4"]
    scale: float


def normalise_poses(
    camera_to_world: Float[np.ndarray, "N 4 4"],
    orientation_method: OrientationMethod,
    center_method: CenterMethod,
    auto_scale_poses: bool,
    scale_factor: float,
) -> NormalisedPoses:
    """nerfstudio's ``auto_orient_and_center_poses``, then the scale that fits the camera centres in [-1, 1]
    (``auto_scale_poses``) times ``scale_factor``, exactly as its nerfstudio-format parser does."""
    poses = torch.from_numpy(np.asarray(camera_to_world, dtype=np.float32))
    poses, transform = camera_utils.auto_orient_and_center_poses(
        poses, method=orientation_method, center_method=center_method
    )
    scale = 1.0
    if auto_scale_poses:
        largest = float(torch.max(torch.abs(poses[:, :3, 3])))
        # A single camera at the centre has nothing to scale by.
        if largest > 0.0:
            scale /= largest
    scale *= scale_factor
    poses[:, :3, 3] *= scale
    return NormalisedPoses(camera_to_world=poses[:, :3, :4], transform=transform, scale=scale)


def split_indices(
    num_frames: int, eval_mode: Literal["interval", "all"], eval_interval: int
) -> tuple[Int[np.ndarray, " T"], Int[np.ndarray, " E"]]:
    """Every ``eval_interval``-th frame for eval and the rest for training, or all frames for both."""
    placeholders = list(range(num_frames))
    if eval_mode == "all":
        return get_train_eval_split_all(placeholders)
    if eval_mode == "interval":
        if eval_interval < 2:
            raise ValueError(f"eval_interval must be >= 2 (every n-th frame is held out), got {eval_interval}")
        return get_train_eval_split_interval(placeholders, eval_interval)
    raise ValueError(f"unknown eval_mode {eval_mode!r}")


def select_split(train: np.ndarray, evaluation: np.ndarray, split: str) -> Int[np.ndarray, " K"]:
    if split == "train":
        chosen = train
    elif split in ("val", "test"):
        chosen = evaluation
    else:
        raise ValueError(f"unknown dataparser split {split!r} (train, val or test)")
    if len(chosen) == 0:
        raise ValueError(f"the {split} split is empty; use more frames or another eval mode")
    return np.asarray(chosen, dtype=np.int64)
