"""The dataparser frame of a trained nerfstudio run and the dataset's own (original) frame.

nerfstudio's dataparsers orient, centre and scale the camera poses before training and record what they did
in ``<run>/dataparser_transforms.json`` as ``{"transform": T (3x4), "scale": s}``
(``DataparserOutputs.save_dataparser_transform``). A point ``x`` of the original frame sits at

    x_dp = s * (T[:, :3] @ x + T[:, 3])

in the frame the model was trained in: the transform is applied first, the scale afterwards (the parsers
multiply the translation of the already-transformed poses by ``s``; ``transform_poses_to_original_space``
undoes it by dividing by ``s`` and then applying ``inv([T; 0 0 0 1])``). ``T[:, :3]`` is a rotation for the
built-in orientation methods, but the nerfstudio parser folds an ``applied_transform`` (an axis permutation
with a reflection) into it, so the inverse here is the general matrix inverse, not the transpose.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from jaxtyping import Float

from o3drf_nerfstudio.json_files import read_json_file


def _homogeneous(transform: Float[np.ndarray, "3 4"]) -> Float[np.ndarray, "4 4"]:
    transform = np.asarray(transform, dtype=np.float64)
    if transform.shape != (3, 4):
        raise ValueError(f"a dataparser transform is a 3x4 matrix, got shape {transform.shape}")
    return np.concatenate([transform, np.array([[0.0, 0.0, 0.0, 1.0]])], axis=0)


def _check_scale(scale: float) -> float:
    scale = float(scale)
    if not math.isfinite(scale) or scale <= 0.0:
        raise ValueError(f"a dataparser scale must be a positive finite number, got {scale}")
    return scale


def to_dataparser_frame(
    points: Float[np.ndarray, "N 3"], transform: Float[np.ndarray, "3 4"], scale: float
) -> Float[np.ndarray, "N 3"]:
    """Original dataset frame -> the frame the model was trained in: ``s * (R x + t)``."""
    matrix = _homogeneous(transform)
    points = np.asarray(points, dtype=np.float64)
    return _check_scale(scale) * (points @ matrix[:3, :3].T + matrix[:3, 3])


def to_original_frame(
    points: Float[np.ndarray, "N 3"], transform: Float[np.ndarray, "3 4"], scale: float
) -> Float[np.ndarray, "N 3"]:
    """The frame the model was trained in -> original dataset frame: the exact inverse of ``to_dataparser_frame``."""
    inverse = np.linalg.inv(_homogeneous(transform))
    points = np.asarray(points, dtype=np.float64) / _check_scale(scale)
    return points @ inverse[:3, :3].T + inverse[:3, 3]


@dataclass(frozen=True)
class DataparserTransform:
    """The contents of one run's ``dataparser_transforms.json``."""

    transform: Float[np.ndarray, "3 4"]
    scale: float

    @classmethod
    def load(cls, path: Path) -> "DataparserTransform":
        data = read_json_file(
            path,
            "nerfstudio writes dataparser_transforms.json next to the run's config.yml when training starts; "
            "point at the run folder of a trained model",
        )
        try:
            transform = np.asarray(data["transform"], dtype=np.float64)
            scale = float(data["scale"])
        except (KeyError, TypeError, ValueError) as error:
            raise ValueError(
                f"{path} is not a nerfstudio dataparser_transforms.json "
                f'({{"transform": 3x4 list, "scale": number}}): {error}'
            ) from error
        _homogeneous(transform)
        return cls(transform=transform, scale=_check_scale(scale))

    def to_original(self, points: Float[np.ndarray, "N 3"]) -> Float[np.ndarray, "N 3"]:
        return to_original_frame(points, self.transform, self.scale)

    def to_dataparser(self, points: Float[np.ndarray, "N 3"]) -> Float[np.ndarray, "N 3"]:
        return to_dataparser_frame(points, self.transform, self.scale)

    def camera_to_original(self, camera_to_world: Float[np.ndarray, "3 4"]) -> Float[np.ndarray, "3 4"]:
        """A camera-to-world matrix of the model's frame in the original frame: the centre maps as a point, the
        axes turn back by the transform's rotation (nerfstudio's dataparsers left-multiply the poses by it and
        scale the centres only, so the axes keep unit length)."""
        camera_to_world = np.asarray(camera_to_world, dtype=np.float64)
        rotation = np.linalg.inv(_homogeneous(self.transform))[:3, :3]
        centre = self.to_original(camera_to_world[None, :3, 3])[0]
        return np.concatenate([rotation @ camera_to_world[:3, :3], centre[:, None]], axis=1)
