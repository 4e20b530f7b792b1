"""BlendedMVS loader (low-res set, 768x576), as used for fine-tuning before Tanks and Temples.

Layout under ``root`` (the ``low_res`` folder)::

    {scan}/blended_images/{vid:08d}.jpg
    {scan}/rendered_depth_maps/{vid:08d}.pfm
    {scan}/cams/{vid:08d}_cam.txt     K for the image, "d_min interval num_depth d_max"
    {scan}/cams/pair.txt

Scenes have arbitrary metric scales, so each scan is normalised by f = ``depth_norm`` / d_min, then a
train-mode random scale s is applied: translations, GT depth and the range (file d_min and d_max, the
first and last numbers of the depth line) are multiplied by f * s. The reference takes d_min from the
first camera file a worker happens to read for the scan (its f depends on read order); we
take it from the camera of the smallest view id of the scan's pair.txt (view 0), so f is a property of
the scan. Likewise the reference draws random views and scales in validation too; our "val" mode is
deterministic (first sources, s = 1, no augmentation).

GT mask: d_min <= depth <= d_max after scaling. References with fewer than num_views - 1 sources are
skipped (the reference's rule).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .augment import brightness_contrast_jitter, motion_blur
from .cams import read_cam_file
from .common import MVSDataConfig, MVSDataset, depth_range_of, make_sample, read_depth, to_float_image
from .io import MVSFormatError, read_image
from .sizes import check_same_size, check_size_multiple, nearest_resize
from .views import choose_views, fit_sources, read_pairs, read_scan_list, view_ids_in

logger = logging.getLogger(__name__)


@dataclass
class BlendedMVSConfig(MVSDataConfig):
    """BlendedMVS low-res loader.

    Attributes:
        num_views: 9 in the fine-tuning script.
        scale_range: train-mode scene scale s ~ U(range).
        depth_norm: per-scan normalisation target for d_min of view 0.
        brightness, contrast: train-mode per-view jitter strengths (factors U[1 - b, 1 + b]).
        max_blur_kernel: train-mode motion blur kernel size is drawn from the odd sizes 1..this.
        scans: scan ids or a list file; None = every scan folder under ``root`` (a folder holding
            ``cams/pair.txt``) except those of ``exclude_scans``: the 106 training scans of the low-res
            release when ``exclude_scans`` is its 7 validation scans.
        exclude_scans: scan ids or a list file left out when ``scans`` is None.
    """

    num_views: int = 9
    scale_range: tuple[float, float] = (0.8, 1.25)
    depth_norm: float = 100.0
    brightness: float = 0.5
    contrast: float = 0.5
    max_blur_kernel: int = 3
    exclude_scans: list[str] | str | None = None


class BlendedMVSDataset(MVSDataset):
    """BlendedMVS loader (train: random sources, scale, per-view jitter and blur; val: deterministic)."""

    config_class = BlendedMVSConfig

    def __init__(self, config: BlendedMVSConfig) -> None:
        super().__init__(config)
        self.root = Path(config.root)
        self.scale_factors: dict[str, float] = {}
        for scan in self._scan_names():
            cams = self.root / scan / "cams"
            if not cams.is_dir():
                raise FileNotFoundError(f"BlendedMVS scan {scan}: folder {cams} not found")
            pair_path = self.pair_file(scan)
            pairs = read_pairs(pair_path, view_ids_in(cams, "_cam.txt"), f"{cams} (no camera file)")
            if not pairs:
                raise MVSFormatError(pair_path, "the pair file lists no views")
            first = min(ref for ref, _ in pairs)
            first_cam = read_cam_file(cams / f"{first:08d}_cam.txt")
            if first_cam.depth_min is None or first_cam.depth_min <= 0:
                raise MVSFormatError(
                    cams / f"{first:08d}_cam.txt", "no depth line: need a positive depth_min to normalise"
                )
            self.scale_factors[scan] = config.depth_norm / first_cam.depth_min
            pairs = fit_sources(pairs, config.num_views, "skip", scan, pair_path)
            self.metas += [(scan, ref, srcs) for ref, srcs in pairs]
        self._check_not_empty(
            f"the scans under {self.root} with >= {config.num_views - 1} sources", key="num_views"
        )

    def pair_file(self, scan: str) -> Path:
        """The scan's ``cams/pair.txt`` (inference copies it beside the scan's depth maps, for fusion)."""
        return self.root / scan / "cams" / "pair.txt"

    def _scan_names(self) -> list[str]:
        cfg = self.config
        if cfg.scans is not None:
            return read_scan_list(cfg.scans)
        if not self.root.is_dir():
            raise FileNotFoundError(f"BlendedMVS root {self.root} not found")
        excluded = set(read_scan_list(cfg.exclude_scans)) if cfg.exclude_scans is not None else set()
        found = sorted(p.name for p in self.root.iterdir() if (p / "cams" / "pair.txt").is_file())
        scans = [s for s in found if s not in excluded]
        if not scans:
            raise MVSFormatError(
                self.root, f"no scan folder with cams/pair.txt ({len(found)} found, {len(excluded)} excluded)"
            )
        logger.info(
            "BlendedMVS: %d scans under %s (%d excluded by exclude_scans)", len(scans), self.root,
            len(found) - len(scans),
        )  # fmt: skip
        return scans

    def load(self, meta, rng: np.random.Generator | None) -> dict:
        cfg = self.config
        scan, ref, srcs = meta
        views, scale = choose_views(ref, srcs, cfg.num_views, cfg.scale_range, rng)
        factor = self.scale_factors[scan] * scale

        folder = self.root / scan
        paths = [folder / "blended_images" / f"{vid:08d}.jpg" for vid in views]
        raw = [read_image(p) for p in paths]
        check_same_size(raw, paths)
        check_size_multiple(raw[0], paths[0])
        height, width = raw[0].shape[:2]

        cam_paths = [folder / "cams" / f"{vid:08d}_cam.txt" for vid in views]
        cams = [read_cam_file(p) for p in cam_paths]
        Ks = [cam.intrinsic for cam in cams]
        Es = [cam.extrinsic.copy() for cam in cams]
        for E in Es:
            E[:3, 3] *= factor
        d_min, d_max = depth_range_of(cams[0], cam_paths[0], "file")
        d_min, d_max = d_min * factor, d_max * factor

        depth = read_depth(folder / "rendered_depth_maps" / f"{ref:08d}.pfm") * np.float32(factor)
        # The reference resizes the GT (nearest) to the image size; a no-op for the low-res set.
        depth = nearest_resize(depth, width, height)
        mask = ((depth >= d_min) & (depth <= d_max)).astype(np.float32)

        edge = raw[0]
        if rng is None:
            images = list(raw)
        else:
            jittered = (brightness_contrast_jitter(img, rng, cfg.brightness, cfg.contrast) for img in raw)
            images = [motion_blur(to_float_image(img), rng, cfg.max_blur_kernel) for img in jittered]
        return make_sample(images, edge, Ks, Es, (d_min, d_max), views, scan, ref, depth=depth, mask=mask)
