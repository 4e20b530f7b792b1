"""MonoMVSNet: monocular-prior-guided multi-view stereo."""

import logging

logger = logging.getLogger("monomvsnet")
