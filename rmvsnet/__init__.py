"""rmvsnet: R-MVSNet (Yao et al., CVPR 2019) as a Kornia-based differentiable multi-view stereo toolkit.

Sub-packages: :mod:`rmvsnet.geometry` (pure differentiable geometry), :mod:`rmvsnet.models`
(nn.Modules), :mod:`rmvsnet.data` (formats, scenes, synthetic scenes), :mod:`rmvsnet.pipeline`
(depth → refine → filter → fuse → evaluate), :mod:`rmvsnet.lightning` (training).
"""

__version__ = "0.1.0"

__all__ = ["__version__", "load_pretrained"]


def load_pretrained(regularizer: str = "gru", path=None):
    """The network with the shipped weights (see :func:`rmvsnet.weights.load_pretrained`)."""
    from rmvsnet.weights import load_pretrained as _load

    return _load(regularizer, path)
