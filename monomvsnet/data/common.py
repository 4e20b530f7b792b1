"""Shared pieces of the MVS loaders: the sample format, configs, scan lists, view selection, resizing.

Every loader of :mod:`monomvsnet.data` returns the same sample, a dict of tensors that the default
``DataLoader`` collate batches and that ``MonoMVSNet.forward`` and ``MonoMVSLoss`` consume directly:

* ``images`` float32 ``[V, 3, H, W]``: RGB in [0, 1], view 0 is the reference; train-mode
  augmentations are applied, ImageNet normalisation is not (the model does it per ``input_norm``).
* ``edge_images`` float32 ``[3, H, W]``: the un-augmented reference image in [0, 1] (edge network input).
* ``intrinsics`` float32 ``[V, 3, 3]``: K of the full ``H x W`` image, after every crop and resize.
* ``extrinsics`` float32 ``[V, 4, 4]``: world-to-camera, translation scaled with the scene.
* ``depth_range`` float32 ``[2]``: (d_min, d_max) of the reference, by the dataset's rule.
* ``depth_gt`` / ``mask`` (only where the dataset has ground truth): lists of 4 float32 maps
  ``[H/8, W/8], [H/4, W/4], [H/2, W/2], [H, W]`` (coarse to fine); a coarse map takes the top-left
  pixel of each block (``cv2.INTER_NEAREST``), which under the package's pixel-centre convention is
  exactly the pixel that the stage intrinsics (K rows 0-1 divided by the factor) describe. ``mask``
  is {0, 1}.
* ``view_ids`` int64 ``[V]``, ``scan`` str, ``ref_id`` int.

Randomness: a loader never touches a global RNG. Sample ``index`` of epoch ``e`` draws from
``np.random.default_rng([seed, e, index])``, so a sample is reproducible whatever worker loads it;
call :meth:`MVSDataset.set_epoch` before each epoch for fresh draws (the DataLoader copies the dataset
into its workers when an iterator is created, so this works unless ``persistent_workers=True``).

Errors: every problem with the data is a :class:`~monomvsnet.data.io.MVSFormatError` naming the file
(a malformed or inconsistent file, an image too small for the network) and every problem with the
loader's settings a :class:`~monomvsnet.config.io.ConfigError`; both are
:class:`~monomvsnet.utils.errors.UserError`, also when raised in a DataLoader worker. Missing files are
FileNotFoundErrors naming them.
"""

from __future__ import annotations

import errno
import logging
import os
from collections.abc import Sequence
from dataclasses import dataclass
from typing import ClassVar

import cv2
import numpy as np
import torch
from torch.utils.data import Dataset

from ..config.io import ConfigError
from ..config.model import SIZE_MULTIPLE
from ..config.resources import split_list
from .cams import CAM_NUM_DEPTH, CamFile, depth_range_from_cam
from .io import MVSFormatError, imread_checked, read_pfm
from .pairs import read_pair_file

logger = logging.getLogger(__name__)

STAGE_FACTORS = (8, 4, 2, 1)  # coarse to fine, as the model's four stages

PathLike = str | os.PathLike


@dataclass
class MVSDataConfig:
    """Fields every loader has.

    Attributes:
        root: dataset folder (the layout is described by each loader).
        scans: scan / scene names, or the path of a list file with one name per line.
        num_views: V, reference included.
        mode: "train" (random views, scale and colour augmentation), "val" (deterministic) or "test".
        seed: base seed of the per-sample generators.
    """

    MODES: ClassVar[tuple[str, ...]] = ("train", "val")

    root: str
    scans: Sequence[str] | str | None
    num_views: int = 5
    mode: str = "train"
    seed: int = 0

    def __post_init__(self) -> None:
        if self.mode not in self.MODES:
            raise ConfigError(
                f"{type(self).__name__}.mode must be one of {self.MODES}, got {self.mode!r}", key="mode"
            )
        if int(self.num_views) < 2:
            raise ConfigError(
                f"{type(self).__name__}.num_views must be >= 2 (the reference and at least one source), "
                f"got {self.num_views}",
                key="num_views",
            )


