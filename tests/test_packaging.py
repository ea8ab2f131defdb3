"""Packaging: ``--version``, the help formatter, the packaged configs, the core imports (no extra at import
time), and setup.cfg / constraints.txt / LICENSE agreeing with each other.

The core install itself (a venv with only torch, kornia, numpy, pillow, tqdm) is checked by ``make test-core``
(tests/core_install_check.py); here the same imports run in the full environment, in a fresh interpreter.
"""

from __future__ import annotations

import argparse
import configparser
import importlib.metadata
import json
import re
import subprocess
import sys
from pathlib import Path

import pytest

import rmvsnet
from rmvsnet.cli import EXTRA_OF_MODULE, build_parser, main, package_version, user_error_message
from rmvsnet.cli._common import HelpFormatter, default_text
from rmvsnet.configs import CONFIG_DIR, available, resolve, resolve_args
from rmvsnet.errors import InputError

ROOT = Path(__file__).resolve().parents[1]
CORE_REQUIREMENTS = {"torch", "kornia", "numpy", "pillow", "tqdm"}
# what `import rmvsnet.geometry` / `rmvsnet.models` and the `rmvsnet` command line (parsing) load
CORE_MODULES = ("rmvsnet", "rmvsnet.geometry", "rmvsnet.models", "rmvsnet.inference", "rmvsnet.weights",
                "rmvsnet.configs", "rmvsnet.cli", "rmvsnet.data.io", "rmvsnet.data.scene")


def _setup_cfg() -> configparser.ConfigParser:
    cfg = configparser.ConfigParser()
    cfg.read(ROOT / "setup.cfg")
    return cfg


def _requirements(text: str) -> list[str]:
    return [ln.strip() for ln in text.strip().splitlines() if ln.strip() and not ln.strip().startswith("#")]


def _name(requirement: str) -> str:
    return re.split(r"[\s\[<>=!~;]", requirement, maxsplit=1)[0].lower().replace("_", "-")


# ---------------------------------------------------------------- --version
def test_version_prints_the_package_metadata_version(capsys):
    assert main(["--version"]) == 0
    out = capsys.readouterr().out
    assert out == f"rmvsnet {importlib.metadata.version('rmvsnet')}\n"
    assert package_version() == rmvsnet.__version__  # setup.cfg reads it: version = attr: rmvsnet.__version__
    assert _setup_cfg()["metadata"]["version"].strip() == "attr: rmvsnet.__version__"


