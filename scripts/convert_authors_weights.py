"""Convert the R-MVSNet authors' DTU weights (the PyTorch ``state_dict`` port of their TensorFlow release,
126 tensors) into an rmvsnet weights file for :class:`rmvsnet.models.authors.AuthorsRMVSNet`.

    python scripts/convert_authors_weights.py RMVSNet-pretrained.pth rmvsnet/weights/rmvsnet_authors_dtu.pt

Every source tensor is renamed by :func:`convert_key` and loaded strictly (no tensor left over, none
missing, shapes equal); the output is float32 in the ``rmvsnet-weights-v1`` format.
"""

from __future__ import annotations

import argparse
import hashlib
import re
import sys
from pathlib import Path

import torch

from rmvsnet.errors import InputError
from rmvsnet.models.authors import AuthorsRMVSNet
from rmvsnet.weights import save_weights

# the release's level names → ours (rmvsnet.models.authors.UNetFeatureNet)
_UP = {"5": "up3", "6": "up2", "7": "up1", "8": "up0"}
_GRU = {"gate_conv": "gates", "reset_gate_norm": "reset_norm", "update_gate_norm": "update_norm",
        "output_conv": "candidate", "output_norm": "candidate_norm"}


def _feature_block(level: str, j: str) -> str:
    """``convL_j`` → our block path inside the feature net."""
    L, k = int(level), int(j)
    if L == 0:
        return f"full.{k - 1}"
    if 1 <= L <= 4:
        return f"down{L}.{k}"
    if level in _UP:
        return f"{_UP[level]}.up" if k == 0 else f"{_UP[level]}.fuse.{k - 1}"
    if L == 9:
        return f"head.{k}"
    if L == 10:
        return f"head.{3 + k}"
    raise KeyError(level)


def convert_key(key: str) -> str:
    """Name of a source tensor in our model.

    Example:
        >>> convert_key("feature_extractor.conv6_0.1.bias")
        'net.feature_net.up2.up.norm.bias'
        >>> convert_key("feature_extractor.conv10_2.weight"), convert_key("gru2.output_norm.weight")
        ('net.feature_net.head.5.weight', 'net.regularizer.cells.1.candidate_norm.weight')
    """
    m = re.fullmatch(r"feature_extractor\.conv(\d+)_(\d+)\.(?:(\d)\.)?(weight|bias)", key)
    if m:
        level, j, part, param = m.groups()
        block = _feature_block(level, j)
        if part is None:  # conv10_2: a plain convolution
            return f"net.feature_net.{block}.{param}"
        return f"net.feature_net.{block}.{'conv' if part == '0' else 'norm'}.{param}"
    m = re.fullmatch(r"gru(\d)\.(\w+)\.(weight|bias)", key)
    if m and m.group(2) in _GRU:
        return f"net.regularizer.cells.{int(m.group(1)) - 1}.{_GRU[m.group(2)]}.{m.group(3)}"
    m = re.fullmatch(r"prob_conv\.(weight|bias)", key)
    if m:
        return f"net.regularizer.score.{m.group(1)}"
    raise KeyError(f"unknown tensor {key!r}")


def convert_state(src: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """Renamed float32 copy of ``src``; raises InputError on an unknown, duplicate or mis-shaped tensor."""
    target = AuthorsRMVSNet().state_dict()
    out = {}
    for k, v in src.items():
        try:
            name = convert_key(k)
        except KeyError as e:
            raise InputError(str(e.args[0])) from None
        if name in out:
            raise InputError(f"two source tensors map to {name}")
        if name not in target or tuple(target[name].shape) != tuple(v.shape):
            want = tuple(target[name].shape) if name in target else "no such tensor"
            raise InputError(f"{k} {tuple(v.shape)} does not fit {name} ({want})")
        out[name] = v.detach().float().clone()
    missing = sorted(set(target) - set(out))
    if missing:
        raise InputError(f"{len(missing)} model tensors have no source, e.g. {missing[0]}")
    return out


def convert(src_path: str | Path, out_path: str | Path) -> AuthorsRMVSNet:
    src_path = Path(src_path)
    try:
        src = torch.load(src_path, map_location="cpu", weights_only=True)
    except Exception as e:
        raise InputError(f"cannot read a PyTorch state dict ({e.__class__.__name__})", src_path) from None
    if not isinstance(src, dict):
        raise InputError("expected a state dict (name → tensor)", src_path)
    model = AuthorsRMVSNet()
    model.load_state_dict(convert_state(src), strict=True)
    digest = hashlib.sha256(src_path.read_bytes()).hexdigest()
    meta = {
        "source": "R-MVSNet authors' TensorFlow release (github.com/YoYo000/MVSNet), DTU-trained; PyTorch port "
                  "github.com/leejaeyong7/RMVSNet-Pytorch (RMVSNet-pretrained.pth); MIT licence, see "
                  "LICENSE.authors_dtu",
        "source_sha256": digest,
        "source_tensors": len(src),
        "training": "DTU, 640x512, N=3, D=128 uniform planes, 100k steps (paper)",
    }
    save_weights(out_path, model, AuthorsRMVSNet.regularizer_name, meta)
    return model


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("src", help="RMVSNet-pretrained.pth (PyTorch state dict, 126 tensors)")
    p.add_argument("out", help="output .pt (rmvsnet-weights-v1)")
    args = p.parse_args(argv)
    try:
        model = convert(args.src, args.out)
    except InputError as e:
        print(f"convert_authors_weights: error: {e}", file=sys.stderr)
        return 2
    print(f"wrote {args.out}: {sum(t.numel() for t in model.state_dict().values())} parameters")
    return 0


if __name__ == "__main__":
    sys.exit(main())
