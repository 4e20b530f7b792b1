"""DTU loaders: the MVSNet-preprocessed training set and the 1600x1200 test set.

Training layout under ``root`` (``dtu_training`` plus CasMVSNet's ``Depths_raw``)::

    Cameras/pair.txt                              one view selection for every scan
    Cameras/train/{vid:08d}_cam.txt               one camera set for every scan, K for a W/4 x H/4 image
    Rectified/{scan}_train/rect_{vid+1:03d}_{light}_r5000.png    W x H RGB (640x512), light 0..6
    Depths_raw/{scan}/depth_map_{vid:04d}.pfm     raw depth (1600x1200 for 640x512 images)
    Depths_raw/{scan}/depth_visual_{vid:04d}.png  mask source (value > 10)

A sample is (scan, light, reference view); the raw GT of the reference is nearest-downsampled by 2
(top-left pixel) and centre-cropped to the image size: offsets ((h_raw/2 - H)/2, (w_raw/2 - W)/2),
rows 44..555 and columns 80..719 for DTU.

Test layout under ``root``: ``{scan}/pair.txt``, ``{scan}/images/{vid:08d}.jpg`` (``images_post/``
when present) and ``{scan}/cams/{vid:08d}_cam.txt`` with K for the full image.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import ClassVar

import cv2
import numpy as np

from ..config.model import SIZE_MULTIPLE
from .augment import ColorJitterConfig, apply_color_jitter, sample_color_jitter
from .cams import CAM_NUM_DEPTH, read_cam_file
from .common import (
    MVSDataConfig,
    MVSDataset,
    PathLike,
    depth_range_of,
    make_sample,
    read_depth,
    read_mask_png,
)
from .io import MVSFormatError, read_image
from .sizes import (
    check_network_size,
    check_same_size,
    check_size_multiple,
    floor_to_multiple,
    resize_view,
    scale_intrinsics_xy,
)
from .views import choose_views, fit_sources, read_pairs, read_scan_list, view_ids_in


def crop_raw_to_image(raw: np.ndarray, height: int, width: int, path: PathLike) -> np.ndarray:
    """DTU training GT: nearest downsample by 2 (cv2.INTER_NEAREST, top-left pixel) and centre crop.

    Args:
        raw: [h_raw, w_raw] raw depth or mask.
        height, width: image size H x W.
        path: the raw file, for the error message.

    Raises:
        MVSFormatError: the raw map is smaller than twice the image.
    """
    h, w = raw.shape[:2]
    half = cv2.resize(raw, (w // 2, h // 2), interpolation=cv2.INTER_NEAREST)
    oy, ox = (h // 2 - height) // 2, (w // 2 - width) // 2
    if oy < 0 or ox < 0:
        raise MVSFormatError(
            path,
            f"raw map is {w}x{h}, too small for a {width}x{height} image (needs >= {2 * width}x{2 * height})",
        )
    return np.ascontiguousarray(half[oy : oy + height, ox : ox + width])


@dataclass
class DTUTrainConfig(MVSDataConfig):
    """DTU training/validation set (``dtu_training`` layout).

    Attributes:
        interval_scale: factor on the file's depth interval (1.06 -> d_max 933.8 for DTU).
        num_depth: hypotheses the depth range spans: d_max = d_min + num_depth * interval * scale.
        lights: light indices; every (scan, view, light) is a sample.
        scale_range: train-mode scene scale s ~ U(range) on translations, depths and range.
        cam_scale: factor from the cam files' K to the image's (the files are for a 1/4 image).
        mask_threshold: depth_visual PNG value above which a pixel has GT.
        jitter: train-mode colour augmentation, shared by all views of a sample.
    """

    num_views: int = 5
    interval_scale: float = 1.06
    num_depth: int = CAM_NUM_DEPTH
    lights: tuple[int, ...] = (0, 1, 2, 3, 4, 5, 6)
    scale_range: tuple[float, float] = (0.8, 1.25)
    cam_scale: float = 4.0
    mask_threshold: float = 10.0
    jitter: ColorJitterConfig = field(default_factory=ColorJitterConfig)

    def __post_init__(self) -> None:
        super().__post_init__()
        if isinstance(self.jitter, dict):
            self.jitter = ColorJitterConfig(**self.jitter)


class DTUTrainDataset(MVSDataset):
    """DTU training loader (train: random sources, scale and shared colour jitter; val: deterministic)."""

    config_class = DTUTrainConfig

    def __init__(self, config: DTUTrainConfig) -> None:
        super().__init__(config)
        self.root = Path(config.root)
        self.cam_dir = self.root / "Cameras" / "train"
        scans = read_scan_list(config.scans)
        pair_path = self.root / "Cameras" / "pair.txt"
        pairs = read_pairs(
            pair_path, view_ids_in(self.cam_dir, "_cam.txt"), f"{self.cam_dir} (no camera file)"
        )
        pairs = fit_sources(pairs, config.num_views, "error", "(all scans)", pair_path)
        for scan in scans:
            for folder in (self.root / "Rectified" / f"{scan}_train", self.root / "Depths_raw" / scan):
                if not folder.is_dir():
                    raise FileNotFoundError(f"DTU training scan {scan}: folder {folder} not found")
        self.metas = [
            (scan, light, ref, srcs) for scan in scans for ref, srcs in pairs for light in config.lights
        ]
        self._check_not_empty(f"{pair_path} x {len(scans)} scans")

    def image_path(self, scan: str, vid: int, light: int) -> Path:
        return self.root / "Rectified" / f"{scan}_train" / f"rect_{vid + 1:03d}_{light}_r5000.png"

    def load(self, meta, rng: np.random.Generator | None) -> dict:
        cfg = self.config
        scan, light, ref, srcs = meta
        views, scale = choose_views(ref, srcs, cfg.num_views, cfg.scale_range, rng)
        jitter = None if rng is None else sample_color_jitter(cfg.jitter, rng)

        paths = [self.image_path(scan, vid, light) for vid in views]
        raw = [read_image(p) for p in paths]
        check_same_size(raw, paths)
        check_size_multiple(raw[0], paths[0])
        height, width = raw[0].shape[:2]

        cam_paths = [self.cam_dir / f"{vid:08d}_cam.txt" for vid in views]
        cams = [read_cam_file(p) for p in cam_paths]
        Ks = [scale_intrinsics_xy(cam.intrinsic, cfg.cam_scale, cfg.cam_scale) for cam in cams]
        Es = [cam.extrinsic.copy() for cam in cams]
        for E in Es:
            E[:3, 3] *= scale
        d_min, d_max = depth_range_of(cams[0], cam_paths[0], "train", cfg.interval_scale, cfg.num_depth)

        depth_dir = self.root / "Depths_raw" / scan
        depth_path = depth_dir / f"depth_map_{ref:04d}.pfm"
        mask_path = depth_dir / f"depth_visual_{ref:04d}.png"
        depth = crop_raw_to_image(read_depth(depth_path) * np.float32(scale), height, width, depth_path)
        mask = crop_raw_to_image(read_mask_png(mask_path, cfg.mask_threshold), height, width, mask_path)

        if jitter is None:
            images = list(raw)
        else:
            images = [apply_color_jitter(img, jitter) for img in raw]
        edge = raw[0]
        return make_sample(
            images, edge, Ks, Es, (d_min * scale, d_max * scale), views, scan, ref, depth=depth, mask=mask
        )


def dtu_test_size(
    width: int, height: int, max_w: int, max_h: int, base: int = SIZE_MULTIPLE
) -> tuple[int, int]:
    """DTU test resize target: each side floored to a multiple of ``base`` under its own maximum
    (independent x/y scales): 1600x1200 under 1152x832 -> 1152x832; smaller images keep their size
    floored to ``base``. The reference uses max_w (max_h) even for a side below it when the other side
    is over; we cap at the side's own size (identical whenever both sides are over)."""
    if height > max_h or width > max_w:
        return floor_to_multiple(min(max_w, width), base), floor_to_multiple(min(max_h, height), base)
    return floor_to_multiple(width, base), floor_to_multiple(height, base)


