"""What both o3drf pipelines refuse before they build anything (their shared ``__init__`` checks first)."""

from __future__ import annotations

import pytest
from nerfstudio.data.datamanagers.base_datamanager import VanillaDataManagerConfig

from o3drf_nerfstudio.pipeline import O3DRFPipelineConfig
from o3drf_splat.pipeline import O3DRFSplatPipelineConfig


def test_the_nerf_pipeline_refuses_a_datamanager_that_builds_no_targets():
    config = O3DRFPipelineConfig(datamanager=VanillaDataManagerConfig())
    with pytest.raises(TypeError, match="o3drf-nerf needs an O3DRFDataManagerConfig, got VanillaDataManagerConfig"):
        config.setup(device="cpu", test_mode="val")


def test_the_splat_pipeline_refuses_to_train_without_a_nerf():
    with pytest.raises(ValueError, match="--load-nerf PATH/config.yml"):
        O3DRFSplatPipelineConfig(load_nerf=None).setup(device="cpu", test_mode="val")
