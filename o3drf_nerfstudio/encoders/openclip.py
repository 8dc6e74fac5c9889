"""OpenCLIP as the image-text encoder: masked square crops -> CLIP image embeddings, text -> CLIP text embeddings.

Weights come from ``checkpoint`` or from the caches open_clip itself fills (the Hugging Face hub cache for hub
tags, ``~/.cache/clip`` for URL tags), looked up without any network access; nothing here downloads.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import open_clip
import torch
import torch.nn.functional as F
from huggingface_hub import constants as hf_constants
from huggingface_hub import try_to_load_from_cache
from jaxtyping import Float, UInt8
from nerfstudio.configs.base_config import InstantiateConfig
from PIL import Image

from o3drf_nerfstudio.encoders.base import (
    ImageTextEncoder,
    NamedByTarget,
    Segmentation,
    weights_fingerprint,
    weights_missing_error,
)
from o3drf_nerfstudio.targets.crops import masked_square_crops

RANDOM_WEIGHTS_SEED = 0
"""Random weights are seeded so that two encoders built alike agree (and share cache entries)."""
HF_CACHE_DIR = Path(hf_constants.HF_HUB_CACHE)
URL_CACHE_DIR = Path("~/.cache/clip").expanduser()
# open_clip's names for the weights file of a hub repo whose tag names no file (open_clip/constants.py).
HF_WEIGHT_FILES = ("open_clip_model.safetensors", "open_clip_pytorch_model.bin")
RESAMPLING = {"bicubic": Image.Resampling.BICUBIC, "bilinear": Image.Resampling.BILINEAR}


@dataclass
class OpenCLIPEncoderConfig(NamedByTarget, InstantiateConfig):
    """OpenCLIP image-text encoder (the paper and LERF: ViT-B/16 trained on LAION-2B)."""

    _target: type = field(default_factory=lambda: OpenCLIPEncoder)
    model_name: str = "ViT-B-16"
    """open_clip architecture name (``open_clip.list_models()``)."""
    pretrained: str = "laion2b_s34b_b88k"
    """open_clip pretrained tag: which weights to find in the local cache, and the image normalisation."""
    checkpoint: Path | None = None
    """A local weights file; overrides the cache lookup of ``pretrained``."""
    random_weights: bool = False
    """Seeded random weights: for tests and benchmarks only (embeddings carry no meaning)."""
    batch_size: int = 64
    """Crops encoded per forward pass."""

    def cache_settings(self) -> dict[str, Any]:
        return openclip_settings(self)

    def weights_file(self) -> Path | None:
        """An explicit checkpoint is identified by its content; cached weights by their pretrained tag."""
        if self.random_weights or self.checkpoint is None:
            return None
        return Path(self.checkpoint).expanduser()

    def check_weights(self) -> None:
        model_config(self.model_name)
        if not self.random_weights:
            resolve_openclip_weights(self.model_name, self.pretrained, self.checkpoint)


def model_config(model_name: str) -> dict[str, Any]:
    """open_clip's architecture config of ``model_name``; ValueError naming the choices if it has none."""
    config = open_clip.get_model_config(model_name)
    if config is None:
        raise ValueError(f"Unknown OpenCLIP model '{model_name}' (see open_clip.list_models())")
    return config


def openclip_settings(config: OpenCLIPEncoderConfig) -> dict[str, Any]:
    """What determines the embeddings besides an explicit checkpoint's content, from open_clip's registries alone
    (no model is built). The checkpoint's path is not one of them."""
    architecture = model_config(config.model_name)
    pretrained_cfg = open_clip.get_pretrained_cfg(config.model_name, config.pretrained)
    image_size = architecture["vision_cfg"]["image_size"]
    return {
        "model_name": config.model_name,
        "pretrained": config.pretrained,
        "random_weights": config.random_weights,
        "crop": "tight_square_black_background",
        "input_size": list(image_size) if isinstance(image_size, (tuple, list)) else [image_size, image_size],
        "interpolation": pretrained_cfg.get("interpolation", "bicubic"),
        # OpenAI's weights were trained with QuickGELU; open_clip only warns when the architecture lacks it.
        "quick_gelu": bool(pretrained_cfg.get("quick_gelu", False) or architecture.get("quick_gelu", False)),
    }


def resolve_openclip_weights(
    model_name: str,
    pretrained: str,
    checkpoint: Path | None = None,
    hf_cache_dir: Path | None = None,
    url_cache_dir: Path | None = None,
) -> Path:
    """The weights file on disk for ``model_name``/``pretrained``; FileNotFoundError naming it if absent."""
    what = f"OpenCLIP {model_name} ({pretrained})"
    fill_cache = (
        f"python -c \"import open_clip; open_clip.create_model('{model_name}', pretrained='{pretrained}')\" "
        "on a machine with network access, then copy its cache folder here"
    )
    if checkpoint is not None:
        checkpoint = Path(checkpoint).expanduser()
        if checkpoint.is_file():
            return checkpoint
        raise weights_missing_error(what, checkpoint, fill_cache)
    pretrained_cfg = open_clip.get_pretrained_cfg(model_name, pretrained)
    if not pretrained_cfg:
        raise ValueError(
            f"open_clip knows no pretrained tag '{pretrained}' for {model_name}; known tags: "
            f"{open_clip.list_pretrained_tags_by_model(model_name)}. Or give checkpoint= a local file."
        )
    hf_cache_dir = Path(hf_cache_dir or HF_CACHE_DIR)
    url_cache_dir = Path(url_cache_dir or URL_CACHE_DIR)
    missing: list[tuple[Path, str, Path]] = []  # (where the file is expected, its source, its cache folder)
    if pretrained_cfg.get("hf_hub"):
        repo_id, filename = os.path.split(pretrained_cfg["hf_hub"])
        filenames = (filename,) if filename else HF_WEIGHT_FILES
        for name in filenames:
            cached = try_to_load_from_cache(repo_id, name, cache_dir=hf_cache_dir)
            if isinstance(cached, str):
                return Path(cached)
        snapshot = hf_cache_dir / f"models--{repo_id.replace('/', '--')}" / "snapshots" / "<revision>"
        for name in filenames:
            missing.append((snapshot / name, f"https://huggingface.co/{repo_id}/resolve/main/{name}", hf_cache_dir))
    if pretrained_cfg.get("url"):
        cached_file = url_cache_dir / os.path.basename(pretrained_cfg["url"])
        if cached_file.is_file():
            return cached_file
        missing.append((cached_file, pretrained_cfg["url"], url_cache_dir))
    expected, source, folder = missing[0]
    raise weights_missing_error(what, expected, f"{fill_cache} ({folder}), or download {source}")


