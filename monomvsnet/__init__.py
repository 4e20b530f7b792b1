"""MonoMVSNet: monocular-prior-guided multi-view stereo."""

import logging

from .config.model import ModelConfig

logger = logging.getLogger("monomvsnet")

__all__ = ["ModelConfig", "MonoMVSNet"]
__version__ = "0.1.0"


def __getattr__(name: str):
    # MonoMVSNet is imported on first use, so that ``import monomvsnet.<module>`` does not load torch by
    # itself: the fusion console script (monomvsnet.fusion.cli) sets OMP_WAIT_POLICY before torch loads.
    if name == "MonoMVSNet":
        from .models.monomvsnet import MonoMVSNet

        return MonoMVSNet
    raise AttributeError(f"module 'monomvsnet' has no attribute {name!r}")
