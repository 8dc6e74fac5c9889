"""``ovs3d-data``: nerfstudio dataparser for LLFF-layout scenes, written for 3D-OVS (nerfstudio 1.1.5 has no
LLFF parser).

A 3D-OVS scene holds ``images/``, ``poses_bounds.npy`` and ``segmentations/<k>/<class>.png`` for its labelled
views ``k`` (positions in the sorted image list). By default those labelled views form the eval split and are
kept out of training, as the paper does for every method it re-evaluated.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np
import torch
from nerfstudio.cameras.cameras import Cameras, CameraType
from nerfstudio.data.dataparsers.base_dataparser import DataParser, DataparserOutputs
from nerfstudio.data.scene_box import SceneBox
from nerfstudio.plugins.registry_dataparser import DataParserSpecification
from PIL import Image

from o3drf_nerfstudio.data.llff_format import list_images, read_poses_bounds, segmentation_view_indices
from o3drf_nerfstudio.data.pose_normalisation import PoseNormalisationConfig, select_split, split_indices


@dataclass
class OVS3DDataParserConfig(PoseNormalisationConfig):
    """An LLFF-layout scene folder (``images/``, ``poses_bounds.npy``; 3D-OVS adds ``segmentations/``)."""

    _target: type = field(default_factory=lambda: OVS3DDataParser)
    data: Path = Path("data/3dovs/bed")
    """The scene folder."""
    images_folder: str = "images"
    """Image folder inside the scene (e.g. images_4 for LLFF's downscaled copies); intrinsics follow its size."""
    eval_mode: Literal["segmentations", "interval", "all"] = "segmentations"
    """segmentations: the views with ground-truth masks are the eval split and are not trained on;
    interval: every eval_interval-th view; all: every view in both splits."""
    eval_interval: int = 8
    """With eval_mode interval: views 0, n, 2n, ... are held out."""


@dataclass
class OVS3DDataParser(DataParser):
    config: OVS3DDataParserConfig

    def _split(self, num_images: int, split: str) -> np.ndarray:
        if self.config.eval_mode != "segmentations":
            train, evaluation = split_indices(num_images, self.config.eval_mode, self.config.eval_interval)
            return select_split(train, evaluation, split)
        labelled = segmentation_view_indices(self.config.data)
        if not labelled:
            raise FileNotFoundError(
                f"eval_mode 'segmentations' needs labelled views in {self.config.data / 'segmentations'}/<k>/; "
                "none found (use --eval-mode interval for a scene without them)"
            )
        out_of_range = [k for k in labelled if k >= num_images]
        if out_of_range:
            raise ValueError(
                f"segmentation views {out_of_range} have no image: {self.config.data / self.config.images_folder} "
                f"holds {num_images} images"
            )
        evaluation = np.asarray(labelled, dtype=np.int64)
        train = np.setdiff1d(np.arange(num_images), evaluation)
        return select_split(train, evaluation, split)

    def _generate_dataparser_outputs(self, split: str = "train", **kwargs) -> DataparserOutputs:
        scene = Path(self.config.data)
        if not scene.is_dir():
            raise FileNotFoundError(f"scene folder {scene} not found (expected images/ and poses_bounds.npy in it)")
        images = list_images(scene / self.config.images_folder)
        llff = read_poses_bounds(scene / "poses_bounds.npy")
        if len(images) != len(llff.camera_to_world):
            raise ValueError(
                f"{scene / 'poses_bounds.npy'} has {len(llff.camera_to_world)} poses but "
                f"{scene / self.config.images_folder} holds {len(images)} images"
            )
        with Image.open(images[0]) as first:
            width, height = first.size
        # poses_bounds stores the focal length of the images COLMAP ran on; rescale to the images used here.
        fx = torch.from_numpy(llff.focal * width / llff.width).float()[:, None]
        fy = torch.from_numpy(llff.focal * height / llff.height).float()[:, None]

        poses = self.config.normalise(llff.camera_to_world)
        indices = self._split(len(images), split)
        index_tensor = torch.from_numpy(indices)
        cameras = Cameras(
            camera_to_worlds=poses.camera_to_world[index_tensor],
            fx=fx[index_tensor],
            fy=fy[index_tensor],
            cx=width / 2.0,
            cy=height / 2.0,
            width=width,
            height=height,
            camera_type=CameraType.PERSPECTIVE,
        )
        half = self.config.scene_scale
        return DataparserOutputs(
            image_filenames=[images[i] for i in indices],
            cameras=cameras,
            scene_box=SceneBox(aabb=torch.tensor([[-half] * 3, [half] * 3], dtype=torch.float32)),
            dataparser_transform=poses.transform,
            dataparser_scale=poses.scale,
        )


ovs3d_dataparser = DataParserSpecification(
    config=OVS3DDataParserConfig(),
    description="LLFF-layout scenes (images/, poses_bounds.npy), 3D-OVS labelled views held out for eval",
)