def clip_input(
    crop: UInt8[np.ndarray, "S S 3"],
    size: tuple[int, int],
    mean: Sequence[float],
    std: Sequence[float],
    interpolation: str = "bicubic",
) -> Float[torch.Tensor, "3 h w"]:
    """A square crop resized to the model's input (CLIP's resize + centre crop is a plain resize on a
    square) and normalised with the pretrained weights' mean and std."""
    resized = Image.fromarray(crop).resize((size[1], size[0]), RESAMPLING[interpolation])
    pixels = torch.from_numpy(np.asarray(resized, dtype=np.float32) / 255.0).permute(2, 0, 1)
    return (pixels - torch.tensor(mean).view(3, 1, 1)) / torch.tensor(std).view(3, 1, 1)


class OpenCLIPEncoder(ImageTextEncoder):
    """CLIP embeddings of masked object crops and of text, unit-norm float32."""

    def __init__(self, config: OpenCLIPEncoderConfig, device: str = "cpu") -> None:
        self.config = config
        self.device = torch.device(device)
        architecture = model_config(config.model_name)
        text_config = architecture.get("text_cfg", {})
        if text_config.get("hf_tokenizer_name") or text_config.get("hf_model_name"):
            raise ValueError(
                f"OpenCLIP model '{config.model_name}' needs Hugging Face transformers files for its text tower; "
                "choose a model with open_clip's bundled tokenizer (e.g. ViT-B-16)"
            )
        if config.batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {config.batch_size}")
        weights = None
        if not config.random_weights:
            weights = resolve_openclip_weights(config.model_name, config.pretrained, config.checkpoint)
        explicit = config.weights_file()
        self.weights = None if explicit is None else weights_fingerprint(explicit)
        self.settings_without_weights = openclip_settings(config)
        pretrained_cfg = open_clip.get_pretrained_cfg(config.model_name, config.pretrained)
        self.quick_gelu = bool(self.settings_without_weights["quick_gelu"])
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(RANDOM_WEIGHTS_SEED)
            model = open_clip.create_model(
                config.model_name, pretrained=None, pretrained_hf=False, force_quick_gelu=self.quick_gelu
            )
        if weights is not None:
            open_clip.load_checkpoint(model, str(weights))
        self.model = model.eval().to(self.device)
        self.tokenizer = open_clip.get_tokenizer(config.model_name)
        self.embedding_dim = int(architecture["embed_dim"])
        image_size = model.visual.image_size
        self.input_size = tuple(image_size) if isinstance(image_size, (tuple, list)) else (image_size, image_size)
        if list(self.input_size) != self.settings_without_weights["input_size"]:
            raise RuntimeError(  # the cache key would misdescribe the crops' size
                f"open_clip built {config.model_name} for {self.input_size} px inputs, its config says "
                f"{self.settings_without_weights['input_size']}"
            )
        self.mean = tuple(pretrained_cfg.get("mean", open_clip.OPENAI_DATASET_MEAN))
        self.std = tuple(pretrained_cfg.get("std", open_clip.OPENAI_DATASET_STD))
        self.interpolation = self.settings_without_weights["interpolation"]
        if self.interpolation not in RESAMPLING:
            raise ValueError(f"unsupported CLIP resize interpolation '{self.interpolation}'")

    def settings(self) -> dict[str, Any]:
        return {**self.settings_without_weights, "weights": self.weights}

    @torch.no_grad()
    def encode_text(self, texts: Sequence[str]) -> Float[torch.Tensor, "N D"]:
        if len(texts) == 0:
            return torch.zeros((0, self.embedding_dim), device=self.device)
        tokens = self.tokenizer(list(texts)).to(self.device)
        return F.normalize(self.model.encode_text(tokens).float(), dim=-1)

    @torch.no_grad()
    def encode_images(self, crops: Sequence[UInt8[np.ndarray, "S S 3"]]) -> Float[torch.Tensor, "M D"]:
        """Unit-norm embeddings of square uint8 crops, ``batch_size`` at a time."""
        embeddings = [torch.zeros((0, self.embedding_dim), device=self.device)]
        for start in range(0, len(crops), self.config.batch_size):
            batch = torch.stack(
                [
                    clip_input(crop, self.input_size, self.mean, self.std, self.interpolation)
                    for crop in crops[start : start + self.config.batch_size]
                ]
            ).to(self.device)
            embeddings.append(F.normalize(self.model.encode_image(batch).float(), dim=-1))
        return torch.cat(embeddings)

    def encode_regions(
        self, image: UInt8[np.ndarray, "H W 3"], segmentation: Segmentation
    ) -> Float[torch.Tensor, "M D"]:
        return self.encode_images(masked_square_crops(image, segmentation.masks))
