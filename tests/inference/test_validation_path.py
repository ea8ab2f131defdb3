"""Training validation measures the shipped path: the LightningModule's evaluation forward is the depth
engine with the backend that ``rmvsnet depth`` would choose (or the one its ``backend`` forces)."""

from __future__ import annotations

import pytest
import torch
from _engine_agree import assert_winners_agree
from _rigs import ring_rig

from rmvsnet import native
from rmvsnet.geometry import depth_hypotheses
from rmvsnet.inference import infer


@pytest.mark.parametrize("backend", ["torch", "native", "auto"])
def test_eval_forward_is_the_engine(backend):
    if backend == "native" and not native.available():
        pytest.skip(f"native kernels: {native.disabled_reason()}")
    from rmvsnet.lightning.module import RMVSNetModule

    torch.manual_seed(0)
    module = RMVSNetModule(backend=backend, predict_chunk=3).eval()
    images, K, E = (x.float() for x in ring_rig(3, 64, 48, seed=3))
    batch = {"images": images, "K": K, "E": E, "depths": depth_hypotheses(0.8, 3.0, 8).float()}
    got = module(batch)
    want = infer(module.model, images, K, E, batch["depths"], backend=backend, chunk=3)
    assert_winners_agree(got, want, prob_atol=1e-6, min_same=1.0, label=f"validation forward, {backend}")
    # the same call, not merely the same numbers: a model that is not in eval mode would be refused by the
    # engine; in training mode the module falls back to the model's own streaming infer
    module.train()
    assert set(module(batch)) == {"depth", "prob", "index"}
