"""Training on scenes generated on the fly: samples are valid, scenes change, seeds stay in range."""

import itertools

import numpy as np
import pytest
import torch
from torch.utils.data import DataLoader

from rmvsnet.geometry import depth_hypotheses, project
from rmvsnet.lightning import MVSDataModule
from rmvsnet.lightning.generated import GeneratedSceneStream, scene_options


def _stream(**kw):
    base = dict(num_views=3, num_depth=16, size=(64, 48), samples_per_scene=2, seed_low=100, seed_high=130,
                gt_points=500)
    base.update(kw)
    return GeneratedSceneStream(**base)


def test_stream_samples_are_consistent_and_scenes_change(tmp_path):
    samples = list(itertools.islice(iter(_stream(scratch_dir=str(tmp_path))), 6))
    seeds = [int(s["scene_seed"]) for s in samples]
    assert all(100 <= s < 130 for s in seeds)
    assert seeds[0] == seeds[1] and seeds[2] == seeds[3]  # two samples per scene, then a new scene
    assert len(set(seeds[::2])) >= 2
    for s in samples:
        assert s["images"].shape == (3, 3, 48, 64) and s["depth_gt"].shape == (12, 16)
        hyp = depth_hypotheses(float(s["depth_min"]), float(s["depth_max"]), 16, inverse=True)[0].float()
        assert torch.allclose(s["depths"], hyp)
        # the GT depth back-projects through the sample's own camera and projects back (K, E, GT agree)
        gt = s["depth_gt"].double()
        ok = gt > 0
        assert ok.float().mean() > 0.2
        K = s["K"].double()
        v, u = torch.nonzero(ok, as_tuple=True)
        d = gt[v, u]
        # feature pixel (u, v) holds the GT of full-resolution pixel (4u + 2, 4v + 2)
        pix = torch.stack([4 * u.double() + 2, 4 * v.double() + 2, torch.ones_like(d)])
        Xc = torch.linalg.solve(K[0], pix) * d  # (3, n) reference camera frame
        E = s["E"].double()
        Rinv = E[0, :3, :3].T
        Xw = (Rinv @ (Xc - E[0, :3, 3:])).T[None]  # (1, n, 3)
        uv, z = project(Xw, K[:1], E[:1])  # through the public projection, back to where it came from
        assert torch.allclose(uv[0].T, pix[:2], atol=1e-4) and torch.allclose(z[0], d, rtol=1e-5)  # float32 K, E
    # scratch folders are removed as scenes are consumed (at most the current one is left)
    assert len(list(tmp_path.glob("rmvsnet-train-*/scene_*"))) <= 1


def test_stream_batches_through_a_dataloader_with_a_worker(tmp_path):
    dl = DataLoader(_stream(scratch_dir=str(tmp_path)), batch_size=2, num_workers=1)
    batch = next(iter(dl))
    assert batch["images"].shape == (2, 3, 3, 48, 64) and batch["depths"].shape == (2, 16)


def test_scene_options_are_deterministic_and_varied():
    opts = [scene_options(s) for s in range(40)]
    assert opts == [scene_options(s) for s in range(40)]
    assert len({o.get("kind") for o in opts}) >= 2
    assert all("size" not in o and "seed" not in o for o in opts)


def test_datamodule_trains_from_the_stream(tmp_path):
    dm = MVSDataModule(synthetic_dir=str(tmp_path / "synth"),
                       synthetic_stream=dict(size=(64, 48), samples_per_scene=1, seed_low=5, seed_high=9,
                                             gt_points=500, scratch_dir=str(tmp_path)),
                       num_views=3, num_depth=8, inverse_depth=True, batch_size=1)
    dm.setup("fit")
    assert dm.val_set is None
    batch = next(iter(dm.train_dataloader()))
    assert batch["images"].shape == (1, 3, 3, 48, 64)
    assert np.isfinite(batch["depth_gt"].numpy()).all()


def test_family_weights_set_the_mix_of_scene_kinds(tmp_path):
    """The rejection step keeps each kind at weight / max weight; a kind at weight 0 never appears."""
    stream = _stream(family_weights={"repeat": 3.0, "lowtex": 0.0})
    rng = np.random.default_rng(0)
    counts: dict[str, int] = {}
    for seed in rng.integers(0, 40000, size=30000):
        kind = str(scene_options(int(seed)).get("kind"))
        if stream._accept(kind, float(rng.random())):
            counts[kind] = counts.get(kind, 0) + 1
    assert "lowtex" not in counts
    ratio = counts["repeat"] / counts["objects"]
    assert 2.6 < ratio < 3.4, counts  # 3 expected; ~1700 objects draws give a few % of noise
    # through the stream itself: only repeat scenes when every other kind weighs 0
    kinds = {str(scene_options(s).get("kind")) for s in range(100, 130)}
    only = _stream(scratch_dir=str(tmp_path), family_weights={k: 0.0 for k in kinds - {"repeat"}})
    seeds = [int(s["scene_seed"]) for s in itertools.islice(iter(only), 4)]
    assert {scene_options(s)["kind"] for s in seeds} == {"repeat"}


def test_family_weights_reject_bad_values():
    with pytest.raises(ValueError, match="family_weights"):
        _stream(family_weights={"repeat": -1.0})
    with pytest.raises(ValueError, match="family_weights"):
        _stream(family_weights={"repeat": float("nan")})