def read_scan_list(scans: Sequence[str] | PathLike | None) -> list[str]:
    """Scan names from an explicit list or from a list file (one per line, blank lines and # comments
    ignored). A list file is found by :func:`monomvsnet.config.resources.split_list`: the path as given, else
    (``datasets/dtu/train.txt``) the split list shipped in the package.

    Raises:
        ConfigError: the list file does not exist, the list is empty or None.
    """
    if scans is None:
        raise ConfigError("no scans given: pass a list of scan names or the path of a list file", key="scans")
    if isinstance(scans, str | os.PathLike):
        path = os.fspath(split_list(scans))
        with open(path, encoding="utf-8") as f:
            names = [line.split("#")[0].strip() for line in f]
        names = [n for n in names if n]
        if not names:
            raise ConfigError(f"{path}: the scan list file is empty", key="scans")
        return names
    names = [str(s) for s in scans]
    if not names:
        raise ConfigError("empty scan list: give at least one scan name or a list file", key="scans")
    return names


def read_pairs(path: PathLike, available: set[int], where: str) -> list[tuple[int, list[int]]]:
    """Read ``pair.txt`` and check that every view it names exists.

    Args:
        path: the pair file.
        available: view ids that have the files the loader needs (e.g. a camera file).
        where: what ``available`` was taken from, for the message (e.g. the cams folder).

    Raises:
        FileNotFoundError: no pair file.
        MVSFormatError: a malformed file, or a view id that is not in ``available``.
    """
    if not os.path.isfile(path):
        raise FileNotFoundError(errno.ENOENT, "pair file not found", os.fspath(path))
    pairs = read_pair_file(path)
    for ref, srcs in pairs:
        for vid in [ref, *srcs]:
            if vid not in available:
                role = f"view {ref}" if vid == ref else f"view {vid} (a source of view {ref})"
                raise MVSFormatError(path, f"{role} does not exist in {where}")
    return pairs


def view_ids_in(folder: PathLike, suffix: str) -> set[int]:
    """Ids of the files ``{id:08d}{suffix}`` (any zero padding) in ``folder``; empty if it is missing."""
    if not os.path.isdir(folder):
        return set()
    out = set()
    for name in os.listdir(folder):
        stem = name[: -len(suffix)] if name.endswith(suffix) else ""
        if stem.isdigit():
            out.add(int(stem))
    return out


def _listed(items: Sequence[str], limit: int = 10) -> str:
    shown = ", ".join(items[:limit])
    return shown + (f" and {len(items) - limit} more" if len(items) > limit else "")


def fit_sources(
    pairs: list[tuple[int, list[int]]], num_views: int, policy: str, scan: str, pair_path: PathLike
) -> list[tuple[int, list[int]]]:
    """Apply a dataset's rule for references with fewer than ``num_views - 1`` sources.

    Nothing is dropped or repeated without a word: "pad" and "skip" log one warning per scan naming
    the views and their source counts, "error" raises.

    Args:
        policy: "pad" (repeat the first source, the DTU test rule; a reference without any source is
            left out), "skip" (leave the reference out, the BlendedMVS rule) or "error".

    Raises:
        MVSFormatError: policy "error" and a reference with too few (or no) sources, naming the pair
            file, the scan, the reference and the counts.
    """
    if policy not in ("pad", "skip", "error"):
        raise ValueError(f"policy must be 'pad', 'skip' or 'error', got {policy!r}")
    need = num_views - 1
    out, dropped, padded = [], [], []
    for ref, srcs in pairs:
        if len(srcs) >= need:
            out.append((ref, list(srcs)))
            continue
        if policy == "error":
            have = "no source views" if not srcs else f"{len(srcs)} source views"
            raise MVSFormatError(
                pair_path,
                f"scan {scan} view {ref} has {have}, num_views={num_views} needs {need}; "
                + ("lower num_views or allow padding" if srcs else "remove the view or allow padding"),
                key="num_views",
            )
        if policy == "skip" or not srcs:
            dropped.append(f"view {ref} ({len(srcs)})")
            continue
        padded.append(f"view {ref} ({len(srcs)})")
        out.append((ref, srcs + [srcs[0]] * (need - len(srcs))))
    if padded:
        logger.warning(
            "%s: scan %s: %d view(s) have fewer than the %d source views num_views=%d needs; their first "
            "source is repeated: %s",
            pair_path, scan, len(padded), need, num_views, _listed(padded),
        )  # fmt: skip
    if dropped:
        logger.warning(
            "%s: scan %s: %d view(s) with fewer than the %d source views num_views=%d needs are left out "
            "(source counts in brackets): %s",
            pair_path, scan, len(dropped), need, num_views, _listed(dropped),
        )  # fmt: skip
    return out


