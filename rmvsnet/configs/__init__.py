"""The training / prediction configs shipped inside the package (LightningCLI YAML).

``rmvsnet fit --config synthetic`` names a packaged config by its bare name (``synthetic``,
``ablation/wta``; ``.yaml`` and a leading ``configs/`` are optional, so the commands written before the
configs moved into the package keep working); any existing file path is used as given.
"""

from __future__ import annotations

import os
from pathlib import Path

from rmvsnet.errors import InputError

__all__ = ["CONFIG_DIR", "available", "resolve", "resolve_args"]

CONFIG_DIR = Path(__file__).resolve().parent
_SUFFIXES = (".yaml", ".yml")


def available() -> list[str]:
    """The names of the packaged configs, sorted.

    Example:
        >>> {"synthetic", "predict", "ablation/wta"} <= set(available())
        True
    """
    return sorted(p.relative_to(CONFIG_DIR).with_suffix("").as_posix() for p in CONFIG_DIR.rglob("*.yaml"))


def _looks_like_name(value: str) -> bool:
    # jsonargparse's --config also takes inline YAML ("{trainer: {max_steps: 1}}"); leave that alone
    return bool(value) and value.strip() == value and not any(c in value for c in ":{}[]\n")


def resolve(value):
    """``value`` itself when it is an existing file (or inline YAML), else the packaged config it names.

    Raises :class:`~rmvsnet.errors.InputError` for a name that is neither a file nor a packaged config.

    Example:
        >>> resolve("synthetic") == str(CONFIG_DIR / "synthetic.yaml")
        True
        >>> resolve("configs/ablation/wta.yaml") == str(CONFIG_DIR / "ablation" / "wta.yaml")
        True
    """
    if not isinstance(value, str) or os.path.isfile(value) or not _looks_like_name(value):
        return value  # a Path object is a path: jsonargparse reports it if it is missing
    name = value.replace(os.sep, "/")
    for prefix in ("./", "configs/"):
        name = name.removeprefix(prefix)
    for suffix in _SUFFIXES:
        name = name.removesuffix(suffix)
    path = CONFIG_DIR / f"{name}.yaml"
    if name and ".." not in name.split("/") and path.is_file():
        return str(path)
    raise InputError(f"no such config file, nor a packaged config of that name; expected a YAML file or one of: "
                     f"{', '.join(available())}", path=value)


def resolve_args(argv: list) -> list:
    """``argv`` with the value of every ``--config`` / ``-c`` passed through :func:`resolve`.

    Example:
        >>> resolve_args(["fit", "--config=synthetic", "-c", "ablation/wta", "--trainer.max_steps", "1"]) == [
        ...     "fit", f"--config={CONFIG_DIR / 'synthetic.yaml'}", "-c", str(CONFIG_DIR / "ablation" / "wta.yaml"),
        ...     "--trainer.max_steps", "1"]
        True
    """
    out = list(argv)
    for i, arg in enumerate(out):
        if arg in ("--config", "-c") and i + 1 < len(out):
            out[i + 1] = resolve(out[i + 1])
        elif arg.startswith("--config="):
            out[i] = "--config=" + resolve(arg.removeprefix("--config="))
    return out
