"""Image sizes in the loaders: checks (all views of a sample alike, multiples of the network's
:data:`~monomvsnet.config.model.SIZE_MULTIPLE`, large enough for it), the aspect-preserving fit under a
maximum, and the resize of an image together with its K (bilinear) or of a map (nearest).
"""

from __future__ import annotations

import os
from collections.abc import Sequence

import cv2
import numpy as np

from ..config.model import SIZE_MULTIPLE
from .io import MVSFormatError

PathLike = str | os.PathLike


def check_same_size(images: Sequence[np.ndarray], paths: Sequence[PathLike], note: str = "") -> None:
    """Raise MVSFormatError naming the first image whose size differs from the reference's (view 0);
    ``note`` says what was done to the images before (e.g. " after cropping")."""
    h, w = images[0].shape[:2]
    for img, path in zip(images[1:], paths[1:]):
        if img.shape[:2] != (h, w):
            raise MVSFormatError(
                path,
                f"image is {img.shape[1]}x{img.shape[0]}{note}, but the reference "
                f"{os.fspath(paths[0])} is {w}x{h}; all views of a sample must have the same size",
            )


def check_size_multiple(image: np.ndarray, path: PathLike, base: int = SIZE_MULTIPLE) -> None:
    """Raise MVSFormatError unless the image's width and height are multiples of ``base``."""
    h, w = image.shape[:2]
    if h % base or w % base:
        raise MVSFormatError(
            path, f"image is {w}x{h}; this loader does not resize, and the model needs multiples of {base}"
        )


def check_network_size(
    path: PathLike, width: int, height: int, new_w: int, new_h: int, rule: str, base: int = SIZE_MULTIPLE
) -> None:
    """Raise MVSFormatError naming the image unless the size the loader gives it (``new_w x new_h``,
    by ``rule``, e.g. "resized under 1216x896") is at least ``base`` pixels in each dimension."""
    if new_w < base or new_h < base:
        raise MVSFormatError(
            path,
            f"image is {width}x{height}, {rule} {new_w}x{new_h}: too small for the network, which needs at "
            f"least {base} pixels in each dimension",
        )


def floor_to_multiple(x: float, base: int = SIZE_MULTIPLE) -> int:
    """Largest multiple of ``base`` not above ``x`` (``x // base * base`` as the reference computes it)."""
    return int(x // base * base)


def fit_size(
    width: int,
    height: int,
    max_w: float | None,
    max_h: float | None,
    base: int = SIZE_MULTIPLE,
    path: PathLike | None = None,
) -> tuple[int, int]:
    """Aspect-preserving size under a maximum, each side then floored to a multiple of ``base``.

    One scale ``min(max_h / h, max_w / w)`` when the image exceeds the maximum (None = no limit),
    else 1; the reference's ``scale_mvs_input`` of tanks.py (1920x1080 under 1216x896 -> 1216x640).

    Raises:
        MVSFormatError: (``path`` given) a side would be below ``base``, naming the image and sizes.
        ValueError: (no ``path``) the same.
    """
    max_w = float("inf") if max_w is None else max_w
    max_h = float("inf") if max_h is None else max_h
    if height > max_h or width > max_w:
        scale = 1.0 * max_h / height
        if scale * width > max_w:
            scale = 1.0 * max_w / width
        size = floor_to_multiple(scale * width, base), floor_to_multiple(scale * height, base)
    else:
        size = floor_to_multiple(width, base), floor_to_multiple(height, base)
    if path is not None:
        limit = "" if max_w == max_h == float("inf") else f" under {max_w:g}x{max_h:g}"
        check_network_size(path, width, height, *size, f"fitted{limit} to multiples of {base} gives", base)
    if min(size) <= 0:
        raise ValueError(f"a {width}x{height} image under {max_w}x{max_h} leaves no {base}-pixel multiple")
    return size


def scale_intrinsics_xy(K: np.ndarray, sx: float, sy: float) -> np.ndarray:
    """K of an image resized by (sx, sy): row 0 times sx, row 1 times sy (the reference's rule; under
    the integer pixel-centre convention it is off by (s - 1) / 2 pixel, as geometry.py explains)."""
    K = np.array(K, dtype=np.float64)
    K[0] *= sx
    K[1] *= sy
    return K


def resize_view(image: np.ndarray, K: np.ndarray, width: int, height: int) -> tuple[np.ndarray, np.ndarray]:
    """Bilinear cv2 resize of an image to ``width x height`` and its K, rows scaled separately."""
    h, w = image.shape[:2]
    if (w, h) == (width, height):
        return image, np.array(K, dtype=np.float64)
    if width <= 0 or height <= 0:
        raise ValueError(f"cannot resize a {w}x{h} image to {width}x{height}")
    out = cv2.resize(image, (width, height), interpolation=cv2.INTER_LINEAR)
    return out, scale_intrinsics_xy(K, width / w, height / h)


def nearest_resize(x: np.ndarray, width: int, height: int) -> np.ndarray:
    """Nearest resize that agrees with :func:`scale_intrinsics_xy`: output pixel u takes input pixel
    round(u w / width). For integer down-sampling factors this is cv2.INTER_NEAREST (top-left pixel)."""
    h, w = x.shape[:2]
    if (w, h) == (width, height):
        return x
    cols = np.minimum(np.rint(np.arange(width) * (w / width)).astype(np.int64), w - 1)
    rows = np.minimum(np.rint(np.arange(height) * (h / height)).astype(np.int64), h - 1)
    return np.ascontiguousarray(x[rows[:, None], cols[None, :]])