def view_selection_score(
    points: np.ndarray,
    centre_a: np.ndarray,
    centre_b: np.ndarray,
    theta0: float = 5.0,
    sigma1: float = 1.0,
    sigma2: float = 10.0,
) -> np.ndarray:
    """MVSNet's view-selection weight G(theta) of points seen by two cameras (Yao et al., ECCV 2018, Eq. 7).

    ``theta`` is the triangulation angle (degrees) at each point between the rays to the two camera
    centres; ``G = exp(-(theta - theta0)^2 / (2 sigma^2))`` with ``sigma = sigma1`` for ``theta <= theta0``
    and ``sigma2`` above. A pair's score is the sum of G over the points both views see.

    Args:
        points: ``[..., 3]`` world points.
        centre_a, centre_b: camera centres, broadcastable to ``points``.
        theta0, sigma1, sigma2: the score's parameters (degrees; MVSNet's values by default).

    Returns:
        ``[...]`` the weight of each point.
    """
    ray_a, ray_b = centre_a - points, centre_b - points
    cos = np.sum(ray_a * ray_b, -1) / (np.linalg.norm(ray_a, axis=-1) * np.linalg.norm(ray_b, axis=-1))
    theta = np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))
    sigma = np.where(theta <= theta0, sigma1, sigma2)
    return np.exp(-((theta - theta0) ** 2) / (2 * sigma**2))


def choose_sources(srcs: Sequence[int], count: int, rng: np.random.Generator | None) -> list[int]:
    """``count`` sources: the first ones (``rng`` None) or a random subset in drawn order."""
    if rng is None:
        return list(srcs[:count])
    picks = rng.choice(len(srcs), size=count, replace=False)
    return [int(srcs[i]) for i in picks]


def choose_views(
    ref: int,
    srcs: Sequence[int],
    num_views: int,
    scale_range: Sequence[float] = (1.0, 1.0),
    rng: np.random.Generator | None = None,
) -> tuple[list[int], float]:
    """Views of a sample and its scene scale: the reference and its first ``num_views - 1`` sources
    with scale 1 (``rng`` None: val/test), else a random subset of the sources and ``s ~ U(scale_range)``."""
    if rng is None:
        return [ref, *srcs[: num_views - 1]], 1.0
    picked = choose_sources(srcs, num_views - 1, rng)
    return [ref, *picked], float(rng.uniform(*scale_range))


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


