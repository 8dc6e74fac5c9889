"""feature_render_mode (issue 5): the exact span and PCA coefficients against the exact 512-d-style render.

One splat is initialised and baked from a tiny trained NeRF (float32 storage so the comparison is not blurred by
fp16 rounding); the other modes are that checkpoint loaded with another mode, which also checks that switching
modes needs no NeRF.
"""

from __future__ import annotations

import dataclasses

import pytest
import torch

import o3drf_splat.model as splat_model
from o3drf_nerfstudio.queries import is_relevancy_output
from o3drf_nerfstudio.queries import relevancy_maps as relevancy_maps_of
from o3drf_splat.language_features import MODE_CODES
from tests.splat_helpers import EMBEDDING_DIM, tiny_splat_config, train_tiny_nerf

QUERIES = ["floor", "red box", "blue sphere", "green cylinder"]
LANGUAGE_RANK = 16 + 1
"""The tiny language head: hidden width 16 plus the bias column."""


@pytest.fixture(scope="module")
def nerf_config(tmp_path_factory):
    return train_tiny_nerf(tmp_path_factory.mktemp("modes_nerf"))


@pytest.fixture(scope="module")
def baked_exact(nerf_config, tmp_path_factory):
    """An exact-mode splat baked in float32, built the way ns-train builds it."""
    config = tiny_splat_config(nerf_config, tmp_path_factory.mktemp("modes_out"), baked_dtype="float32", feature_render_mode="exact")
    torch.manual_seed(0)
    pipeline = config.pipeline.setup(device="cpu", test_mode="val")
    pipeline.eval()
    return config, pipeline


def model_with_mode(baked_exact, **overrides):
    """The baked checkpoint loaded into a model configured with ``overrides`` (no NeRF given)."""
    config, pipeline = baked_exact
    model_config = dataclasses.replace(config.pipeline.model, **overrides)
    dataset = pipeline.datamanager.train_dataset
    model = model_config.setup(scene_box=dataset.scene_box, num_train_data=len(dataset), metadata=dataset.metadata,
                               device="cpu")  # fmt: skip
    model.load_state_dict(pipeline.model.state_dict())
    model.set_text_encoder_factory(pipeline.model.texts.encoder_factory)
    model.eval()
    return model


def relevancy_maps(model, cameras) -> torch.Tensor:
    """[views, Q, H, W] relevancy maps of all QUERIES at once."""
    model.set_queries(QUERIES)
    try:
        maps = []
        for index in range(len(cameras)):
            outputs = model.get_outputs_for_camera(cameras[index : index + 1])
            maps.append(relevancy_maps_of(outputs, QUERIES))
    finally:
        model.set_queries([])
    return torch.stack(maps)


@pytest.fixture(scope="module")
def cameras(baked_exact):
    return baked_exact[1].datamanager.train_dataset.cameras[:3]


@pytest.fixture(scope="module")
def exact_maps(baked_exact, cameras):
    return relevancy_maps(baked_exact[1].model, cameras)


def test_exact_maps_are_not_trivial(exact_maps):
    assert exact_maps.shape == (3, len(QUERIES), 24, 32)
    assert float(exact_maps.max() - exact_maps.min()) > 0.05  # the comparisons below compare something


def test_subspace_has_the_rank_of_the_language_head_and_the_exact_relevancy(baked_exact, cameras, exact_maps):
    model = model_with_mode(baked_exact, feature_render_mode="subspace")
    assert model.feature_basis.shape == (EMBEDDING_DIM, LANGUAGE_RANK)
    assert model.render_channels().shape[1] == LANGUAGE_RANK
    assert int(model.feature_mode) == MODE_CODES["subspace"]
    assert torch.allclose(model.feature_basis.T @ model.feature_basis, torch.eye(LANGUAGE_RANK), atol=1e-5)
    assert float((relevancy_maps(model, cameras) - exact_maps).abs().max()) <= 1e-4


