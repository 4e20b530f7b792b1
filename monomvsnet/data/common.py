"""Shared pieces of the MVS loaders: the sample format, the config every loader has, the per-file readers,
the base class. Scan lists and view selection are in :mod:`.views`, image sizes and resizing in :mod:`.sizes`.

Every loader of :mod:`monomvsnet.data` returns the same sample, a dict of tensors that the default
``DataLoader`` collate batches and that ``MonoMVSNet.forward`` and ``MonoMVSLoss`` consume directly:

* ``images`` ``[V, 3, H, W]`` RGB, view 0 is the reference: uint8, the pixels of the files (after any
  resize), where nothing augments them (test and val modes, train mode without augmentation); float32 in
  [0, 1] where train-mode augmentations were applied. ImageNet normalisation is not applied (the model
  does it per ``input_norm``); the model converts uint8 where it reads a view, with the arithmetic of
  :func:`to_float_image` (:mod:`monomvsnet.utils.pixels`), so both kinds give the same outputs.
* ``edge_images`` uint8 ``[3, H, W]``: the un-augmented reference image (edge network input).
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
from ..utils.pixels import PIXEL_SCALE
from .cams import CAM_NUM_DEPTH, CamFile, depth_range_from_cam
from .io import MVSFormatError, imread_checked, read_pfm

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
    """[H, W, 3] uint8 -> float32 in [0, 1]: times :data:`~monomvsnet.utils.pixels.PIXEL_SCALE` in float32
    (the model's conversion of uint8 images)."""
    return np.multiply(rgb, np.float32(PIXEL_SCALE), dtype=np.float32)


def _stack_images(images: Sequence[np.ndarray]) -> torch.Tensor:
    """``[H, W, 3]`` images -> ``[V, 3, H, W]`` in one copy: uint8 if all are uint8, else float32 in [0, 1]
    (uint8 ones among floats converted by :func:`to_float_image`)."""
    if not all(img.dtype == np.uint8 for img in images):
        images = [to_float_image(x) if x.dtype == np.uint8 else np.asarray(x, np.float32) for x in images]
    # One copy into a V,3,H,W array (stacking per-view tensors would copy twice).
    return torch.from_numpy(np.stack([img.transpose(2, 0, 1) for img in images]))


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
    """Assemble the sample dict of the module docstring from [H, W, 3] images (uint8, or float in [0, 1])
    and full-resolution cameras; ``depth``/``mask`` ``[H, W]`` become the per-stage lists."""

    sample = {
        "images": _stack_images(images),
        "edge_images": _stack_images([edge_image])[0],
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

    Subclasses fill ``self.metas`` in ``__init__`` and implement :meth:`load`. A test set (one that
    inference runs on, :data:`monomvsnet.data.registry.TEST_SETS`) also answers ``pair_file(scan)``: the
    scan's pair file, or its pairs where the loader computes them.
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
