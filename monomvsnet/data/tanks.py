"""Tanks and Temples loader (test only, no GT), with the reference's per-scene size rules.

Layout under ``root`` (data prepared by ET-MVSNet / MVSFormer++)::

    {split}/{scene}/images/{vid:08d}.jpg       1920x1080 (most scenes)
    {split}/{scene}/cams_1/{vid:08d}_cam.txt   K for the image, depth line "d_min d_max"
    {split}/{scene}/new_pair.txt

Size rules of the authors' ``tanks.py`` loader, generalised to any image size:

* scenes in ``resize_scenes`` (Panther, Playground, Courtroom): one scale
  ``min(max_h / h, max_w / w)`` (only when the image exceeds the maximum), then each side floored to a
  multiple of 64 and the image resized bilinearly; K rows 0 and 1 are scaled by new_w / w and new_h / h
  separately. 1920x1080 under 1216x896 -> 1216x640.
* every other scene: centre crop of each side to its largest multiple of 64, c_x and c_y shifted by the
  crop offsets ((w - W) // 2, (h - H) // 2). 1920x1080 -> rows 28..1051, all columns (c_y -= 28), the
  reference's hard-coded crop.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import ClassVar

import numpy as np

from ..config.model import SIZE_MULTIPLE
from .cams import read_cam_file
from .common import MVSDataConfig, MVSDataset, PathLike, depth_range_of, make_sample
from .io import read_image
from .sizes import check_network_size, check_same_size, fit_size, floor_to_multiple, resize_view
from .views import choose_views, fit_sources, read_pairs, read_scan_list, view_ids_in


def center_crop_to_multiple(
    image: np.ndarray, K: np.ndarray, base: int = SIZE_MULTIPLE, path: PathLike | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Crop rule: each side cropped (centred) to its largest multiple of ``base``; K's principal point
    shifted by the offsets.

    Raises:
        MVSFormatError: (``path`` given) a side is below ``base`` pixels, naming the image.
        ValueError: (no ``path``) the same.
    """
    h, w = image.shape[:2]
    new_h, new_w = floor_to_multiple(h, base), floor_to_multiple(w, base)
    if path is not None:
        check_network_size(path, w, h, new_w, new_h, f"cropped to multiples of {base} is", base)
    if new_h == 0 or new_w == 0:
        raise ValueError(f"a {w}x{h} image is smaller than {base} pixels")
    oy, ox = (h - new_h) // 2, (w - new_w) // 2
    K = np.array(K, dtype=np.float64)
    K[0, 2] -= ox
    K[1, 2] -= oy
    return np.ascontiguousarray(image[oy : oy + new_h, ox : ox + new_w]), K


@dataclass
class TanksConfig(MVSDataConfig):
    """Tanks and Temples loader.

    Attributes:
        split: "intermediate" or "advanced" (sub-folder of ``root``).
        num_views: 21 in the reference scripts (reference + 20 sources).
        resize_scenes: scenes that use the resize rule; all others are cropped.
        max_w, max_h: maximum size of the resize rule.
        cam_dir, pair_name: camera folder and pair file of a scene.
        depth_line: "min_max" for cams_1 ("d_min d_max"); "interval" for the short-range ``cams``.
        pad_sources: repeat the first source when a view has too few (the reference instead returns
            fewer views, which cannot be batched); by default that is an error naming the view.
    """

    MODES: ClassVar[tuple[str, ...]] = ("test",)
    mode: str = "test"
    split: str = "intermediate"
    num_views: int = 21
    resize_scenes: tuple[str, ...] = ("Panther", "Playground", "Courtroom")
    max_w: int = 1216
    max_h: int = 896
    cam_dir: str = "cams_1"
    pair_name: str = "new_pair.txt"
    depth_line: str = "min_max"
    pad_sources: bool = False


class TanksDataset(MVSDataset):
    """Tanks and Temples loader: reference + first num_views - 1 sources of the pair file."""

    config_class = TanksConfig

    def __init__(self, config: TanksConfig) -> None:
        super().__init__(config)
        self.root = Path(config.root) / config.split
        if not self.root.is_dir():
            raise FileNotFoundError(f"Tanks and Temples split folder {self.root} not found")
        policy = "pad" if config.pad_sources else "error"
        for scene in read_scan_list(config.scans):
            cams = self.root / scene / config.cam_dir
            if not cams.is_dir():
                raise FileNotFoundError(f"Tanks and Temples scene {scene}: folder {cams} not found")
            pair_path = self.pair_file(scene)
            pairs = read_pairs(pair_path, view_ids_in(cams, "_cam.txt"), f"{cams} (no camera file)")
            pairs = fit_sources(pairs, config.num_views, policy, scene, pair_path)
            self.metas += [(scene, ref, srcs) for ref, srcs in pairs]
        self._check_not_empty(f"the scenes under {self.root}")

    def pair_file(self, scene: str) -> Path:
        """The scene's ``pair_name`` file (inference copies it beside the scene's depth maps, for fusion)."""
        return self.root / scene / self.config.pair_name

    def load(self, meta, rng: np.random.Generator | None) -> dict:
        cfg = self.config
        scene, ref, srcs = meta
        views, _ = choose_views(ref, srcs, cfg.num_views)
        folder = self.root / scene
        images, paths, Ks, Es = [], [], [], []
        for i, vid in enumerate(views):
            path = folder / "images" / f"{vid:08d}.jpg"
            img = read_image(path)
            cam_path = folder / cfg.cam_dir / f"{vid:08d}_cam.txt"
            cam = read_cam_file(cam_path, depth_line=cfg.depth_line)
            if scene in cfg.resize_scenes:
                width, height = fit_size(img.shape[1], img.shape[0], cfg.max_w, cfg.max_h, path=path)
                img, K = resize_view(img, cam.intrinsic, width, height)
            else:
                img, K = center_crop_to_multiple(img, cam.intrinsic, path=path)
            images.append(img)
            paths.append(path)
            Ks.append(K)
            Es.append(cam.extrinsic)
            if i == 0:
                ref_cam, ref_cam_path = cam, cam_path
        check_same_size(images, paths, " after the size rule")
        depth_range = depth_range_of(ref_cam, ref_cam_path, "file")
        return make_sample(images, images[0], Ks, Es, depth_range, views, scene, ref)
