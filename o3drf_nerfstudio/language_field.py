"""The scale-free language field and its DINO head (paper section 3.3).

Unlike LERF's field there is no scale input: one CLIP embedding per 3D point. Positions are detached so the
language and DINO losses cannot move geometry (the same reason LERF detaches them).
"""

from __future__ import annotations

from typing import Literal

import torch
from jaxtyping import Float
from nerfstudio.data.scene_box import SceneBox
from nerfstudio.field_components.encodings import HashEncoding
from nerfstudio.field_components.mlp import MLP
from nerfstudio.field_components.spatial_distortions import SpatialDistortion
from torch import nn


class LanguageField(nn.Module):
    """Hash grid + MLP to a unit-norm embedding of ``embedding_dim``; a DINO head on the same grid features.

    The embedding head ends in an explicit ``nn.Linear`` (``final_linear``): every embedding the field can
    produce is ``normalize(W h + b)``, so it lies in the span of W's columns and b. The splat method uses this
    to render a low-dimensional exact subspace instead of the full embedding. ``bottleneck_dim`` (default: the
    hidden width) is the width of ``h``: 31 makes that span 32-dimensional, one gsplat pass, with no
    approximation.
    """

    def __init__(
        self,
        aabb: Float[torch.Tensor, "2 3"],
        embedding_dim: int,
        dino_dim: int = 0,
        spatial_distortion: SpatialDistortion | None = None,
        num_levels: int = 16,
        base_res: int = 16,
        max_res: int = 512,
        log2_hashmap_size: int = 19,
        features_per_level: int = 4,
        hidden_dim: int = 256,
        num_layers: int = 3,
        dino_hidden_dim: int = 256,
        bottleneck_dim: int = 0,
        implementation: Literal["tcnn", "torch"] = "tcnn",
    ) -> None:
        super().__init__()
        if embedding_dim <= 0:
            raise ValueError(f"embedding_dim must be positive, got {embedding_dim}")
        self.register_buffer("aabb", aabb.clone())
        self.spatial_distortion = spatial_distortion
        self.embedding_dim = embedding_dim
        self.dino_dim = dino_dim
        self.encoding = HashEncoding(
            num_levels=num_levels,
            min_res=base_res,
            max_res=max_res,
            log2_hashmap_size=log2_hashmap_size,
            features_per_level=features_per_level,
            implementation=implementation,
        )
        head_width = bottleneck_dim if bottleneck_dim > 0 else hidden_dim
        self.trunk = MLP(
            in_dim=self.encoding.get_out_dim(),
            num_layers=num_layers,
            layer_width=hidden_dim,
            out_dim=head_width,
            activation=nn.ReLU(),
            out_activation=nn.ReLU(),
            implementation=implementation,
        )
        self.final_linear = nn.Linear(head_width, embedding_dim)
        self.dino_head: MLP | None = None
        if dino_dim > 0:
            self.dino_head = MLP(
                in_dim=self.encoding.get_out_dim(),
                num_layers=2,
                layer_width=dino_hidden_dim,
                out_dim=dino_dim,
                activation=nn.ReLU(),
                out_activation=None,
                implementation=implementation,
            )

    def normalized_positions(self, positions: Float[torch.Tensor, "*batch 3"]) -> Float[torch.Tensor, "*batch 3"]:
        """World positions -> [0, 1]^3 grid coordinates, exactly as nerfacto's field maps them."""
        positions = positions.detach()
        if self.spatial_distortion is not None:
            return (self.spatial_distortion(positions) + 2.0) / 4.0
        return SceneBox.get_normalized_positions(positions, self.aabb)

    def forward(self, positions: Float[torch.Tensor, "*batch 3"], with_dino: bool = True) -> dict[str, torch.Tensor]:
        """``{"language": [*batch, D] unit-norm, "dino": [*batch, C]}`` (dino only when the head exists)."""
        batch_shape = positions.shape[:-1]
        grid = self.encoding(self.normalized_positions(positions).reshape(-1, 3))
        hidden = self.trunk(grid)
        language = nn.functional.normalize(self.final_linear(hidden.float()), dim=-1)
        outputs = {"language": language.reshape(*batch_shape, self.embedding_dim)}
        if with_dino and self.dino_head is not None:
            outputs["dino"] = self.dino_head(grid).float().reshape(*batch_shape, self.dino_dim)
        return outputs

    def hidden_features(self, positions: Float[torch.Tensor, "*batch 3"]) -> Float[torch.Tensor, "*batch H"]:
        """The input of ``final_linear`` (used to compute exact subspace coefficients)."""
        grid = self.encoding(self.normalized_positions(positions).reshape(-1, 3))
        return self.trunk(grid).float().reshape(*positions.shape[:-1], -1)
