import math

import numpy as np
import pytest
import torch
from _cameras import look_at

torch.set_num_threads(max(1, min(2, torch.get_num_threads())))


@pytest.fixture
def two_cameras():
    """A reference and a source camera (float64 tensors) looking at the origin from ~5 units."""
    K = torch.tensor([[60.0, 0, 31.5], [0, 58.0, 23.5], [0, 0, 1]], dtype=torch.float64)
    E_ref = torch.from_numpy(look_at([0.3, -0.2, -5.0], [0, 0, 0]))
    E_src = torch.from_numpy(look_at([1.2, 0.3, -4.6], [0.1, 0, 0]))
    return K[None], E_ref[None], K[None].clone(), E_src[None]


def rng(seed=0):
    return np.random.default_rng(seed)


__all__ = ["look_at", "math"]
