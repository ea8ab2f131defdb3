"""Weights files never run code and never reach the model unchecked: a crafted pickle is refused before
anything it holds runs; a state dict that is not a mapping of the model's keys to finite tensors of its
shapes is one error line naming the file (exit code 2); shipped weights, plain state dicts and real
Lightning checkpoints of our trainer still load."""

from __future__ import annotations

import os
import pathlib
from pathlib import Path

import numpy as np
import pytest
import torch
from _robustness_corpus import assert_user_error, run_cli, run_subprocess, template_scene

from rmvsnet.models import build_model
from rmvsnet.weights import FORMAT, SHIPPED, load_pretrained, load_state, save_weights

REG = "wta"  # the smallest learned model: fast to build and run
DEPTH = ["--regularizer", REG, "--no-refine", "--num-depth", "8", "--ref", "0"]


@pytest.fixture(scope="module")
def template(tmp_path_factory) -> Path:
    return template_scene(tmp_path_factory)


class _Marker:
    """Unpickling this creates a file: the proof that a load ran code from the file."""

    def __init__(self, path: Path):
        self.path = path

    def __reduce__(self):
        return (pathlib.Path.touch, (pathlib.Path(self.path),))


class _System:
    def __init__(self, path: Path):
        self.path = path

    def __reduce__(self):
        return (os.system, (f"touch '{self.path}'",))


def _malicious(path: Path, payload, layout: str) -> Path:
    if layout == "weights":
        obj = {"format": FORMAT, "regularizer": REG, "state_dict": payload, "meta": {}}
    elif layout == "ckpt":  # hidden in a Lightning checkpoint's hyper-parameters, beside good weights
        sd = {f"model.{k}": v for k, v in build_model(REG).state_dict().items()}
        obj = {"state_dict": sd, "hyper_parameters": {"regularizer": REG, "x": payload}, "epoch": 0}
    else:
        obj = payload
    torch.save(obj, path)
    return path


@pytest.mark.parametrize("layout", ["weights", "ckpt", "bare"])
@pytest.mark.parametrize("kind", [_Marker, _System])
def test_a_crafted_pickle_is_refused_and_runs_nothing(template, tmp_path, capsys, kind, layout):
    marker = tmp_path / "PWNED"
    w = _malicious(tmp_path / "evil.pt", kind(marker), layout)
    out = tmp_path / "out"
    rc, _, err = run_cli(capsys, ["depth", template, "-o", out, *DEPTH, "--weights", w])
    line = assert_user_error(rc, err, w, out, match="refused")
    assert "export-weights" in line
    assert not marker.exists()
    # the exporter reads it the same way unless told to trust it
    rc, _, err = run_cli(capsys, ["export-weights", w, tmp_path / "out.pt"])
    assert_user_error(rc, err, w, match="refused")
    assert not marker.exists() and not (tmp_path / "out.pt").exists()


def test_a_crafted_pickle_is_refused_by_the_installed_command(template, tmp_path):
    marker = tmp_path / "PWNED"
    w = _malicious(tmp_path / "evil.ckpt", _System(marker), "ckpt")
    out = tmp_path / "out"
    res = run_subprocess(["depth", template, "-o", out, *DEPTH, "--weights", w], timeout=120)
    assert_user_error(res.returncode, res.stderr, w, out, match="refused")
    assert not marker.exists()


def _state(**change) -> dict:
    sd = dict(build_model(REG).state_dict())
    sd.update(change)
    return sd


def _first_float_key() -> str:
    return next(k for k, v in build_model(REG).state_dict().items() if v.is_floating_point())


def _bad_states() -> dict:
    k = _first_float_key()
    shape = tuple(build_model(REG).state_dict()[k].shape)
    nan = _state()
    nan[k] = torch.full(shape, float("nan"))
    inf = _state()
    inf[k] = inf[k].clone()
    inf[k].view(-1)[0] = float("inf")
    missing = _state()
    del missing[k]
    return {
        "list": ([1, 2, 3], "is a list; expected a mapping"),
        "string": ("weights", "is a str; expected a mapping"),
        "non-tensor values": ({kk: 0.5 for kk in _state()}, "not a tensor"),
        "missing key": (missing, f"missing {k}"),
        "unexpected key": (_state(extra=torch.zeros(1)), "unexpected extra"),
        "wrong shape": (_state(**{k: torch.zeros(3)}), f"'{k}' has shape (3,), expected {shape}"),
        "integer weights": (_state(**{k: torch.zeros(shape, dtype=torch.int64)}), "has dtype torch.int64"),
        "nan": (nan, "non-finite"),
        "inf": (inf, "1 non-finite"),
    }


