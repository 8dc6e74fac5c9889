"""o3drf-nerf: a scale-free, point-wise supervised language field on nerfacto (nerfstudio plugin)."""

from o3drf_nerfstudio.checkpoints import allow_numpy_scalars_in_checkpoints

allow_numpy_scalars_in_checkpoints()
