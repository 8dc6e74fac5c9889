"""o3drf-splat: frozen-position splatfacto initialised from a trained o3drf-nerf, with baked language features."""
