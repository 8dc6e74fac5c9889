"""3D-OVS ground-truth masks.

A scene folder holds ``images/`` (LLFF layout), ``segmentations/classes.txt`` (one class name per line, the
text queries) and, per labelled view, ``segmentations/<k>/<class>.png`` with 255 on the class's pixels. The
folder name ``k`` is the view's position in the sorted image list (as the 3D-OVS loader reads it); every class
of ``classes.txt`` has a mask in every labelled view.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from jaxtyping import Bool
from PIL import Image

# The scenes the paper reports (those that reconstruct well), in its table's order.
OVS3D_SCENES = ("bed", "bench", "lawn", "office_desk")
IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".JPG", ".JPEG", ".PNG")
FOREGROUND = 255


@dataclass(frozen=True)
class OVS3DView:
    view_index: int
    image_name: str  # stem of the view's image file
    masks: dict[str, Bool[np.ndarray, "H W"]]


def read_classes(scene_dir: Path) -> list[str]:
    path = Path(scene_dir) / "segmentations" / "classes.txt"
    if not path.is_file():
        raise FileNotFoundError(f"{path} not found (3D-OVS: one class name per line)")
    classes = [line.strip() for line in path.read_text(encoding="utf-8").splitlines() if line.strip()]
    if not classes:
        raise ValueError(f"{path} lists no classes")
    return classes


def read_mask(path: Path) -> Bool[np.ndarray, "H W"]:
    if not path.is_file():
        raise FileNotFoundError(f"mask {path} not found")
    with Image.open(path) as image:
        return np.asarray(image.convert("L")) == FOREGROUND


def read_ovs3d_views(scene_dir: Path, images_folder: str = "images") -> list[OVS3DView]:
    """The labelled views of a scene, each with one mask per class of ``classes.txt``."""
    scene_dir = Path(scene_dir)
    segmentations = scene_dir / "segmentations"
    if not segmentations.is_dir():
        raise FileNotFoundError(f"{segmentations} not found (3D-OVS: segmentations/<view>/<class>.png)")
    classes = read_classes(scene_dir)
    images_dir = scene_dir / images_folder
    if not images_dir.is_dir():
        raise FileNotFoundError(f"{images_dir} not found: the view folders name positions in its sorted image list")
    images = sorted(path for path in images_dir.iterdir() if path.suffix in IMAGE_SUFFIXES)
    folders = sorted((f for f in segmentations.iterdir() if f.is_dir() and f.name.isdigit()), key=lambda f: int(f.name))
    if not folders:
        raise FileNotFoundError(f"no labelled view folders (segmentations/<number>/) in {segmentations}")
    views = []
    for folder in folders:
        index = int(folder.name)
        if index >= len(images):
            raise ValueError(f"{folder} names view {index} but {images_dir} holds {len(images)} images")
        masks = {name: read_mask(folder / f"{name}.png") for name in classes}
        shapes = {mask.shape for mask in masks.values()}
        if len(shapes) != 1:
            raise ValueError(f"the masks in {folder} differ in size: {sorted(shapes)}")
        views.append(OVS3DView(view_index=index, image_name=images[index].stem, masks=masks))
    return views
