"""Let torch >= 2.6 load nerfstudio 1.1.5 checkpoints.

nerfstudio's exponential-decay scheduler computes learning rates with numpy, so every checkpoint's optimizer
state holds numpy float64 scalars; since torch 2.6 ``torch.load`` defaults to ``weights_only=True`` and refuses
them, which breaks ``ns-viewer``, ``ns-eval`` and nerfstudio's ``eval_setup`` on our own runs. Loading a
config.yml imports this package before the checkpoint is read, so allow-listing the numpy scalar and dtype
constructors here (plain data, no code execution) fixes all of them.
"""

from __future__ import annotations

import numpy as np
import torch


def allow_numpy_scalars_in_checkpoints() -> None:
    add_safe_globals = getattr(torch.serialization, "add_safe_globals", None)
    if add_safe_globals is None:  # torch < 2.4 loads them anyway
        return
    try:  # numpy >= 2 pickles numpy._core.multiarray.scalar, numpy 1.x numpy.core.multiarray.scalar
        from numpy._core.multiarray import scalar
    except ImportError:
        from numpy.core.multiarray import scalar
    dtype_classes = [type(np.dtype(name)) for name in ("float64", "float32", "float16", "int64", "int32", "bool")]
    add_safe_globals([scalar, np.dtype, *dtype_classes])
