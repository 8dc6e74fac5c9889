"""The types a 3D query passes between the models, the exporter and the evaluators (neither method owns them)."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from jaxtyping import Float, Int


@dataclass
class SurfacePoints:
    """Candidate or segmented points of a 3D query: NeRF surface points, or a splat's Gaussian centres."""

    points: Float[torch.Tensor, "N 3"]
    """Dataparser-frame positions."""
    colors: Float[torch.Tensor, "N 3"]
    """RGB in [0, 1] (the NeRF's rendered colour, the Gaussian's base colour)."""
    origins: Float[torch.Tensor, "N 3"]
    """The camera centre each point was seen from (orients normals for meshing)."""
    indices: Int[torch.Tensor, " N"] | None = None
    """o3drf-splat: the Gaussian each point is the centre of (None for NeRF surface points)."""

    def __len__(self) -> int:
        return int(self.points.shape[0])

    def select(self, keep: torch.Tensor) -> SurfacePoints:
        """The points where ``keep`` (a mask or indices) holds."""
        indices = None if self.indices is None else self.indices[keep]
        return SurfacePoints(self.points[keep], self.colors[keep], self.origins[keep], indices)
