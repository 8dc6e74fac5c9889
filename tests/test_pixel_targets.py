"""Per-ray target lookup: global ids, rescaled pixel coordinates, images of different sizes."""

import numpy as np
import pytest
import torch

from o3drf_nerfstudio.pixel_targets import PixelTargets
from o3drf_nerfstudio.targets.cache import ImageTargets


def _targets():
    # image 0: 2x2, masks 0 and 1; image 1: 4x2 (H=4, W=2) with one mask and an unmasked row
    ids0 = np.array([[0, 1], [-1, 1]], dtype=np.int32)
    table0 = np.array([[1, 0], [0, 1]], dtype=np.float16)
    ids1 = np.array([[0, 0], [0, 0], [-1, -1], [0, 0]], dtype=np.int32)
    table1 = np.array([[0.6, 0.8]], dtype=np.float16)
    dense0 = np.arange(1 * 1 * 3, dtype=np.float16).reshape(1, 1, 3)
    dense1 = np.arange(2 * 1 * 3, dtype=np.float16).reshape(2, 1, 3) + 10
    # cameras at twice the target resolution for image 0, same resolution for image 1
    sizes = torch.tensor([[4, 4], [4, 2]])
    return PixelTargets([ImageTargets(ids0, table0), ImageTargets(ids1, table1)], sizes, dense=[dense0, dense1])


def test_lookup_rescales_and_offsets():
    targets = _targets()
    indices = torch.tensor([[0, 0, 3], [0, 3, 0], [1, 2, 1], [1, 3, 0], [0, 0, 0]])
    language, valid, dense = targets.lookup(indices)
    # (0,0,3) -> target (0,1): mask 1 -> [0,1]; (0,3,0) -> (1,0): none; (1,2,1): none; (1,3,0): table1 row 0
    assert valid.tolist() == [True, False, False, True, True]
    assert torch.allclose(language[0], torch.tensor([0.0, 1.0]))
    assert torch.count_nonzero(language[1]) == 0
    assert torch.allclose(language[3], torch.tensor([0.6, 0.8]), atol=1e-3)
    assert torch.allclose(language[4], torch.tensor([1.0, 0.0]))
    # dense: image 0 has one cell; image 1 rows 0-1 -> cell 0, rows 2-3 -> cell 1
    assert dense[0].tolist() == [0.0, 1.0, 2.0]
    assert dense[2].tolist() == [13.0, 14.0, 15.0]
    assert targets.num_masks == 3 and targets.dense_dim == 3


def test_images_without_masks_and_mismatched_inputs():
    empty = np.full((2, 2), -1, dtype=np.int32)
    targets = PixelTargets([ImageTargets(empty, np.zeros((0, 5), dtype=np.float16))], torch.tensor([[2, 2]]))
    language, valid, dense = targets.lookup(torch.tensor([[0, 1, 1]]))
    assert not valid.any() and language.shape == (1, 5) and dense is None
    with pytest.raises(ValueError, match="cameras"):
        PixelTargets([ImageTargets(empty, np.zeros((0, 5), dtype=np.float16))], torch.tensor([[2, 2], [2, 2]]))
