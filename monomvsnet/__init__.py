"""MonoMVSNet: monocular-prior-guided multi-view stereo.

The public API is what ``__all__`` names: :func:`load_model` (a trained network from a checkpoint),
:class:`MonoMVSNet` (the network) and :class:`ModelConfig` (its config). The modules below the package
(``monomvsnet.models.checkpoint``, ``monomvsnet.inference.config``, ...) are internal and may change.
"""

import logging

from .config.model import ModelConfig

logger = logging.getLogger("monomvsnet")

__all__ = ["ModelConfig", "MonoMVSNet", "load_model"]
__version__ = "0.1.0"


def __getattr__(name: str):
    # Imported on first use, so that ``import monomvsnet.<module>`` does not load torch by itself: the
    # fusion console script (monomvsnet.fusion.cli) sets OMP_WAIT_POLICY before torch loads.
    if name == "MonoMVSNet":
        from .models.monomvsnet import MonoMVSNet

        return MonoMVSNet
    if name == "load_model":
        from .models.checkpoint import load_model

        return load_model
    raise AttributeError(f"module 'monomvsnet' has no attribute {name!r}")
