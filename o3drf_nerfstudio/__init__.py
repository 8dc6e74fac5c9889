"""o3drf-nerf: a scale-free, point-wise supervised language field on nerfacto (nerfstudio plugin)."""
