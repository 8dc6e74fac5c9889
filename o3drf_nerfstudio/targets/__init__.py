"""Scale-free supervision targets: per-mask crops, the pixel -> mask assignment, and their on-disk cache."""

from o3drf_nerfstudio.targets.assign import OVERLAP_POLICIES, assign_mask_ids, masks_without_pixels
from o3drf_nerfstudio.targets.builder import build_dense_targets, build_image_targets, concat_tables
from o3drf_nerfstudio.targets.cache import DenseTargets, ImageTargets
from o3drf_nerfstudio.targets.crops import masked_square_crops, tight_crop

__all__ = [
    "OVERLAP_POLICIES",
    "DenseTargets",
    "ImageTargets",
    "assign_mask_ids",
    "build_dense_targets",
    "build_image_targets",
    "concat_tables",
    "masked_square_crops",
    "masks_without_pixels",
    "tight_crop",
]