def test_pca_at_the_rank_is_exact(baked_exact, cameras, exact_maps):
    model = model_with_mode(baked_exact, feature_render_mode="pca", pca_components=LANGUAGE_RANK)
    assert model.feature_basis.shape == (EMBEDDING_DIM, LANGUAGE_RANK)
    assert float((relevancy_maps(model, cameras) - exact_maps).abs().max()) <= 1e-4


def test_pca_error_decreases_with_k(baked_exact, cameras, exact_maps):
    errors = []
    for k in (1, 2, 3, LANGUAGE_RANK):
        maps = relevancy_maps(model_with_mode(baked_exact, feature_render_mode="pca", pca_components=k), cameras)
        errors.append(float((maps - exact_maps).abs().mean()))
    # The 4-step NeRF's features are nearly alike, so one direction already explains most of them; still an error.
    assert errors[0] > 1e-4
    assert errors[0] > errors[1] > errors[2] > errors[3], errors
    assert errors[-1] <= 1e-6


def test_fp16_storage_stays_within_the_issue_target(baked_exact, cameras, exact_maps):
    model = model_with_mode(baked_exact, feature_render_mode="subspace", baked_dtype="float16")
    assert model.baked_language.dtype == torch.float16 and model.feature_coefficients.dtype == torch.float16
    assert float((relevancy_maps(model, cameras) - exact_maps).abs().max()) <= 1e-2


def test_3d_query_uses_the_mode_and_agrees(baked_exact):
    exact = baked_exact[1].model
    subspace = model_with_mode(baked_exact, feature_render_mode="subspace")
    indices = torch.arange(exact.num_points)
    difference = subspace.relevancy_of_gaussians(indices, QUERIES) - exact.relevancy_of_gaussians(indices, QUERIES)
    assert float(difference.abs().max()) <= 1e-4
    coarse = model_with_mode(baked_exact, feature_render_mode="pca", pca_components=1)
    assert float((coarse.relevancy_of_gaussians(indices, QUERIES) - exact.relevancy_of_gaussians(indices, QUERIES))
                 .abs().max()) > 1e-3  # fmt: skip


def test_many_queries_render_the_features_once(baked_exact, cameras, monkeypatch):
    model = model_with_mode(baked_exact, feature_render_mode="subspace")
    calls = []
    original = splat_model.rasterize

    def counting(*args, **kwargs):
        calls.append(kwargs["colors"].shape[-1])
        return original(*args, **kwargs)

    monkeypatch.setattr(splat_model, "rasterize", counting)
    for queries in (QUERIES[:1], QUERIES):
        calls.clear()
        model.set_queries(queries)
        outputs = model.get_outputs_for_camera(cameras[0:1])
        assert sum(is_relevancy_output(name) for name in outputs) == len(queries)
        assert calls.count(LANGUAGE_RANK) == 1  # one language render whatever the number of queries
    model.set_queries([])


def test_missing_features_are_rebaked_from_the_nerf_or_named(baked_exact, nerf_config):
    from o3drf_splat.nerf_source import NeRFSource

    config, pipeline = baked_exact
    state = {k: v for k, v in pipeline.model.state_dict().items() if k != "baked_language"}
    dataset = pipeline.datamanager.train_dataset
    setup = dict(scene_box=dataset.scene_box, num_train_data=len(dataset), metadata=dataset.metadata, device="cpu")
    with pytest.raises(ValueError, match="no baked language features"):
        config.pipeline.model.setup(**setup).load_state_dict(dict(state))
    gone = NeRFSource(nerf_config.parent / "moved" / "config.yml", "cpu")
    with pytest.raises(FileNotFoundError, match="the NeRF to bake them from is gone"):
        config.pipeline.model.setup(nerf_source=gone, **setup).load_state_dict(dict(state))
    rebaked = config.pipeline.model.setup(nerf_source=NeRFSource(nerf_config, "cpu"), **setup)
    rebaked.load_state_dict(dict(state))
    assert torch.allclose(rebaked.baked_language, pipeline.model.baked_language, atol=1e-6)
