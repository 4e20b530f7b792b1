"""Colour maps for depth and confidence images."""

from __future__ import annotations

import cv2
import numpy as np


def colorize(x: np.ndarray, valid: np.ndarray | None = None) -> np.ndarray:
    """Min-max viridis colour map of a 2-D map over its valid pixels, BGR uint8 for ``cv2.imwrite``.

    Args:
        x: ``[H, W]`` map.
        valid: ``[H, W]`` bool, the pixels that set the range (default: the finite ones).
    """
    valid = np.isfinite(x) if valid is None else valid
    lo, hi = (float(x[valid].min()), float(x[valid].max())) if valid.any() else (0.0, 1.0)
    scaled = np.clip((np.nan_to_num(x) - lo) / (hi - lo + 1e-8), 0, 1)
    return cv2.applyColorMap((scaled * 255).astype(np.uint8), cv2.COLORMAP_VIRIDIS)
