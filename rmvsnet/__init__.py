"""rmvsnet: R-MVSNet as a Kornia-based differentiable multi-view stereo toolkit."""

__version__ = "0.1.0"
