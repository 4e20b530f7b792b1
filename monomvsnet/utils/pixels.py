"""Images as the package passes them: uint8 pixels in [0, 255], or floats in [0, 1].

The loaders hand un-augmented images over as the files' uint8 pixels (a quarter of float32's bytes: a
21-view Tanks-and-Temples sample at 1920x1024 holds 124 MB instead of 495 MB) and augmented ones as
float32. The network converts uint8 where it reads a view, by the same arithmetic as
:func:`monomvsnet.data.common.to_float_image` (a multiplication by :data:`PIXEL_SCALE` in float32), so a
uint8 image and its float conversion give the same outputs bit for bit.
"""

from __future__ import annotations

import struct

import torch

# The float32 nearest to 1/255: uint8 pixels times this, in float32, are the package's [0, 1] images.
PIXEL_SCALE: float = struct.unpack("f", struct.pack("f", 1.0 / 255.0))[0]


def unit_images(images: torch.Tensor) -> torch.Tensor:
    """uint8 ``[..., 3, H, W]`` -> float32 in [0, 1] (times :data:`PIXEL_SCALE`); floats as they are."""
    if images.dtype == torch.uint8:
        return images.to(torch.float32).mul_(PIXEL_SCALE)
    return images


def uint8_image(image: torch.Tensor) -> torch.Tensor:
    """``[3, H, W]`` uint8 or float in [0, 1] -> uint8 ``[H, W, 3]`` on the CPU (floats rounded; the loaders'
    float images come from uint8 exactly, so rounding gives their pixels back)."""
    if image.dtype != torch.uint8:
        image = (image.float().clamp(0, 1) * 255).round().to(torch.uint8)
    return image.permute(1, 2, 0).cpu()


def check_image_dtype(images: torch.Tensor, name: str = "images") -> None:
    """Raise a ValueError naming ``name`` unless ``images`` is uint8 or floating point."""
    if images.dtype != torch.uint8 and not images.dtype.is_floating_point:
        raise ValueError(f"{name}: expected uint8 pixels or floats in [0, 1], got {images.dtype}")