@pytest.mark.parametrize("case", list(_bad_states()))
def test_a_bad_state_dict_is_one_error_line_naming_the_file(template, tmp_path, capsys, case):
    state, expected = _bad_states()[case]
    w = tmp_path / "bad.pt"
    torch.save({"format": FORMAT, "regularizer": REG, "state_dict": state, "meta": {}}, w)
    out = tmp_path / "out"
    rc, _, err = run_cli(capsys, ["depth", template, "-o", out, *DEPTH, "--weights", w])
    assert_user_error(rc, err, w, out, match=expected)


def test_a_bad_state_dict_in_a_lightning_checkpoint(template, tmp_path, capsys):
    w = tmp_path / "bad.ckpt"
    torch.save({"state_dict": [1, 2], "hyper_parameters": {"regularizer": REG}}, w)
    rc, _, err = run_cli(capsys, ["depth", template, "-o", tmp_path / "out", *DEPTH, "--weights", w])
    assert_user_error(rc, err, w, tmp_path / "out", match="is a list; expected a mapping")


def test_a_file_torch_did_not_write_is_unreadable_not_refused(template, tmp_path, capsys):
    import pickle

    w = tmp_path / "plain.pkl"
    w.write_bytes(pickle.dumps({"a": 1}))
    rc, _, err = run_cli(capsys, ["depth", template, "-o", tmp_path / "out", *DEPTH, "--weights", w])
    assert_user_error(rc, err, w, tmp_path / "out", match="cannot read weights")


def _same_weights(model: torch.nn.Module, state: dict) -> None:
    got = model.state_dict()
    assert set(got) == set(state)
    for k, v in state.items():
        assert torch.allclose(got[k].double(), v.double(), rtol=0, atol=1e-7), k


@pytest.mark.parametrize("name", sorted(SHIPPED))
def test_every_shipped_weights_file_loads_with_weights_only(name):
    from rmvsnet.weights import shipped_path

    raw = torch.load(shipped_path(name), map_location="cpu", weights_only=True)  # tensors and containers only
    model = load_pretrained(name)
    _same_weights(model, raw["state_dict"])


def test_a_plain_state_dict_loads(template, tmp_path, capsys):
    torch.manual_seed(1)
    src = build_model(REG)
    w = tmp_path / "plain.pt"
    torch.save(src.state_dict(), w)
    _same_weights(load_pretrained(REG, w), src.state_dict())
    rc, _, err = run_cli(capsys, ["depth", template, "-o", tmp_path / "out", *DEPTH, "--weights", w])
    assert rc == 0, err
    # a plain state dict of another model is refused by its keys
    rc, _, err = run_cli(capsys, ["depth", template, "-o", tmp_path / "out2", *DEPTH[:1], "gru", *DEPTH[2:],
                                  "--weights", w])
    assert_user_error(rc, err, w, tmp_path / "out2", match="weights do not fit")


def test_the_allowed_checkpoint_types_load(tmp_path):
    """Paths in hyper-parameters and numpy scalars in callback states: rebuilt, nothing else allowed."""
    sd = {f"model.{k}": v for k, v in build_model(REG).state_dict().items()}
    w = tmp_path / "old.ckpt"
    torch.save({"state_dict": sd, "hyper_parameters": {"regularizer": REG, "root": pathlib.PurePosixPath("/data"),
                                                        "where": pathlib.Path(tmp_path)},
                "callbacks": {"EarlyStopping": {"best_score": np.float64(0.25), "wait": np.int64(3)}}}, w)
    state = load_state(w, REG)
    assert set(state) == {k[len("model."):] for k in sd}


