"""Lightning prediction over reference views: non-padding sharding, the per-view outputs, and a real
2-process DDP run (gloo, CPU) in which every view is written exactly once."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
import torch

from rmvsnet.lightning.predict import (
    DepthPredictionWriter,
    ViewPredictionDataset,
    ViewShardSampler,
    predict_views,
    view_prediction_dataloader,
)
from rmvsnet.models import build_model
from rmvsnet.pipeline.depth import DepthOptions, estimate_view_depth, read_view_depth

NUM_VIEWS = 5


@pytest.fixture(scope="module")
def scene(tmp_path_factory) -> Path:
    from rmvsnet.data.synthetic import generate_scene  # open3d: slow to import, only these tests need it

    root = tmp_path_factory.mktemp("predict") / "ring"
    generate_scene(root, seed=0, num_views=NUM_VIEWS, size=(64, 48), kind="ring", num_depth=16)
    return root


@pytest.mark.parametrize("length", [0, 1, 5, 7])
@pytest.mark.parametrize("world", [1, 2, 3, 4])
def test_shards_partition_the_views(length, world):
    shards = [list(ViewShardSampler(length, num_replicas=world, rank=r)) for r in range(world)]
    flat = [i for s in shards for i in s]
    assert sorted(flat) == list(range(length))  # each exactly once: no padding, no loss
    assert [len(ViewShardSampler(length, num_replicas=world, rank=r)) for r in range(world)] == [len(s) for s in shards]


def test_dataset_items_match_the_depth_pipeline(scene):
    ds = ViewPredictionDataset(scene, num_views=3, num_depth=16)
    assert ds.views == list(range(NUM_VIEWS))
    item = ds[2]
    assert item["images"].shape == (3, 3, 48, 64) and item["depths"].shape == (16,)
    assert int(item["view"]) == 2 and item["K"].shape == (3, 3, 3) and item["E"].shape == (3, 4, 4)
    # the same view through rmvsnet depth's own function gives the same depth map
    torch.manual_seed(0)
    model = build_model("zncc").eval()
    batch = next(iter(torch.utils.data.DataLoader(torch.utils.data.Subset(ds, [2]), batch_size=1)))
    (vd,) = predict_views(model, batch)
    ref = estimate_view_depth(ds.scene, 2, model, DepthOptions(num_views=3, num_depth=16))
    assert vd.view == 2 and vd.num_depth == ref.num_depth == 16
    np.testing.assert_allclose(vd.depth, ref.depth, rtol=1e-6)
    np.testing.assert_allclose(vd.prob, ref.prob, atol=1e-6)
    np.testing.assert_allclose(vd.K, ref.K, rtol=1e-6)  # the depth pipeline scales K in float32


def test_tiled_prediction_and_resume(scene, tmp_path):
    torch.manual_seed(0)
    model = build_model("gru").eval()
    ds = ViewPredictionDataset(scene, num_views=3, num_depth=8, views=[0, 1])
    batch = next(iter(view_prediction_dataloader(ds)))
    (plain,) = predict_views(model, batch)
    (tiled,) = predict_views(model, batch, tile=64)  # one tile covers 64x48: the same computation
    # float results of two calls: the same plane at >= 99.5 % of the pixels, a neighbour elsewhere
    hyp = batch["depths"][0].numpy()
    planes = [np.abs(vd.depth[..., None] - hyp).argmin(-1) for vd in (plain, tiled)]
    same = planes[0] == planes[1]
    print(f"tile=64 vs untiled: same plane at {same.mean():.4f}, largest |Δprob| "
          f"{np.abs(plain.prob - tiled.prob)[same].max():.2e}")
    assert same.mean() >= 0.995 and np.abs(planes[0] - planes[1]).max() <= 1
    np.testing.assert_allclose(plain.prob[same], tiled.prob[same], atol=1e-5)
    from rmvsnet.pipeline.depth import write_view_depth

    write_view_depth(tmp_path, plain)
    assert ViewPredictionDataset(scene, num_views=3, num_depth=8, views=[0, 1], skip_complete=tmp_path).views == [1]


SCRIPT = textwrap.dedent(
    """
    import sys

    import pytorch_lightning as pl
    import torch

    from rmvsnet.lightning.predict import DepthPredictionWriter, ViewPredictionDataModule, predict_views
    from rmvsnet.models import build_model


    class Module(pl.LightningModule):
        def __init__(self):
            super().__init__()
            torch.manual_seed(0)
            self.model = build_model("gru")

        def predict_step(self, batch, batch_idx):
            return predict_views(self.model, batch, tile=32)


    if __name__ == "__main__":
        torch.set_num_threads(1)
        scene, out = sys.argv[1], sys.argv[2]
        trainer = pl.Trainer(accelerator="cpu", strategy="ddp", devices=2, use_distributed_sampler=False,
                             logger=False, enable_checkpointing=False, enable_progress_bar=False,
                             enable_model_summary=False, callbacks=[DepthPredictionWriter(out)])
        trainer.predict(Module(), datamodule=ViewPredictionDataModule(scene, num_views=3, num_depth=16),
                        return_predictions=False)
    """
)


@pytest.mark.slow
def test_ddp_prediction_writes_every_view_once(scene, tmp_path):
    script = tmp_path / "predict_ddp.py"
    script.write_text(SCRIPT)
    out = tmp_path / "out"
    env = dict(os.environ, OMP_NUM_THREADS="1", PYTHONWARNINGS="ignore")
    proc = subprocess.run([sys.executable, str(script), str(scene), str(out)], capture_output=True, text=True,
                          timeout=600, env=env, cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr[-3000:]
    writer = DepthPredictionWriter(out)
    lines = [writer.log_path(r).read_text().split() for r in (0, 1)]
    per_rank = [[int(v) for k, v in zip(ls[::2], ls[1::2], strict=True) if int(k) == r] for r, ls in enumerate(lines)]
    assert all(len(p) > 0 for p in per_rank)  # both processes worked
    flat = per_rank[0] + per_rank[1]
    assert sorted(flat) == list(range(NUM_VIEWS))  # every view exactly once (a padding sampler would give 6)
    for v in range(NUM_VIEWS):
        vd = read_view_depth(out, v)
        assert vd.depth.shape == (12, 16) and vd.num_depth == 16
        assert np.isfinite(vd.depth).all() and (vd.prob >= 0).all() and (vd.prob <= 1).all()


def test_dataset_checks_images_as_depth_does(scene, tmp_path):
    """A source image of another size fails before any view is predicted, naming that file."""
    import shutil

    from PIL import Image

    from rmvsnet.errors import InputError

    bad = tmp_path / "scene"
    shutil.copytree(scene, bad)
    img = bad / "images" / "00000001.png"
    Image.open(img).resize((32, 24)).save(img)
    (bad / "depths" / "00000001.pfm").unlink(missing_ok=True)  # else its GT depth's size fails first
    with pytest.raises(InputError, match="share one image size") as e:
        ViewPredictionDataset(bad, num_views=3, num_depth=8)
    assert e.value.path == str(img)


def test_predicted_maps_carry_the_record_that_depth_reuses(scene, tmp_path, capsys):
    """A view written by DepthPredictionWriter gets the record ``rmvsnet depth`` writes (same scene, model and
    options), so ``rmvsnet depth`` / ``reconstruct`` on that folder reuse it instead of recomputing."""
    import pytorch_lightning as pl

    from rmvsnet.cli import main
    from rmvsnet.lightning.predict import ViewPredictionDataModule

    class Module(pl.LightningModule):
        def __init__(self):
            super().__init__()
            self.model = build_model("zncc")

        def predict_step(self, batch, batch_idx):
            return predict_views(self.model, batch)

    out = tmp_path / "out"
    trainer = pl.Trainer(accelerator="cpu", devices=1, use_distributed_sampler=False, logger=False,
                         enable_checkpointing=False, enable_progress_bar=False, enable_model_summary=False,
                         callbacks=[DepthPredictionWriter(out)])
    trainer.predict(Module(), datamodule=ViewPredictionDataModule(scene, num_views=3, num_depth=8, views=[0, 1]),
                    return_predictions=False)
    assert all((out / "depths" / f"{v:08d}_record.json").is_file() for v in (0, 1))
    stamps = {p: p.stat().st_mtime_ns for p in (out / "depths").iterdir()}
    capsys.readouterr()
    assert main(["depth", str(scene), "-o", str(out), "--regularizer", "zncc", "--no-refine", "--num-depth", "8",
                 "--views", "3", "--ref", "0", "1"]) == 0
    assert "recomputing" not in capsys.readouterr().err
    assert {p: p.stat().st_mtime_ns for p in (out / "depths").iterdir()} == stamps


def test_predict_resume_reuses_only_maps_whose_record_matches(scene, tmp_path):
    """Resume (``skip_complete``) under a trainer: the same model and options reuse every view; maps made by
    another model are recomputed with a notice, not trusted because the files exist (#19 item 3)."""
    import pytorch_lightning as pl

    from rmvsnet.errors import RunNotice
    from rmvsnet.lightning.predict import ViewPredictionDataModule

    class Module(pl.LightningModule):
        def __init__(self, model):
            super().__init__()
            self.model = model

        def predict_step(self, batch, batch_idx):
            return predict_views(self.model, batch)

    out = tmp_path / "out"

    def run(model) -> list[int]:
        writer = DepthPredictionWriter(out)
        trainer = pl.Trainer(accelerator="cpu", devices=1, use_distributed_sampler=False, logger=False,
                             enable_checkpointing=False, enable_progress_bar=False, enable_model_summary=False,
                             callbacks=[writer])
        dm = ViewPredictionDataModule(scene, num_views=3, num_depth=8, views=[0, 1], skip_complete=str(out))
        trainer.predict(Module(model), datamodule=dm, return_predictions=False)
        return sorted(writer.written)

    zncc = build_model("zncc").eval()
    assert run(zncc) == [0, 1]
    assert run(zncc) == []  # same scene, model and options: both views reused
    torch.manual_seed(0)
    with pytest.warns(RunNotice, match="recomputing"):
        assert run(build_model("wta").eval()) == [0, 1]
