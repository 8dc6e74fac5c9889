"""A procedural tabletop scene with exact ground truth (meshes, depth, instance masks), rendered by ray casting
into a nerfstudio dataset: the offline stand-in for a captured scene (``o3drf-synth``, ``generate_scene``)."""

from o3drf_eval.synthetic.dataset import generate_scene

__all__ = ["generate_scene"]
