"""Photometric training augmentations with explicit generators.

They re-create the reference's torchvision operations on PIL images (DTU: ColorJitter with factors
shared by all views + random gamma on the float tensor; BlendedMVS: per-view brightness/contrast
jitter + motion blur) with OpenCV: like PIL, the colour operations work on uint8 RGB and round and
saturate after each step (PIL's HSV uses hue 0..255, which is OpenCV's ``*_FULL`` HSV). Gamma and blur
work on float images in [0, 1]. Small rounding differences to PIL remain (e.g. PIL rounds the
contrast mean to an integer grey level, OpenCV's HSV conversion is not PIL's).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

_LEVELS = np.arange(256, dtype=np.float64)


def _lut(img: np.ndarray, values: np.ndarray) -> np.ndarray:
    return cv2.LUT(img, np.clip(np.rint(values), 0, 255).astype(np.uint8))


def _grey(img: np.ndarray) -> np.ndarray:
    # ITU-R 601-2 luma (0.299, 0.587, 0.114), as PIL's "L" conversion.
    return cv2.cvtColor(img, cv2.COLOR_RGB2GRAY)


def adjust_brightness(img: np.ndarray, factor: float) -> np.ndarray:
    """uint8 RGB times ``factor`` (0 = black, 1 = unchanged)."""
    return _lut(img, _LEVELS * factor)


def adjust_contrast(img: np.ndarray, factor: float) -> np.ndarray:
    """uint8 RGB blended with its mean grey level (0 = uniform grey, 1 = unchanged)."""
    mean = float(_grey(img).mean())
    return _lut(img, mean + factor * (_LEVELS - mean))


def adjust_saturation(img: np.ndarray, factor: float) -> np.ndarray:
    """uint8 RGB blended with its greyscale image (0 = grey, 1 = unchanged)."""
    grey = cv2.cvtColor(_grey(img), cv2.COLOR_GRAY2RGB)
    return cv2.addWeighted(img, factor, grey, 1.0 - factor, 0.0)


def adjust_hue(img: np.ndarray, factor: float) -> np.ndarray:
    """uint8 RGB with the hue rotated by ``factor`` turns (``factor`` in [-0.5, 0.5]), in 1/256 steps."""
    shift = int(round(factor * 255.0))
    if shift == 0:
        return img
    hsv = cv2.cvtColor(img, cv2.COLOR_RGB2HSV_FULL)
    hsv[..., 0] = cv2.LUT(hsv[..., 0], ((np.arange(256) + shift) % 256).astype(np.uint8))
    return cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB_FULL)


def gamma_to_float(img: np.ndarray, gamma: float) -> np.ndarray:
    """uint8 RGB -> float32 ``(img / 255) ** gamma`` in [0, 1] (gamma after ToTensor, clipped)."""
    table = np.clip((_LEVELS / 255.0) ** gamma, 0.0, 1.0).astype(np.float32)
    return table[img]


_OPS = (adjust_brightness, adjust_contrast, adjust_saturation, adjust_hue)


@dataclass
class ColorJitterConfig:
    """DTU training colour augmentation (torchvision ColorJitter conventions).

    brightness/contrast/saturation b draw a factor from U[1 - b, 1 + b], hue h from U[-h, h]; the four
    operations run in one random order; then gamma ~ U(gamma) is applied and the result clipped.
    """

    brightness: float = 0.2
    contrast: float = 0.1
    saturation: float = 0.1
    hue: float = 0.05
    gamma: tuple[float, float] = (0.9, 1.1)


@dataclass(frozen=True)
class JitterParams:
    """One draw of :class:`ColorJitterConfig`: op order (indices into brightness, contrast, saturation,
    hue), the four factors and gamma."""

    order: tuple[int, ...]
    factors: tuple[float, float, float, float]
    gamma: float


def sample_color_jitter(cfg: ColorJitterConfig, rng: np.random.Generator) -> JitterParams:
    """Draw the jitter parameters that all views of one DTU sample share."""
    order = tuple(int(i) for i in rng.permutation(4))
    factors = (
        float(rng.uniform(1 - cfg.brightness, 1 + cfg.brightness)),
        float(rng.uniform(1 - cfg.contrast, 1 + cfg.contrast)),
        float(rng.uniform(1 - cfg.saturation, 1 + cfg.saturation)),
        float(rng.uniform(-cfg.hue, cfg.hue)),
    )
    return JitterParams(order, factors, float(rng.uniform(*cfg.gamma)))


def apply_color_jitter(img: np.ndarray, params: JitterParams) -> np.ndarray:
    """Colour jitter of a uint8 RGB image in ``params.order``, then gamma; returns float32 in [0, 1]."""
    for i in params.order:
        img = _OPS[i](img, params.factors[i])
    return gamma_to_float(img, params.gamma)


def brightness_contrast_jitter(
    img: np.ndarray, rng: np.random.Generator, brightness: float = 0.5, contrast: float = 0.5
) -> np.ndarray:
    """BlendedMVS per-view jitter (ColorJitter(brightness, contrast)) of a uint8 RGB image: both factors
    and their order drawn from ``rng``; returns uint8."""
    b = float(rng.uniform(1 - brightness, 1 + brightness))
    c = float(rng.uniform(1 - contrast, 1 + contrast))
    if rng.random() < 0.5:
        return adjust_contrast(adjust_brightness(img, b), c)
    return adjust_brightness(adjust_contrast(img, c), b)


def motion_blur_kernel(mode: str, ksize: int) -> np.ndarray:
    """Gaussian-weighted line kernel ("h", "v", "diag_down", "diag_up"), variance ksize^2 / 16, sum 1."""
    center = (ksize - 1) // 2
    kernel = np.zeros((ksize, ksize))
    if mode == "h":
        kernel[center, :] = 1.0
    elif mode == "v":
        kernel[:, center] = 1.0
    elif mode == "diag_down":
        kernel = np.eye(ksize)
    elif mode == "diag_up":
        kernel = np.flip(np.eye(ksize), 0)
    else:
        raise ValueError(f"motion blur mode must be h, v, diag_down or diag_up, got {mode!r}")
    var = ksize * ksize / 16.0
    grid = np.repeat(np.arange(ksize)[:, None], ksize, axis=-1)
    kernel = kernel * np.exp(-(np.square(grid - center) + np.square(grid.T - center)) / (2.0 * var))
    return kernel / kernel.sum()


def motion_blur(img: np.ndarray, rng: np.random.Generator, max_kernel_size: int = 3) -> np.ndarray:
    """Random-direction motion blur of a float image with an odd kernel size in 1..max_kernel_size
    (1 = no blur)."""
    mode = ("h", "v", "diag_down", "diag_up")[int(rng.integers(4))]
    ksize = int(rng.integers(0, (max_kernel_size + 1) // 2)) * 2 + 1
    if ksize == 1:
        return img
    return cv2.filter2D(img, -1, motion_blur_kernel(mode, ksize).astype(np.float32))
