"""The language field: unit-norm output, detached positions, and the bottleneck's exact span."""

import numpy as np
import torch

from o3drf_nerfstudio.language_field import LanguageField


def _field(**kwargs):
    torch.manual_seed(0)
    aabb = torch.tensor([[-1.0, -1.0, -1.0], [1.0, 1.0, 1.0]])
    return LanguageField(
        aabb,
        embedding_dim=48,
        num_levels=4,
        max_res=64,
        log2_hashmap_size=12,
        features_per_level=2,
        hidden_dim=32,
        num_layers=2,
        implementation="torch",
        **kwargs,
    )


def test_outputs_are_unit_norm_and_positions_get_no_gradient():
    field = _field(dino_dim=5)
    # the hash table starts near zero; spread it so the features differ from point to point
    torch.nn.init.uniform_(field.encoding.hash_table, -1, 1)
    points = (torch.rand(64, 3) * 2 - 1).requires_grad_(True)
    out = field(points)
    assert out["language"].shape == (64, 48) and out["dino"].shape == (64, 5)
    assert torch.allclose(out["language"].norm(dim=-1), torch.ones(64), atol=1e-5)
    (out["language"].sum() + out["dino"].sum()).backward()
    assert points.grad is None


def _singular_values(field):
    torch.nn.init.uniform_(field.encoding.hash_table, -1, 1)
    with torch.no_grad():
        features = field(torch.rand(2000, 3) * 2 - 1, with_dino=False)["language"].numpy().astype(np.float64)
    singular = np.linalg.svd(features, compute_uv=False)
    return singular / singular[0]


def test_bottleneck_puts_every_embedding_in_a_bottleneck_plus_one_dimensional_span():
    # normalize(W h + b) with h in R^7: at most 8 independent directions, the 9th singular value is round-off
    narrow = _singular_values(_field(bottleneck_dim=7))
    assert narrow[8] < 1e-5
    # the same field without the bottleneck (h in R^32) spans many more
    wide = _singular_values(_field())
    assert wide[8] > 1e-3
    assert _field(bottleneck_dim=7).final_linear.in_features == 7
