"""Per-ray lookup of the cached targets: (camera, y, x) -> language embedding, validity, DINO feature.

All images' mask-id maps are flattened into one int32 vector with per-image offsets, and all embedding tables
into one fp16 table, so a batch of rays costs two gathers whatever the image sizes. Pixel coordinates are
rescaled from the camera's resolution to the target map's, so targets made from full-size images serve
downscaled cameras too.
"""

from __future__ import annotations

from typing import List, Optional, Sequence, Tuple

import numpy as np
import torch
from jaxtyping import Float, Int


def _flatten_maps(maps: Sequence[np.ndarray]) -> Tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Concatenate 2D(+channels) maps row-major; return (flat, offsets [N], sizes [N, 2])."""
    sizes = torch.tensor([m.shape[:2] for m in maps], dtype=torch.long).reshape(-1, 2)
    counts = sizes[:, 0] * sizes[:, 1]
    offsets = torch.cumsum(counts, 0) - counts
    flat = torch.cat([torch.from_numpy(np.ascontiguousarray(m)).reshape(-1, *m.shape[2:]) for m in maps])
    return flat, offsets, sizes


def _flat_index(
    indices: Int[torch.Tensor, "R 3"],
    camera_sizes: Int[torch.Tensor, "N 2"],
    offsets: Int[torch.Tensor, "N"],
    sizes: Int[torch.Tensor, "N 2"],
) -> Int[torch.Tensor, "R"]:
    cam, y, x = indices[:, 0], indices[:, 1], indices[:, 2]
    height, width = sizes[cam, 0], sizes[cam, 1]
    ty = torch.clamp((y * height) // camera_sizes[cam, 0], max=height - 1)
    tx = torch.clamp((x * width) // camera_sizes[cam, 1], max=width - 1)
    return offsets[cam] + ty * width + tx


class PixelTargets:
    """Targets of a set of training images, looked up per ray."""

    def __init__(
        self,
        mask_ids: List[np.ndarray],
        tables: List[np.ndarray],
        camera_sizes: Int[torch.Tensor, "N 2"],
        dense: Optional[List[np.ndarray]] = None,
    ) -> None:
        if not (len(mask_ids) == len(tables) == len(camera_sizes)):
            raise ValueError(f"{len(mask_ids)} id maps, {len(tables)} tables for {len(camera_sizes)} cameras")
        if dense is not None and len(dense) != len(mask_ids):
            raise ValueError(f"{len(dense)} dense feature maps for {len(mask_ids)} images")
        dims = {int(t.shape[1]) for t in tables if t.shape[0] > 0}
        if len(dims) > 1:
            raise ValueError(f"embedding tables disagree on the width: {sorted(dims)}")
        self.embedding_dim = dims.pop() if dims else int(tables[0].shape[1]) if tables else 0
        # Local ids -> global rows of one table: -1 (no mask) stays -1.
        counts = np.array([t.shape[0] for t in tables], dtype=np.int64)
        table_offsets = np.cumsum(counts) - counts
        global_maps = [np.where(ids >= 0, ids + off, -1).astype(np.int32) for ids, off in zip(mask_ids, table_offsets)]
        self.ids, self.id_offsets, self.id_sizes = _flatten_maps(global_maps)
        self.table = torch.from_numpy(
            np.concatenate([t.reshape(-1, self.embedding_dim) for t in tables]).astype(np.float16)
        )
        self.camera_sizes = camera_sizes.reshape(-1, 2).long().cpu()
        self.dense: Optional[torch.Tensor] = None
        if dense is not None:
            self.dense, self.dense_offsets, self.dense_sizes = _flatten_maps(
                [d.astype(np.float16) for d in dense]
            )
        self.num_masks = int(counts.sum())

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
    ) -> Tuple[Float[torch.Tensor, "R D"], torch.Tensor, Optional[Float[torch.Tensor, "R C"]]]:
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
