"""``replica-data``: nerfstudio dataparser for the NICE-SLAM release of Replica (see ``replica_format``).

``ns-train o3drf-nerf replica-data --data Replica/office0`` trains on 200 evenly spaced frames (as OpenNeRF
does) with every 8th of them held out for evaluation. The poses are only centred and scaled by default: the
release's world frame is already gravity-aligned (z up), so keeping its axes makes the trained scene and the
ground-truth mesh differ by a translation and a scale alone.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal, Optional, Type

import torch
from PIL import Image

from nerfstudio.cameras.cameras import Cameras, CameraType
from nerfstudio.data.dataparsers.base_dataparser import DataParser, DataParserConfig, DataparserOutputs
from nerfstudio.data.scene_box import SceneBox
from nerfstudio.plugins.registry_dataparser import DataParserSpecification
from nerfstudio.utils.rich_utils import CONSOLE
from o3drf_nerfstudio.data.pose_normalisation import (
    CenterMethod,
    OrientationMethod,
    normalise_poses,
    select_split,
    split_indices,
)
from o3drf_nerfstudio.data.replica_format import (
    DEFAULT_REPLICA_CAMERA,
    ReplicaCamera,
    evenly_spaced_indices,
    find_cam_params,
    list_frames,
    opencv_to_opengl,
    read_cam_params,
    read_trajectory,
)


@dataclass
class ReplicaDataParserConfig(DataParserConfig):
    """A scene folder of the NICE-SLAM Replica release (``results/``, ``traj.txt``)."""

    _target: Type = field(default_factory=lambda: ReplicaDataParser)
    data: Path = Path("data/Replica/office0")
    """Scene folder holding results/frame*.jpg, results/depth*.png and traj.txt."""
    cam_params: Optional[Path] = None
    """cam_params.json to use; by default <data>/cam_params.json, then <data>/../cam_params.json, then the
    release's camera (1200x680, fx = fy = 600, cx = 599.5, cy = 339.5, depth scale 6553.5)."""
    num_frames: int = 200
    """Evenly spaced frames to use out of the sequence (0 = all)."""
    eval_mode: Literal["interval", "all"] = "interval"
    """interval: every eval_interval-th of the chosen frames is held out; all: every frame in both splits."""
    eval_interval: int = 8
    """With eval_mode interval: frames 0, n, 2n, ... of the chosen ones are held out."""
    orientation_method: OrientationMethod = "none"
    """nerfstudio's orientation methods; the release is already z-up, hence none."""
    center_method: CenterMethod = "poses"
    auto_scale_poses: bool = True
    """Scale the camera centres into [-1, 1]."""
    scale_factor: float = 1.0
    """Extra scale on top of the automatic one."""
    scene_scale: float = 1.0
    """Half side of the scene box in the dataparser frame."""
    load_depth: bool = True
    """Pass results/depth*.png on (read by depth-supervised models; ignored by the others)."""


@dataclass
class ReplicaDataParser(DataParser):
    config: ReplicaDataParserConfig

    def _camera(self) -> ReplicaCamera:
        path = self.config.cam_params if self.config.cam_params is not None else find_cam_params(self.config.data)
        if path is None:
            CONSOLE.log(
                f"[yellow]No cam_params.json in {self.config.data} or its parent: using the release's camera "
                f"({DEFAULT_REPLICA_CAMERA.width}x{DEFAULT_REPLICA_CAMERA.height}, fx = {DEFAULT_REPLICA_CAMERA.fx})"
            )
            return DEFAULT_REPLICA_CAMERA
        return read_cam_params(path)

    def _generate_dataparser_outputs(self, split: str = "train", **kwargs) -> DataparserOutputs:
        scene = Path(self.config.data)
        if not scene.is_dir():
            raise FileNotFoundError(f"Replica scene folder {scene} not found (expected results/ and traj.txt in it)")
        camera = self._camera()
        frames = list_frames(scene)
        trajectory = read_trajectory(scene / "traj.txt")
        if int(frames.indices.max()) >= len(trajectory):
            raise ValueError(
                f"{scene / 'traj.txt'} has {len(trajectory)} poses but results/ holds frame number "
                f"{int(frames.indices.max())}; each frame needs the pose on its line"
            )
        with Image.open(frames.images[0]) as first:
            if first.size != (camera.width, camera.height):
                raise ValueError(
                    f"{frames.images[0]} is {first.size[0]}x{first.size[1]} but the camera parameters say "
                    f"{camera.width}x{camera.height}; pass the matching cam_params.json with --cam-params"
                )

        chosen = evenly_spaced_indices(len(frames.images), self.config.num_frames)
        image_filenames = [frames.images[i] for i in chosen]
        depth_filenames = [frames.depths[i] for i in chosen] if frames.depths and self.config.load_depth else None
        poses = normalise_poses(
            opencv_to_opengl(trajectory[frames.indices[chosen]]),
            orientation_method=self.config.orientation_method,
            center_method=self.config.center_method,
            auto_scale_poses=self.config.auto_scale_poses,
            scale_factor=self.config.scale_factor,
        )

        train, evaluation = split_indices(len(chosen), self.config.eval_mode, self.config.eval_interval)
        indices = select_split(train, evaluation, split)
        index_tensor = torch.from_numpy(indices)

        cameras = Cameras(
            camera_to_worlds=poses.camera_to_world[index_tensor],
            fx=camera.fx,
            fy=camera.fy,
            cx=camera.cx,
            cy=camera.cy,
            width=camera.width,
            height=camera.height,
            camera_type=CameraType.PERSPECTIVE,
        )
        half = self.config.scene_scale
        metadata = {}
        if depth_filenames is not None:
            metadata = {
                "depth_filenames": [depth_filenames[i] for i in indices],
                "depth_unit_scale_factor": 1.0 / camera.depth_scale,
            }
        return DataparserOutputs(
            image_filenames=[image_filenames[i] for i in indices],
            cameras=cameras,
            scene_box=SceneBox(aabb=torch.tensor([[-half] * 3, [half] * 3], dtype=torch.float32)),
            dataparser_transform=poses.transform,
            dataparser_scale=poses.scale,
            metadata=metadata,
        )


replica_dataparser = DataParserSpecification(
    config=ReplicaDataParserConfig(),
    description="Replica, NICE-SLAM release (results/frame*.jpg, depth*.png, traj.txt, cam_params.json)",
)
