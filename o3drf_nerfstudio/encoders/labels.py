"""Ground-truth label backends for the synthetic scene: stand-ins for SAM and CLIP that need no weights.

These are NOT vision models. ``LabelSegmenter`` reads the instance masks that ``o3drf-synth`` rendered, and
``LabelEncoder`` gives every class name a fixed unit vector (see ``label_vector``), so a region's "image embedding" is exactly the
embedding of its class name's text. With them the whole pipeline (targets, language field, point-wise loss,
relevancy, 3D query, evaluation) runs offline on the synthetic scene, with supervision that is correct by
construction: a failure there is a failure of the pipeline, not of a vision model.

Files (written by ``o3drf-synth``): for an image ``<root>/images/<stem>.png`` the instance map is
``<root>/instances/<stem>.png`` (uint16, 0 = background) and ``<root>/labels.json`` names the ids.
"""

from __future__ import annotations

import hashlib
import json
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence, Tuple, Type

import cv2
import numpy as np
import torch
from jaxtyping import Float, UInt8
from nerfstudio.configs.base_config import InstantiateConfig

from o3drf_nerfstudio.encoders.base import ImageTextEncoder, Segmentation, Segmenter
from o3drf_nerfstudio.relevancy import DEFAULT_CANONICAL_PHRASES

LABELS_FILE = "labels.json"
SCENE_FILE = "scene.json"
INSTANCES_FOLDER = "instances"
PRODUCED_BY = "it is produced by `o3drf-synth --out <root>` (o3drf_eval.synthetic.generate_scene)"