def pyramid(x: np.ndarray) -> list[np.ndarray]:
    """Per-stage maps of a full-resolution ``[H, W]`` map, coarse to fine: the top-left pixel of each
    8x8, 4x4 and 2x2 block (cv2.INTER_NEAREST to (W // f, H // f)) and the map itself."""
    h, w = x.shape
    return [np.ascontiguousarray(x[::f, ::f][: h // f, : w // f]) for f in STAGE_FACTORS]


def read_mask_png(path: PathLike, threshold: float) -> np.ndarray:
    """float32 {0, 1} mask: greyscale PNG value > ``threshold``.

    Raises:
        FileNotFoundError: no such file.
        MVSFormatError: OpenCV cannot decode it.
    """
    grey = imread_checked(path, cv2.IMREAD_GRAYSCALE, "mask", "the mask image")
    return (grey > threshold).astype(np.float32)


def depth_range_of(
    cam: CamFile, cam_path: PathLike, mode: str, interval_scale: float = 1.0, num_depth: int = CAM_NUM_DEPTH
) -> tuple[float, float]:
    """:func:`~monomvsnet.data.cams.depth_range_from_cam`, a failure re-raised as an MVSFormatError naming
    the camera file."""
    try:
        return depth_range_from_cam(cam, interval_scale, num_depth, mode)
    except ValueError as exc:
        raise MVSFormatError(cam_path, str(exc)) from None


def read_depth(path: PathLike) -> np.ndarray:
    """[H, W] float32 depth from a greyscale PFM.

    Raises:
        FileNotFoundError: no such file.
        MVSFormatError: a malformed PFM or a colour ("PF") one.
    """
    name = os.fspath(path)
    if not os.path.isfile(name):
        raise FileNotFoundError(errno.ENOENT, "depth file not found", name)
    depth = read_pfm(path)
    if depth.ndim != 2:
        raise MVSFormatError(path, f"expected a greyscale depth map, found {depth.shape[2]} channels")
    return depth


def to_float_image(rgb: np.ndarray) -> np.ndarray:
    """[H, W, 3] uint8 -> float32 in [0, 1]."""
    return np.multiply(rgb, np.float32(1.0 / 255.0), dtype=np.float32)


def make_sample(
    images: Sequence[np.ndarray],
    edge_image: np.ndarray,
    intrinsics: Sequence[np.ndarray],
    extrinsics: Sequence[np.ndarray],
    depth_range: tuple[float, float],
    view_ids: Sequence[int],
    scan: str,
    ref_id: int,
    depth: np.ndarray | None = None,
    mask: np.ndarray | None = None,
) -> dict:
    """Assemble the sample dict of the module docstring from [H, W, 3] float images in [0, 1] and
    full-resolution cameras; ``depth``/``mask`` ``[H, W]`` become the per-stage lists."""

    sample = {
        # One copy into a V,3,H,W array (stacking per-view tensors would copy twice).
        "images": torch.from_numpy(
            np.asarray(np.stack([img.transpose(2, 0, 1) for img in images]), dtype=np.float32)
        ),
        "edge_images": torch.from_numpy(
            np.ascontiguousarray(edge_image.transpose(2, 0, 1), dtype=np.float32)
        ),
        "intrinsics": torch.from_numpy(np.stack(intrinsics).astype(np.float32)),
        "extrinsics": torch.from_numpy(np.stack(extrinsics).astype(np.float32)),
        "depth_range": torch.tensor(depth_range, dtype=torch.float32),
        "view_ids": torch.tensor(list(view_ids), dtype=torch.int64),
        "scan": scan,
        "ref_id": int(ref_id),
    }
    if depth is not None:
        depth = depth.astype(np.float32)
        mask = (depth > 0).astype(np.float32) if mask is None else mask.astype(np.float32)
        sample["depth_gt"] = [torch.from_numpy(d) for d in pyramid(depth)]
        sample["mask"] = [torch.from_numpy(m) for m in pyramid(mask)]
    return sample


class MVSDataset(Dataset):
    """Base of the loaders: a list of ``metas`` and a per-sample generator.

    Subclasses fill ``self.metas`` in ``__init__`` and implement :meth:`load`.
    """

    config_class: ClassVar[type[MVSDataConfig]] = MVSDataConfig

    def __init__(self, config: MVSDataConfig) -> None:
        if not isinstance(config, self.config_class):
            raise TypeError(f"{type(self).__name__} needs a {self.config_class.__name__}, got {type(config)}")
        self.config = config
        self.epoch = 0
        self.metas: list = []

    def set_epoch(self, epoch: int) -> None:
        """Select the epoch whose random draws the following samples use."""
        self.epoch = int(epoch)

    def rng(self, index: int) -> np.random.Generator:
        """The generator of sample ``index`` in the current epoch."""
        return np.random.default_rng([int(self.config.seed), self.epoch, int(index)])

    def __len__(self) -> int:
        return len(self.metas)

    def __getitem__(self, index: int) -> dict:
        if not 0 <= index < len(self.metas):
            raise IndexError(f"{type(self).__name__}: index {index} out of range 0..{len(self.metas) - 1}")
        rng = self.rng(index) if self.config.mode == "train" else None
        return self.load(self.metas[index], rng)

    def load(self, meta, rng: np.random.Generator | None) -> dict:
        """Build the sample of one meta entry; ``rng`` is None outside train mode."""
        raise NotImplementedError

    def _check_not_empty(self, what: str, key: str | None = None) -> None:
        """Raise a ConfigError naming ``what`` (and the config field ``key`` as data) if no sample is left."""
        if not self.metas:
            raise ConfigError(f"{type(self).__name__}: no samples in {what}", key=key)
        logger.info("%s (%s): %d samples", type(self).__name__, self.config.mode, len(self.metas))
