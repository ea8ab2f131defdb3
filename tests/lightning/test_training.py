"""Training: a few steps on a tiny generated scene lower the loss; labels and metrics are right."""

import pytest
import torch

from rmvsnet.data.synthetic import generate_scene
from rmvsnet.geometry import depth_hypotheses
from rmvsnet.lightning import MVSDataset, RMVSNetModule
from rmvsnet.lightning.module import depth_metrics_batch, masked_cross_entropy


@pytest.fixture(scope="module")
def tiny_scene(tmp_path_factory):
    root = tmp_path_factory.mktemp("tiny") / "ring"
    generate_scene(root, seed=3, num_views=4, size=(64, 48), kind="ring", num_depth=32)
    return root


def test_dataset_sample_shapes_and_gt_alignment(tiny_scene):
    ds = MVSDataset([str(tiny_scene)], num_views=3, num_depth=16, inverse_depth=True)
    s = ds[0]
    assert s["images"].shape == (3, 3, 48, 64) and s["depth_gt"].shape == (12, 16)
    assert s["K"].shape == (3, 3, 3) and s["E"].shape == (3, 4, 4)
    hyp = depth_hypotheses(float(s["depth_min"]), float(s["depth_max"]), 16)[0].float()
    assert torch.allclose(s["depths"], hyp)
    # GT at feature resolution is the full-res GT sampled at the 1/4-grid centres
    full = ds.scenes[0].load_view(0).depth
    assert torch.equal(s["depth_gt"], torch.from_numpy(full[2::4, 2::4].copy()))


def test_masked_cross_entropy_ignores_invalid_pixels():
    logits = torch.randn(1, 5, 2, 2)
    target = torch.tensor([[[0, 1], [2, 3]]])
    valid = torch.tensor([[[True, False], [False, False]]])
    want = -torch.log_softmax(logits[0, :, 0, 0], 0)[0]
    assert torch.allclose(masked_cross_entropy(logits, target, valid), want)


def test_depth_metrics_by_hand():
    gt = torch.tensor([[[1.0, 2.0, 0.0, 3.0]]])
    pred = torch.tensor([[[1.1, 2.5, 9.0, 3.0]]])
    m = depth_metrics_batch(pred, gt, torch.tensor([1.0]), torch.tensor([3.0]), num_depth=5)  # interval 0.5
    assert m["mae"].item() == pytest.approx((0.1 + 0.5 + 0.0) / 3)
    assert m["within_1_interval"].item() == pytest.approx(1.0)
    assert m["within_1pct_range"].item() == pytest.approx(1 / 3)  # only the exact pixel is within 0.02


def _train(module: RMVSNetModule, batch: dict, steps: int) -> tuple[torch.Tensor, torch.Tensor]:
    """The loss before and after ``steps`` optimizer steps on one batch."""
    opt = module.configure_optimizers()["optimizer"]
    with torch.no_grad():
        first, _ = module._loss(batch)
    for _ in range(steps):
        loss, _ = module._loss(batch)
        opt.zero_grad()
        loss.backward()
        opt.step()
    with torch.no_grad():
        last, _ = module._loss(batch)
    return first, last


def test_a_few_training_steps_lower_the_loss(tiny_scene):
    torch.manual_seed(0)
    ds = MVSDataset([str(tiny_scene)], num_views=3, num_depth=16, inverse_depth=True)
    batch = {k: torch.stack([ds[i][k] for i in range(len(ds))]) for k in ds[0]}
    module = RMVSNetModule(inverse_depth=True, lr=1e-3)
    first, last = _train(module, batch, 30)
    # log(16) = 2.77 at start; measured 2.6-2.66 after 30 steps on this scene
    assert last < first - 0.05, (float(first), float(last))


def test_fine_tuning_the_authors_weights_lowers_the_loss_and_validates(tiny_scene):
    """``regularizer: authors-dtu`` with ``init_weights: shipped`` starts from the authors' DTU weights
    (better than chance at once), trains, and validates through the engine like the GRU."""
    torch.manual_seed(0)
    ds = MVSDataset([str(tiny_scene)], num_views=3, num_depth=16, inverse_depth=True)
    batch = {k: torch.stack([ds[i][k] for i in range(2)]) for k in ds[0]}
    module = RMVSNetModule(regularizer="authors-dtu", init_weights="shipped", inverse_depth=True, lr=1e-4)
    first, last = _train(module, batch, 8)
    assert first < torch.log(torch.tensor(16.0)) - 0.2, float(first)  # trained weights, not chance
    # measured 2.25 -> 1.44 (log 16 = 2.77 is chance)
    assert last < first - 0.3, (float(first), float(last))
    module.eval()
    out = module(batch)
    assert out["depth"].shape == batch["depth_gt"].shape
    assert ((out["prob"] > 0) & (out["prob"] <= 1)).all()


def test_both_loss_adds_the_cross_entropy_of_the_mean_of_the_two_sweeps(tiny_scene):
    """``both_loss_weight`` w: loss = mean of the two sweeps' cross-entropies + w · the cross-entropy of their
    mean logits (the scores the default ``both`` sweep picks its winner from), checked by recomputing each
    term from the logits the module returns; a bad weight is refused."""
    from rmvsnet.geometry import nearest_hypothesis_index

    ds = MVSDataset([str(tiny_scene)], num_views=3, num_depth=16, inverse_depth=True)
    batch = {k: torch.stack([ds[i][k] for i in range(2)]) for k in ds[0]}
    torch.manual_seed(0)
    plain = RMVSNetModule(inverse_depth=True)
    torch.manual_seed(0)
    joint = RMVSNetModule(inverse_depth=True, both_loss_weight=0.5)
    with torch.no_grad():
        base, logits = plain._loss(batch)
        got, logits_j = joint._loss(batch)
    assert torch.allclose(logits, logits_j)
    target, valid = nearest_hypothesis_index(batch["depth_gt"], batch["depth_min"], batch["depth_max"], 16,
                                             inverse=True)
    ce = lambda lg: torch.nn.functional.cross_entropy(lg, target, reduction="none")[valid].mean()  # noqa: E731
    assert torch.allclose(base, (ce(logits[0]) + ce(logits[1])) / 2, atol=1e-6)
    assert torch.allclose(got, base + 0.5 * ce(logits.mean(0)), atol=1e-6)
    assert float(got - base) > 0.1  # the added term is not negligible
    for bad in ({"both_loss_weight": -1.0}, {"both_loss_weight": float("nan")},
                {"both_loss_weight": 1.0, "bidirectional": False}):
        with pytest.raises(ValueError, match="both_loss_weight"):
            RMVSNetModule(**bad)
