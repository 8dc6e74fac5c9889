"""Checks of what a user hands ``ns-train o3drf-nerf``: the dataset folder and its images.

nerfstudio writes the run's ``config.yml`` before it builds the datamanager, and reports a missing folder
with a bare assertion (a missing ``transforms.json`` as an ``open()`` error) only then; a truncated image
surfaces as PIL's ``OSError: image file is truncated`` from a loader thread, with no file name. These checks
run earlier and say what is wrong and what to do.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

from nerfstudio.data.dataparsers.base_dataparser import DataParserConfig
from nerfstudio.data.dataparsers.nerfstudio_dataparser import NerfstudioDataParserConfig
from PIL import UnidentifiedImageError

MAKE_A_DATASET = (
    "ns-process-data turns images or a video into one (it writes transforms.json), o3drf-synth writes the "
    "synthetic scene"
)


class TrainingDataError(FileNotFoundError):
    """The dataset given to o3drf-nerf cannot be what the dataparser reads."""


class TrainingImageError(OSError):
    """A training image that cannot be decoded."""


def _where(path: Path) -> str:
    return "" if path.is_absolute() else f" (relative to the working directory {Path.cwd()})"


def dataparser_default_data(dataparser: DataParserConfig) -> Path | None:
    """The ``data`` a dataparser config has when nobody set it (nerfstudio's: ``Path()``, the working directory)."""
    for config_field in dataclasses.fields(dataparser):
        if config_field.name == "data":
            if config_field.default is not dataclasses.MISSING:
                return config_field.default
            if config_field.default_factory is not dataclasses.MISSING:
                return config_field.default_factory()
    return None


def check_training_data(dataparser: DataParserConfig, data: Path) -> None:
    """TrainingDataError unless ``data`` exists and, for nerfstudio's own format, holds its transforms file."""
    data = Path(data).expanduser()
    if not data.exists():
        raise TrainingDataError(
            f"the dataset '{data}' does not exist{_where(data)}. Train with --data set to a dataset folder: "
            f"{MAKE_A_DATASET}. A trained run's config.yml names its dataset, which must stay where it was for the "
            "viewer and the evaluation tools."
        )
    if not isinstance(dataparser, NerfstudioDataParserConfig):
        return  # Replica, 3D-OVS...: their dataparsers name the files they miss
    if data.is_file():
        if data.suffix != ".json":
            raise TrainingDataError(
                f"the dataset '{data}' is a file but not a .json file: pass --data the dataset folder (the one with "
                "transforms.json) or its transforms .json file."
            )
        return
    if not (data / "transforms.json").is_file():
        raise TrainingDataError(
            f"the dataset folder '{data}'{_where(data)} has no transforms.json, so it is not a nerfstudio dataset: "
            f"{MAKE_A_DATASET}. A Replica (NICE-SLAM) or 3D-OVS scene needs its "
            "dataparser after the other flags: ns-train o3drf-nerf --data <scene> replica-data (or ovs3d-data)."
        )


def unreadable_image_error(path: Path, error: BaseException) -> TrainingImageError:
    """The one message for a training image PIL cannot decode (truncated, not an image, missing)."""
    remove = "or remove its frame from the dataset (from transforms.json for a nerfstudio dataset)"
    if not path.is_file():
        return TrainingImageError(f"training image '{path}' does not exist{_where(path)}: restore it, {remove}.")
    # PIL names the in-memory buffer it was handed, not the file.
    reason = "PIL cannot identify it as an image" if isinstance(error, UnidentifiedImageError) else str(error)
    return TrainingImageError(
        f"cannot read training image '{path}' ({path.stat().st_size} bytes): {type(error).__name__}: {reason}. "
        "The file is damaged or incomplete (an interrupted copy or download, a full disk): copy it again from the "
        f"original capture, {remove}."
    )
