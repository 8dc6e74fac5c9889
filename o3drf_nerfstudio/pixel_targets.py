"""Per-ray lookup of the cached targets: (camera, y, x) -> language embedding, validity, DINO feature.

All images' mask-id maps are flattened into one int32 vector with per-image offsets, and all embedding tables
into one fp16 table, so a batch of rays costs two gathers whatever the image sizes. Pixel coordinates are
rescaled from the camera's resolution to the target map's, so targets made from full-size images serve
downscaled cameras too.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch
from jaxtyping import Float, Int

from o3drf_nerfstudio.targets.builder import concat_tables
from o3drf_nerfstudio.targets.cache import ImageTargets


def _flatten_maps(maps: Sequence[np.ndarray]) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Concatenate 2D(+channels) maps row-major; return (flat, offsets [N], sizes [N, 2])."""
    sizes = torch.tensor([m.shape[:2] for m in maps], dtype=torch.long).reshape(-1, 2)
    counts = sizes[:, 0] * sizes[:, 1]
    offsets = torch.cumsum(counts, 0) - counts
    flat = torch.cat([torch.from_numpy(np.ascontiguousarray(m)).reshape(-1, *m.shape[2:]) for m in maps])
    return flat, offsets, sizes


def _flat_index(
    indices: Int[torch.Tensor, "R 3"],
    camera_sizes: Int[torch.Tensor, "N 2"],
    offsets: Int[torch.Tensor, " N"],
    sizes: Int[torch.Tensor, "N 2"],
) -> Int[torch.Tensor, " R"]:
    cam, y, x = indices[:, 0], indices[:, 1], indices[:, 2]
    height, width = sizes[cam, 0], sizes[cam, 1]
    ty = torch.clamp((y * height) // camera_sizes[cam, 0], max=height - 1)
    tx = torch.clamp((x * width) // camera_sizes[cam, 1], max=width - 1)
    return offsets[cam] + ty * width + tx


class PixelTargets:
    """Targets of a set of training images, looked up per ray."""

    def __init__(
        self,
        image_targets: Sequence[ImageTargets],
        camera_sizes: Int[torch.Tensor, "N 2"],
        dense: Sequence[np.ndarray] | None = None,
    ) -> None:
        if len(image_targets) != len(camera_sizes):
            raise ValueError(f"targets of {len(image_targets)} images for {len(camera_sizes)} cameras")
        if dense is not None and len(dense) != len(image_targets):
            raise ValueError(f"{len(dense)} dense feature maps for {len(image_targets)} images")
        table, global_maps = concat_tables(image_targets)
        self.embedding_dim = int(table.shape[1])
        self.num_masks = int(table.shape[0])
        self.table = torch.from_numpy(table)
        self.ids, self.id_offsets, self.id_sizes = _flatten_maps(global_maps)
        self.camera_sizes = camera_sizes.reshape(-1, 2).long().cpu()
        self.dense: torch.Tensor | None = None
        if dense is not None:
            self.dense, self.dense_offsets, self.dense_sizes = _flatten_maps([d.astype(np.float16) for d in dense])

    @property
    def dense_dim(self) -> int:
        return 0 if self.dense is None else int(self.dense.shape[-1])

    def to(self, device: torch.device | str) -> "PixelTargets":
        """The table goes to the device; the (possibly large) id maps stay in host memory."""
        self.table = self.table.to(device)
        if self.dense is not None:
            self.dense = self.dense.to(device)
        return self

    def lookup(
        self, indices: Int[torch.Tensor, "R 3"]
    ) -> tuple[Float[torch.Tensor, "R D"], torch.Tensor, Float[torch.Tensor, "R C"] | None]:
        """(language target float32, valid bool, dense target float32 or None) on the table's device."""
        indices = indices.long().cpu()
        device = self.table.device
        ids = self.ids[_flat_index(indices, self.camera_sizes, self.id_offsets, self.id_sizes)].long()
        valid = ids >= 0
        language = torch.zeros((len(ids), self.embedding_dim), dtype=torch.float32, device=device)
        if bool(valid.any()):
            language[valid.to(device)] = self.table[ids[valid].to(device)].float()
        dense = None
        if self.dense is not None:
            rows = _flat_index(indices, self.camera_sizes, self.dense_offsets, self.dense_sizes)
            dense = self.dense[rows.to(device)].float()
        return language, valid.to(device), dense