def test_version_from_the_console_script():
    exe = Path(sys.executable).with_name("rmvsnet")
    if not exe.exists():
        pytest.skip("no rmvsnet console script next to this python")
    r = subprocess.run([exe, "--version"], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0 and r.stdout.strip() == f"rmvsnet {rmvsnet.__version__}"


# ---------------------------------------------------------------- --help
def _subparsers() -> dict[str, argparse.ArgumentParser]:
    parser, _ = build_parser()
    action = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    return dict(action.choices)


def test_every_subcommand_uses_the_one_help_formatter():
    subs = _subparsers()
    assert {"depth", "reconstruct", "synth", "demo", "evaluate"} <= set(subs)
    for name, p in subs.items():
        assert p.formatter_class is HelpFormatter, name


def test_every_default_is_shown_once():
    """For each option of each subcommand: an option with a default shows "default: <it>" exactly once in its
    help; an option without one never claims a default twice."""
    checked = 0
    for name, p in _subparsers().items():
        formatter = p._get_formatter()
        for action in p._actions:
            if action.help is argparse.SUPPRESS:
                continue
            text = formatter._expand_help(action) if action.help or default_text(action) else ""
            mentions = len(re.findall(r"\bdefault\b", text, flags=re.IGNORECASE))
            shown = default_text(action)
            if shown is None:
                assert mentions <= 1, (name, action.dest, text)
            else:
                assert mentions == 1 and f"default: {shown}" in text, (name, action.dest, text)
                checked += 1
    assert checked >= 20  # the subcommands have that many options with defaults


def test_depth_help_shows_defaults(capsys):
    assert main(["depth", "--help"]) == 0
    text = " ".join(capsys.readouterr().out.split())  # unwrap
    assert "views per reference incl. itself (range: integers 2..1024; default: 5)" in text
    assert "cost regularizer (default: gru)" in text
    assert "variational depth refinement (default: on)" in text
    assert "depth planes per streaming step (at most D are used; range: integers 1..4096; default: 4)" in text
    assert "range: (0, 64]; default: 1.0)" in text  # --scale: its range, then its default
    assert "--auto-depth D from the image resolution (paper supplementary) --uniform-depth" in text  # a flag: none


def test_demo_options_without_help_text_still_show_their_default(capsys):
    assert main(["demo", "--help"]) == 0
    text = " ".join(capsys.readouterr().out.split())
    assert re.search(r"--seed SEED scene seed \(range: integers 0\.\.4294967295; default: 7\)", text)


# ---------------------------------------------------------------- configs
def test_packaged_config_names_resolve_to_the_packaged_files(tmp_path, monkeypatch):
    assert resolve("synthetic") == str(CONFIG_DIR / "synthetic.yaml")
    assert resolve("synthetic.yaml") == str(CONFIG_DIR / "synthetic.yaml")
    assert resolve("ablation/wta") == str(CONFIG_DIR / "ablation" / "wta.yaml")
    # the paths of the commands written before the configs moved into the package
    assert resolve("configs/ablation/cnn3d.yaml") == str(CONFIG_DIR / "ablation" / "cnn3d.yaml")
    # an existing file wins over a packaged name
    monkeypatch.chdir(tmp_path)
    (tmp_path / "synthetic.yaml").write_text("trainer:\n  max_steps: 1\n")
    assert resolve("synthetic.yaml") == "synthetic.yaml"
    assert resolve(tmp_path / "missing.yaml") == tmp_path / "missing.yaml"  # a Path: left to jsonargparse
    assert resolve("{trainer: {max_steps: 1}}") == "{trainer: {max_steps: 1}}"  # inline YAML: untouched
    with pytest.raises(InputError, match=r"^nope: .*one of: .*synthetic"):
        resolve("nope")
    with pytest.raises(InputError):
        resolve("../synthetic")


def test_resolve_args_rewrites_every_config_option():
    argv = ["fit", "--config", "synthetic", "-c", "ablation/wta", "--config=predict", "--model.lr", "0.1"]
    assert resolve_args(argv) == ["fit", "--config", str(CONFIG_DIR / "synthetic.yaml"), "-c",
                                  str(CONFIG_DIR / "ablation" / "wta.yaml"), f"--config={CONFIG_DIR / 'predict.yaml'}",
                                  "--model.lr", "0.1"]


def test_every_packaged_config_is_package_data_and_valid_yaml():
    yaml = pytest.importorskip("yaml")
    patterns = [p.strip() for p in _setup_cfg()["options.package_data"]["rmvsnet.configs"].split(",")]
    shipped = {p for pattern in patterns for p in CONFIG_DIR.glob(pattern)}
    on_disk = set(CONFIG_DIR.rglob("*.yaml"))
    assert on_disk == shipped, f"configs not matched by setup.cfg's package_data: {sorted(on_disk - shipped)}"
    assert {"synthetic", "predict", "dtu", "blendedmvs", "ablation/wta"} <= set(available())
    for path in on_disk:
        assert isinstance(yaml.safe_load(path.read_text()), dict), path


def test_fit_takes_a_packaged_config_name(capsys):
    pytest.importorskip("pytorch_lightning")
    rc = main(["fit", "--config", "synthetic", "--config", "ablation/wta", "--print_config"])
    out = capsys.readouterr().out
    assert rc == 0
    yaml = pytest.importorskip("yaml")
    config = yaml.safe_load(out)
    assert config["model"]["regularizer"] == "wta" and config["trainer"]["max_steps"] == 2800  # the layered one
    assert config["data"]["num_depth"] == 32  # from synthetic.yaml


def test_unknown_config_name_is_one_line_exit_2(capsys):
    assert main(["fit", "--config", "no_such_config"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("rmvsnet: error: no_such_config: ") and "synthetic" in err and "\n" not in err


# ---------------------------------------------------------------- core imports
def test_core_modules_import_no_extra():
    """In a fresh interpreter, the core modules load none of the extras (the core install lacks them)."""
    extras = sorted(set(EXTRA_OF_MODULE) | {"cv2", "matplotlib", "scipy", "imageio"})
    code = (f"import sys\nfor m in {list(CORE_MODULES)!r}: __import__(m)\n"
            f"print(__import__('json').dumps([m for m in {extras!r} if m in sys.modules]))")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300, cwd=ROOT)
    assert r.returncode == 0, r.stderr[-2000:]
    assert json.loads(r.stdout.strip().splitlines()[-1]) == []


def test_a_missing_extra_is_a_one_line_user_error():
    msg = user_error_message(ModuleNotFoundError("No module named 'open3d'", name="open3d"))
    assert msg == ("this command needs open3d, which is not installed; expected it from: "
                   "pip install 'rmvsnet[pointcloud]'")
    assert user_error_message(ModuleNotFoundError("No module named 'foo'", name="foo")) is None  # a bug


# ---------------------------------------------------------------- setup.cfg, constraints.txt, LICENSE
def test_setup_cfg_core_and_extras():
    cfg = _setup_cfg()
    assert cfg["options"]["python_requires"].strip() == ">=3.11"
    core = _requirements(cfg["options"]["install_requires"])
    assert {_name(r) for r in core} == CORE_REQUIREMENTS
    extras = {k: _requirements(v) for k, v in cfg["options.extras_require"].items()}
    assert {"train", "sfm", "pointcloud", "synthetic", "all", "dev"} <= set(extras)
    assert extras["all"] == ["rmvsnet[train,sfm,pointcloud,synthetic]"] and "rmvsnet[all]" in extras["dev"]
    every = core + [r for v in extras.values() for r in v]
    pinned = [r for r in every if "==" in r.partition(";")[0]]
    assert not pinned, "ranges, not pins (constraints.txt holds the exact versions)"
    assert "imageio" not in {_name(r) for r in every}  # never imported


def test_constraints_pin_every_dependency_within_its_range():
    specifiers = pytest.importorskip("packaging.specifiers")
    markers = pytest.importorskip("packaging.markers")
    pins = {}
    for ln in _requirements((ROOT / "constraints.txt").read_text()):
        name, version = ln.split("==")
        pins[_name(name)] = version
    cfg = _setup_cfg()
    reqs = _requirements(cfg["options"]["install_requires"])
    reqs += [r for v in cfg["options.extras_require"].values() for r in _requirements(v)]
    checked = 0
    for req in reqs:
        if _name(req) == "rmvsnet":
            continue
        spec, _, marker = req.partition(";")
        if marker and not markers.Marker(marker).evaluate():
            continue  # another platform's requirement
        name = _name(spec)
        assert name in pins, f"{name} is not pinned in constraints.txt"
        rng = specifiers.SpecifierSet(re.sub(r"^[^<>=!~]*", "", spec.strip()))
        assert rng.contains(pins[name], prereleases=True), f"constraints.txt: {name}=={pins[name]} outside {rng}"
        checked += 1
    assert checked >= 15
    assert pins["torch"] == "2.13.0"


def test_license_file():
    text = (ROOT / "LICENSE").read_text()
    assert text.startswith("MIT License") and "Copyright (c) 2026 the rmvsnet authors" in text
    cfg = _setup_cfg()
    assert cfg["metadata"]["license"].strip() == "MIT" and cfg["metadata"]["license_files"].strip() == "LICENSE"
