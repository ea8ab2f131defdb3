"""Multi-process training through Lightning DDP (2 CPU processes, gloo): after a few steps the
parameters are identical on both ranks."""

import subprocess
import sys
import textwrap

import torch

from rmvsnet.data.synthetic import generate_scene

SCRIPT = textwrap.dedent(
    """
    import sys, torch, pytorch_lightning as pl
    from rmvsnet.lightning import MVSDataModule, RMVSNetModule

    class SaveParams(pl.Callback):
        def on_train_end(self, trainer, module):
            # parameters only: BatchNorm running statistics are per-rank by design (no SyncBatchNorm)
            torch.save({k: v.detach().clone() for k, v in module.named_parameters()},
                       f"{sys.argv[2]}/rank{trainer.global_rank}.pt")

    if __name__ == "__main__":
        torch.manual_seed(0)
        dm = MVSDataModule(train_scenes=[sys.argv[1]], num_views=3, num_depth=8, inverse_depth=True, batch_size=1)
        module = RMVSNetModule(inverse_depth=True)
        trainer = pl.Trainer(accelerator="cpu", strategy="ddp", devices=2, max_steps=3, logger=False,
                             enable_checkpointing=False, enable_progress_bar=False, callbacks=[SaveParams()],
                             limit_val_batches=0, enable_model_summary=False)
        trainer.fit(module, datamodule=dm)
    """
)


def test_ddp_two_processes_keep_identical_parameters(tmp_path):
    scene = generate_scene(tmp_path / "s", seed=2, num_views=4, size=(64, 48), kind="ring", num_depth=16,
                           gt_points=1000)
    script = tmp_path / "ddp_fit.py"
    script.write_text(SCRIPT)
    r = subprocess.run([sys.executable, str(script), str(scene), str(tmp_path)], capture_output=True, text=True,
                       timeout=600)
    assert r.returncode == 0, r.stderr[-2000:]
    a = torch.load(tmp_path / "rank0.pt")
    b = torch.load(tmp_path / "rank1.pt")
    init = _initial_parameters()
    assert a.keys() == b.keys()
    moved = 0
    for k in a:
        assert torch.equal(a[k], b[k]), k
        if not torch.equal(a[k], init[k]):
            moved += 1
    assert moved > 5  # training really changed the weights


def _initial_parameters():
    from rmvsnet.lightning import RMVSNetModule

    torch.manual_seed(0)
    return {k: v.detach() for k, v in RMVSNetModule(inverse_depth=True).named_parameters()}
