"""MonoMVSNet: monocular-prior-guided multi-view stereo."""

import logging

from .config import ModelConfig
from .models.monomvsnet import MonoMVSNet

logger = logging.getLogger("monomvsnet")

__all__ = ["ModelConfig", "MonoMVSNet"]
__version__ = "0.1.0"