def _sha256_of_file(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def read_class_names(labels_path: Path) -> Dict[int, str]:
    """Instance id -> class name from a ``labels.json``."""
    if not labels_path.is_file():
        raise FileNotFoundError(f"labels file '{labels_path}' not found; {PRODUCED_BY}")
    try:
        classes = json.loads(labels_path.read_text())["classes"]
        return {int(entry["id"]): str(entry["name"]) for entry in classes}
    except (ValueError, KeyError, TypeError) as error:
        raise ValueError(
            f"'{labels_path}' is not a labels file of the form "
            f'{{"classes": [{{"id": 1, "name": "floor", ...}}, ...]}} ({error!r}); {PRODUCED_BY}'
        ) from error


@dataclass
class LabelSegmenterConfig(InstantiateConfig):
    """Ground-truth masks of the synthetic scene (a stand-in for SAM; not a vision model)."""

    _target: Type = field(default_factory=lambda: LabelSegmenter)
    scene_root: Optional[Path] = None
    """The ``o3drf-synth`` output folder. Needed for ``settings()`` (the target-cache key hashes its labels.json
    and scene.json); images segmented must lie in its ``images/`` folder."""


class LabelSegmenter(Segmenter):
    """Reads the rendered instance map of an image and returns one mask per instance id present, with its name.

    A ground-truth stand-in for SAM on synthetic data, not a vision model: the masks are exact, one per object,
    background (id 0) excluded. Masks are ordered by instance id.
    """

    def __init__(self, config: LabelSegmenterConfig, device: str = "cpu") -> None:
        del device  # masks are read from disk; the parameter keeps the constructor common to all backends
        self.config = config

    @staticmethod
    def scene_root_of(image_path: Path) -> Path:
        """``<root>`` of ``<root>/images/<stem>.png`` (also of nerfstudio's downscaled ``<root>/images_2/...``)."""
        return Path(image_path).parent.parent

    @staticmethod
    def instance_path_of(image_path: Path) -> Path:
        image_path = Path(image_path)
        return LabelSegmenter.scene_root_of(image_path) / INSTANCES_FOLDER / f"{image_path.stem}.png"

    def settings(self) -> Dict[str, Any]:
        if self.config.scene_root is None:
            raise ValueError(
                "LabelSegmenterConfig.scene_root is not set: it must name the o3drf-synth scene folder, whose "
                f"{LABELS_FILE} keys the target cache"
            )
        root = Path(self.config.scene_root)
        scene_file = root / SCENE_FILE
        return {
            "scene_root": str(root.resolve()),
            "labels_sha256": _sha256_of_file(self._labels_path(root)),
            # The labels can be the same for two seeds; scene.json records the seed and resolution.
            "scene_sha256": _sha256_of_file(scene_file) if scene_file.is_file() else None,
        }

    @staticmethod
    def _labels_path(root: Path) -> Path:
        path = root / LABELS_FILE
        if not path.is_file():
            raise FileNotFoundError(f"labels file '{path}' not found; {PRODUCED_BY}")
        return path

    def segment(self, image: UInt8[np.ndarray, "H W 3"], image_path: Path) -> Segmentation:
        root = self.scene_root_of(image_path)
        if self.config.scene_root is not None and root.resolve() != Path(self.config.scene_root).resolve():
            raise ValueError(
                f"image '{image_path}' is not in the configured scene '{self.config.scene_root}' "
                f"(expected '{Path(self.config.scene_root) / 'images'}/<stem>.png')"
            )
        instance_path = self.instance_path_of(image_path)
        if not instance_path.is_file():
            raise FileNotFoundError(f"instance map '{instance_path}' not found for image '{image_path}'; {PRODUCED_BY}")
        instance = cv2.imread(str(instance_path), cv2.IMREAD_UNCHANGED)
        if instance is None or instance.ndim != 2 or instance.dtype != np.uint16:
            raise ValueError(
                f"'{instance_path}' is not a single-channel uint16 instance map "
                f"(got {None if instance is None else (instance.dtype, instance.shape)}); {PRODUCED_BY}"
            )
        if instance.shape != image.shape[:2]:
            raise ValueError(
                f"instance map '{instance_path}' is {instance.shape[1]}x{instance.shape[0]} but the image is "
                f"{image.shape[1]}x{image.shape[0]}; the label segmenter needs full-resolution images"
            )
        names = read_class_names(self._labels_path(root))
        ids = [int(i) for i in np.unique(instance) if i != 0]
        unknown = [i for i in ids if i not in names]
        if unknown:
            raise ValueError(f"instance ids {unknown} in '{instance_path}' are not in '{root / LABELS_FILE}'")
        masks = np.stack([instance == i for i in ids]) if ids else np.zeros((0, *instance.shape), dtype=bool)
        return Segmentation(masks=masks, labels=[names[i] for i in ids])


def normalise_class_name(name: str) -> str:
    """The one form of a class name for queries, label vectors and reports: lower case, ``-`` / ``_`` and
    whitespace runs turned into one space, stripped (Replica's ``wall-plug`` and the query "wall plug" are
    one class)."""
    normalised = " ".join(re.sub(r"[-_\s]+", " ", name.lower()).split())
    if not normalised:
        raise ValueError(f"class name {name!r} is empty: give it at least one word")
    return normalised


GENERIC_SEED_NAME = "<o3drf generic direction>"
"""Seeds the direction every label vector shares (not a class name: it has no normalised form)."""
GENERIC_PHRASE_OFFSET = 0.1
"""Generic phrases sit this close to the shared direction (a small own part keeps them distinct)."""


def _seeded_unit(seed_text: str, embedding_dim: int) -> Float[np.ndarray, " D"]:
    """``sha256(seed_text)`` as a big-endian integer seeds ``numpy.random.default_rng``; standard normal, unit norm."""
    digest = hashlib.sha256(seed_text.encode("utf-8")).digest()
    vector = np.random.default_rng(int.from_bytes(digest, "big")).standard_normal(embedding_dim)
    return vector / np.linalg.norm(vector)


def label_vector(
    name: str,
    embedding_dim: int,
    generic_phrases: Sequence[str] = DEFAULT_CANONICAL_PHRASES,
    shared_weight: float = 1.0,
) -> Float[np.ndarray, " D"]:
    """The fixed unit vector of a class name: ``normalize(shared_weight * g + r_name)``.

    ``r_name`` is the name's own direction (``_seeded_unit`` of the normalised name), ``g`` a direction every
    vector shares. Generic phrases (LERF's canonical phrases by default) are ``normalize(g + 0.1 r_name)``: they
    sit at the centre of the label space, close to every object, as generic words do in CLIP. LERF's relevancy
    needs exactly that: an object's embedding must be closer to "object" than to an unrelated object's name.
    With independent random vectors every cosine is ``N(0, 1/D)`` noise, the relevancy of unrelated classes
    scatters around 0.5 and a 0.55 threshold lets whole classes through. With ``shared_weight`` 1 an object
    scores ``sigmoid(10 (1 - 0.70)) ~ 0.95`` for its own name and ``sigmoid(10 (0.5 - 0.70)) ~ 0.12`` for
    another's.
    """
    normalised = normalise_class_name(name)
    own = _seeded_unit(normalised, embedding_dim)
    shared = _seeded_unit(GENERIC_SEED_NAME, embedding_dim)
    generic = {normalise_class_name(p) for p in generic_phrases}
    vector = shared + GENERIC_PHRASE_OFFSET * own if normalised in generic else shared_weight * shared + own
    return vector / np.linalg.norm(vector)


@dataclass
class LabelEncoderConfig(InstantiateConfig):
    """Class name -> fixed unit vector (a stand-in for CLIP; not a vision model)."""

    _target: Type = field(default_factory=lambda: LabelEncoder)
    embedding_dim: int = 512
    """Width of the vectors; the CPU demo may lower it (the own parts must stay nearly orthogonal)."""
    generic_phrases: Tuple[str, ...] = DEFAULT_CANONICAL_PHRASES
    """Texts placed at the centre of the label space (see ``label_vector``): the relevancy's canonical phrases."""
    shared_weight: float = 1.0
    """Weight of the direction all class vectors share."""


class LabelEncoder(ImageTextEncoder):
    """Maps a class name to a fixed unit vector (see ``label_vector``); a region is encoded as its label's vector.

    A ground-truth stand-in for CLIP on synthetic data, not a vision model: text and regions share one exact
    embedding space, so the text query "red box" matches exactly the pixels labelled "red box".
    """

    def __init__(self, config: LabelEncoderConfig, device: str = "cpu") -> None:
        if config.embedding_dim < 1:
            raise ValueError(f"embedding_dim must be >= 1, got {config.embedding_dim}")
        self.config = config
        self.device = device
        self.embedding_dim = config.embedding_dim

    def settings(self) -> Dict[str, Any]:
        return {
            "embedding_dim": self.embedding_dim,
            "scheme": "shared+own/sha256-normalised-name/numpy-default_rng/normal",
            "generic_phrases": sorted(normalise_class_name(p) for p in self.config.generic_phrases),
            "shared_weight": self.config.shared_weight,
        }

    def encode_text(self, texts: Sequence[str]) -> Float[torch.Tensor, "N D"]:
        if isinstance(texts, str):
            raise TypeError("encode_text takes a sequence of strings; wrap a single query in a list")
        vectors = np.stack(
            [label_vector(t, self.embedding_dim, self.config.generic_phrases, self.config.shared_weight) for t in texts]
        ) if len(texts) else np.zeros(
            (0, self.embedding_dim)
        )
        return torch.from_numpy(vectors.astype(np.float32)).to(self.device)

    def encode_regions(
        self, image: UInt8[np.ndarray, "H W 3"], segmentation: Segmentation
    ) -> Float[torch.Tensor, "M D"]:
        labels: Optional[List[str]] = segmentation.labels
        if labels is None:
            raise ValueError(
                "the label encoder needs a ground-truth segmenter such as LabelSegmenter: this Segmentation has no "
                "labels (SAM masks carry none); use a CLIP encoder with SAM"
            )
        return self.encode_text(labels)
