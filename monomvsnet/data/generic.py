"""Loader for generic MVSNet scene folders (e.g. the synthetic renderer's ``generic/`` output).

Layout of a scene folder::

    images/{vid:08d}.{jpg,jpeg,png}
    cams/{vid:08d}_cam.txt      K for that image
    pair.txt
    depths/{vid:08d}.pfm        optional GT depth (0 = no surface)
    masks/{vid:08d}.png         optional GT mask (value > mask_threshold), combined with depth > 0

``root`` is one scene (``scans`` None) or a folder of scenes named by ``scans``.

Size rule: every view is resized (bilinear, cv2) to the reference's target size, found by
:func:`~monomvsnet.data.sizes.fit_size`: one aspect-preserving scale under (max_w, max_h) if the image
exceeds it, then each side floored to a multiple of 64 (without a maximum a 1000x750 image becomes
960x704). K rows 0 and 1 are scaled by the x and y factors; resizing rather than cropping keeps the
whole field of view. GT maps are resized with the K-consistent nearest rule of
:func:`~monomvsnet.data.sizes.nearest_resize`.

Depth range ("auto"): the file's d_max when the depth line has one, else the DTU test rule
d_min + (num_depth - 1) * interval * interval_scale.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import ClassVar

import numpy as np

from ..config.io import ConfigError
from .augment import (
    ColorJitterConfig,
    apply_color_jitter,
    brightness_contrast_jitter,
    motion_blur,
    sample_color_jitter,
)
from .cams import CAM_NUM_DEPTH, read_cam_file
from .common import (
    MVSDataConfig,
    MVSDataset,
    depth_range_of,
    make_sample,
    read_depth,
    read_mask_png,
    to_float_image,
)
from .io import read_image
from .sizes import fit_size, nearest_resize, resize_view
from .views import choose_views, fit_sources, read_pairs, read_scan_list, view_ids_in

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png")
AUGMENTS = ("none", "dtu", "blendedmvs")
DEPTH_RANGES = ("auto", "file", "train", "test")


@dataclass
class GenericConfig(MVSDataConfig):
    """Generic scene-folder loader.

    Attributes:
        scans: scene sub-folders of ``root``; None: ``root`` itself is the scene.
        max_w, max_h: maximum size of the size rule (None = no limit).
        depth_range: "auto", "file", "train" or "test" (see io.depth_range_from_cam).
        interval_scale, num_depth: parameters of the "train"/"test" depth-range rules.
        depth_line: how the cam files' depth line reads ("interval" or "min_max").
        with_gt: load depths/ (and masks/); None: when the first scene has a depths/ folder.
        mask_threshold: masks/ PNG value above which a pixel has GT.
        scale_range: train-mode scene scale s ~ U(range).
        augment: train-mode photometric augmentation: "none", "dtu" (shared colour jitter + gamma) or
            "blendedmvs" (per-view brightness/contrast + motion blur).
        jitter: parameters of the "dtu" augmentation.
        pad_sources: repeat the first source for views with too few (else an error naming the view).
    """

    MODES: ClassVar[tuple[str, ...]] = ("train", "val", "test")
    scans: list[str] | str | None = None
    mode: str = "test"
    max_w: int | None = None
    max_h: int | None = None
    depth_range: str = "auto"
    interval_scale: float = 1.0
    num_depth: int = CAM_NUM_DEPTH
    depth_line: str = "interval"
    with_gt: bool | None = None
    mask_threshold: float = 127.0
    scale_range: tuple[float, float] = (1.0, 1.0)
    augment: str = "none"
    jitter: ColorJitterConfig = field(default_factory=ColorJitterConfig)
    pad_sources: bool = True

    def __post_init__(self) -> None:
        super().__post_init__()
        if isinstance(self.jitter, dict):
            self.jitter = ColorJitterConfig(**self.jitter)
        if self.augment not in AUGMENTS:
            raise ConfigError(
                f"GenericConfig.augment must be one of {AUGMENTS}, got {self.augment!r}", key="augment"
            )
        if self.depth_range not in DEPTH_RANGES:
            raise ConfigError(
                f"GenericConfig.depth_range must be one of {DEPTH_RANGES}, got {self.depth_range!r}",
                key="depth_range",
            )


def _image_files(folder: Path) -> dict[int, str]:
    """{view id: file name} of ``{id:08d}.{jpg,jpeg,png}``, preferring the suffix order above."""
    out: dict[int, str] = {}
    names = sorted(os.listdir(folder)) if folder.is_dir() else []
    for suffix in IMAGE_SUFFIXES:
        for name in names:
            stem = name[: -len(suffix)] if name.lower().endswith(suffix) else ""
            if stem.isdigit():
                out.setdefault(int(stem), name)
    return out


class GenericDataset(MVSDataset):
    """Generic MVSNet scene folders, any image size, GT when present."""

    config_class = GenericConfig

    def __init__(self, config: GenericConfig) -> None:
        super().__init__(config)
        root = Path(config.root)
        scenes = (
            [(root.name, root)]
            if config.scans is None
            else [(s, root / s) for s in read_scan_list(config.scans)]
        )
        self.with_gt = (scenes[0][1] / "depths").is_dir() if config.with_gt is None else bool(config.with_gt)
        self.folders: dict[str, Path] = {}
        self.image_names: dict[str, dict[int, str]] = {}
        policy = "pad" if config.pad_sources else "error"
        for scan, folder in scenes:
            for sub in ("images", "cams") + (("depths",) if self.with_gt else ()):
                if not (folder / sub).is_dir():
                    raise FileNotFoundError(f"scene {scan}: folder {folder / sub} not found")
            names = _image_files(folder / "images")
            available = set(names) & view_ids_in(folder / "cams", "_cam.txt")
            pair_path = folder / "pair.txt"
            pairs = read_pairs(pair_path, available, f"{folder} (no image or no camera file)")
            pairs = fit_sources(pairs, config.num_views, policy, scan, pair_path)
            self.folders[scan], self.image_names[scan] = folder, names
            self.metas += [(scan, ref, srcs) for ref, srcs in pairs]
        self._check_not_empty(f"{len(scenes)} scenes under {root}")

    def pair_file(self, scan: str) -> Path:
        """The scene's ``pair.txt`` (inference copies it beside the scene's depth maps, for fusion)."""
        return self.folders[scan] / "pair.txt"

    def load(self, meta, rng: np.random.Generator | None) -> dict:
        cfg = self.config
        scan, ref, srcs = meta
        views, scale = choose_views(ref, srcs, cfg.num_views, cfg.scale_range, rng)
        folder = self.folders[scan]

        images, Ks, Es = [], [], []
        for i, vid in enumerate(views):
            image_path = folder / "images" / self.image_names[scan][vid]
            img = read_image(image_path)
            cam = read_cam_file(folder / "cams" / f"{vid:08d}_cam.txt", depth_line=cfg.depth_line)
            if i == 0:
                ref_cam, ref_cam_path = cam, folder / "cams" / f"{vid:08d}_cam.txt"
                width, height = fit_size(img.shape[1], img.shape[0], cfg.max_w, cfg.max_h, path=image_path)
            img, K = resize_view(img, cam.intrinsic, width, height)
            E = cam.extrinsic.copy()
            E[:3, 3] *= scale
            images.append(img)
            Ks.append(K)
            Es.append(E)

        rule = cfg.depth_range
        if rule == "auto":
            rule = "file" if ref_cam.depth_max is not None else "test"
        d_min, d_max = depth_range_of(ref_cam, ref_cam_path, rule, cfg.interval_scale, cfg.num_depth)

        depth = mask = None
        if self.with_gt:
            depth = nearest_resize(read_depth(folder / "depths" / f"{ref:08d}.pfm"), width, height)
            depth = depth * np.float32(scale)
            mask = (depth > 0).astype(np.float32)
            mask_path = folder / "masks" / f"{ref:08d}.png"
            if mask_path.is_file():
                mask *= nearest_resize(read_mask_png(mask_path, cfg.mask_threshold), width, height)

        edge = images[0]
        if rng is not None and cfg.augment == "dtu":
            params = sample_color_jitter(cfg.jitter, rng)
            images = [apply_color_jitter(img, params) for img in images]
        elif rng is not None and cfg.augment == "blendedmvs":
            images = [
                motion_blur(to_float_image(brightness_contrast_jitter(img, rng)), rng) for img in images
            ]
        return make_sample(
            images, edge, Ks, Es, (d_min * scale, d_max * scale), views, scan, ref, depth=depth, mask=mask
        )