@dataclass
class DTUTestConfig(MVSDataConfig):
    """DTU test set (``{scan}/images``, ``{scan}/cams``, ``{scan}/pair.txt``).

    Attributes:
        interval_scale: factor on the file's interval; d_max = d_min + (num_depth - 1) * interval * scale
            (DTU: d_min 425, interval 2.5, scale 1.06 give 931.15, 191 steps; training ranges take 192).
        num_depth: number of hypotheses of that range.
        max_h, max_w: images are resized to multiples of 64 under this size (:func:`dtu_test_size`).
    """

    MODES: ClassVar[tuple[str, ...]] = ("test",)
    mode: str = "test"
    num_views: int = 5
    interval_scale: float = 1.06
    num_depth: int = CAM_NUM_DEPTH
    max_h: int = 832
    max_w: int = 1152


class DTUTestDataset(MVSDataset):
    """DTU test loader: every view with a source; sources padded by repeating the first; no GT."""

    config_class = DTUTestConfig

    def __init__(self, config: DTUTestConfig) -> None:
        super().__init__(config)
        self.root = Path(config.root)
        scans = read_scan_list(config.scans)
        for scan in scans:
            cams = self.root / scan / "cams"
            if not cams.is_dir():
                raise FileNotFoundError(f"DTU test scan {scan}: folder {cams} not found")
            pair_path = self.pair_file(scan)
            pairs = read_pairs(pair_path, view_ids_in(cams, "_cam.txt"), f"{cams} (no camera file)")
            pairs = fit_sources(pairs, config.num_views, "pad", scan, pair_path)
            self.metas += [(scan, ref, srcs) for ref, srcs in pairs]
        self._check_not_empty(f"{len(scans)} scans under {self.root}")

    def pair_file(self, scan: str) -> Path:
        """The scan's ``pair.txt`` (inference copies it beside the scan's depth maps, for fusion)."""
        return self.root / scan / "pair.txt"

    def image_path(self, scan: str, vid: int) -> Path:
        post = self.root / scan / "images_post" / f"{vid:08d}.jpg"
        return post if os.path.isfile(post) else self.root / scan / "images" / f"{vid:08d}.jpg"

    def load(self, meta, rng: np.random.Generator | None) -> dict:
        cfg = self.config
        scan, ref, srcs = meta
        views, _ = choose_views(ref, srcs, cfg.num_views)
        cam_paths = [self.root / scan / "cams" / f"{vid:08d}_cam.txt" for vid in views]
        images, Ks, Es = [], [], []
        for i, vid in enumerate(views):
            image_path = self.image_path(scan, vid)
            img = read_image(image_path)
            cam = read_cam_file(cam_paths[i])
            if i == 0:
                ref_cam = cam
                width, height = dtu_test_size(img.shape[1], img.shape[0], cfg.max_w, cfg.max_h)
                rule = f"fitted under {cfg.max_w}x{cfg.max_h} to multiples of 64 gives"
                check_network_size(image_path, img.shape[1], img.shape[0], width, height, rule)
            # All views take the reference's size (the reference's fix_res=False path).
            img, K = resize_view(img, cam.intrinsic, width, height)
            images.append(img)
            Ks.append(K)
            Es.append(cam.extrinsic)
        depth_range = depth_range_of(ref_cam, cam_paths[0], "test", cfg.interval_scale, cfg.num_depth)
        return make_sample(images, images[0], Ks, Es, depth_range, views, scan, ref)
