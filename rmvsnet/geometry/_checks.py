"""Shape checks at the door of every public geometry function."""

from __future__ import annotations

import torch

from rmvsnet.errors import InputError


def check_shape(x: torch.Tensor, shape: list[str | int], name: str) -> None:
    """Raise a clear error when ``x`` does not match ``shape``.

    ``shape`` entries are ints (exact sizes) or strings (free sizes; equal names are not enforced
    here, callers compare them explicitly). ``"*"`` as the first entry allows leading dims.
    """
    if not isinstance(x, torch.Tensor):
        raise TypeError(f"{name}: expected a torch.Tensor, got {type(x).__name__}")
    dims = list(shape)
    if dims and dims[0] == "*":
        dims = dims[1:]
        if x.dim() < len(dims):
            raise InputError(f"{name} must have shape (*, {', '.join(map(str, dims))}), got {tuple(x.shape)}")
        actual = list(x.shape[x.dim() - len(dims):])
    else:
        if x.dim() != len(dims):
            raise InputError(f"{name} must have shape ({', '.join(map(str, dims))}), got {tuple(x.shape)}")
        actual = list(x.shape)
    for want, got in zip(dims, actual, strict=True):
        if isinstance(want, int) and want != got:
            raise InputError(f"{name} must have shape ({', '.join(map(str, shape))}), got {tuple(x.shape)}")