@pytest.fixture(scope="module")
def trained_checkpoint(template, tmp_path_factory) -> Path:
    """A real checkpoint: one training step of our LightningModule through Lightning's Trainer."""
    import pytorch_lightning as pl
    from torch.utils.data import DataLoader

    from rmvsnet.lightning import MVSDataset, RMVSNetModule

    torch.manual_seed(0)
    folder = tmp_path_factory.mktemp("ckpt")
    ds = MVSDataset([str(template)], num_views=2, num_depth=8, inverse_depth=True)
    module = RMVSNetModule(regularizer=REG, inverse_depth=True, lr=1e-3)
    trainer = pl.Trainer(accelerator="cpu", max_steps=1, logger=False, enable_checkpointing=False,
                         enable_progress_bar=False, enable_model_summary=False, default_root_dir=folder)
    trainer.fit(module, DataLoader(ds, batch_size=1))
    path = folder / "last.ckpt"
    trainer.save_checkpoint(path)
    return path


def test_a_lightning_checkpoint_of_our_trainer_loads_and_exports(trained_checkpoint, template, tmp_path, capsys):
    raw = torch.load(trained_checkpoint, map_location="cpu", weights_only=True)
    want = {k[len("model."):]: v for k, v in raw["state_dict"].items() if k.startswith("model.")}
    assert raw["global_step"] == 1 and want
    _same_weights(load_pretrained(REG, trained_checkpoint), want)
    rc, _, err = run_cli(capsys, ["depth", template, "-o", tmp_path / "out", *DEPTH, "--weights", trained_checkpoint])
    assert rc == 0, err
    exported = tmp_path / "exported.pt"
    rc, out, err = run_cli(capsys, ["export-weights", trained_checkpoint, exported, "--note", "test"])
    assert rc == 0, err
    assert f"({REG}, step 1)" in out
    saved = torch.load(exported, map_location="cpu", weights_only=True)
    assert saved["format"] == FORMAT and saved["regularizer"] == REG and saved["meta"]["note"] == "test"
    _same_weights(load_pretrained(REG, exported), want)


def test_trust_pickle_exports_a_checkpoint_that_holds_other_objects(trained_checkpoint, tmp_path, capsys):
    """--trust-pickle is the owner's way out for a checkpoint with objects the allow-list lacks."""
    ck = torch.load(trained_checkpoint, map_location="cpu", weights_only=True)
    ck["hyper_parameters"]["odd"] = _Opaque(3)
    w = tmp_path / "odd.ckpt"
    torch.save(ck, w)
    rc, _, err = run_cli(capsys, ["export-weights", w, tmp_path / "a.pt"])
    assert_user_error(rc, err, w, match="refused")
    rc, _, err = run_cli(capsys, ["export-weights", "--trust-pickle", w, tmp_path / "b.pt"])
    assert rc == 0, err
    want = {k[len("model."):]: v for k, v in ck["state_dict"].items() if k.startswith("model.")}
    _same_weights(load_pretrained(REG, tmp_path / "b.pt"), want)


class _Opaque:
    def __init__(self, n: int):
        self.n = n


def test_init_weights_of_training_are_checked(tmp_path):
    from rmvsnet.errors import InputError
    from rmvsnet.lightning import RMVSNetModule

    w = tmp_path / "nan.pt"
    model = build_model(REG)
    with torch.no_grad():
        next(iter(model.parameters())).fill_(float("nan"))
    save_weights(w, model, REG)
    with pytest.raises(InputError, match="non-finite"):
        RMVSNetModule(regularizer=REG, init_weights=str(w))



def test_a_full_disk_while_saving_weights_names_the_file(tmp_path, monkeypatch):
    """torch.save onto a full disk raised torch's RuntimeError without a file name: the bytes now go
    through Python's I/O, so the error is an OSError naming the target, and nothing is left behind."""
    import builtins
    import errno

    import rmvsnet.weights as weights

    real_open = builtins.open

    def full_disk_open(file, mode="r", *args, **kwargs):
        return real_open("/dev/full" if "w" in mode else file, mode, *args, **kwargs)

    monkeypatch.setattr(weights, "open", full_disk_open, raising=False)  # only rmvsnet.weights' writes see it
    target = tmp_path / "w.pt"
    with pytest.raises(OSError) as e:
        weights.save_weights(target, build_model("gru"), "gru")
    assert e.value.errno == errno.ENOSPC and e.value.filename == str(target)
    assert list(tmp_path.iterdir()) == []
