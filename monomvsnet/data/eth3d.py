"""ETH3D high-resolution multi-view loader (test only: the benchmark's GT is laser scans, scored by
:mod:`monomvsnet.eval.eth3d`), for the official download and for the preprocessed MVSNet layout.

``layout: official`` (the download of eth3d.net, one folder per scene under ``root``)::

    {scene}/images/dslr_images_undistorted/*.JPG        6048x4032 (most scenes), undistorted
    {scene}/dslr_calibration_undistorted/cameras.txt    COLMAP text model, PINHOLE cameras
    {scene}/dslr_calibration_undistorted/images.txt
    {scene}/dslr_calibration_undistorted/points3D.txt
    {scene}/dslr_scan_eval/scan_alignment.mlp           training scenes: the GT of eval.eth3d

The calibration is read without pycolmap (:func:`~monomvsnet.data.colmap_text.read_text_model`) and
converted by the rules of ``monomvsnet-colmap2mvs`` (:mod:`monomvsnet.data.sparse`): views are the images
sorted by name, K moves to the pixel-centre convention, each view's depth range comes from its sparse
points (1st / 99th percentile, 10 % near and 15 % far margins, ``SparseViewConfig``), and its sources are
the best views by the MVSNet score over the shared sparse points.

``layout: mvsnet`` (the preprocessed ETH3D of PatchmatchNet / IterMVS)::

    {scene}/images/{vid:08d}.jpg
    {scene}/cams_1/{vid:08d}_cam.txt    depth line "depth_min depth_max"
    {scene}/pair.txt

Size rule (both layouts): every view resized (bilinear) to one aspect-preserving scale under
``max_w x max_h`` with each side floored to a multiple of 64 (:func:`~monomvsnet.data.sizes.fit_size`);
K rows scaled by the x and y factors. 6048x4032 under 1920x1280 gives 1920x1280 (see
``configs/eth3d_test.yaml``).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import ClassVar

import numpy as np

from ..config.io import ConfigError
from .cams import read_cam_file
from .colmap_text import read_text_model
from .common import MVSDataConfig, MVSDataset, depth_range_of, make_sample
from .io import MVSFormatError, read_image
from .sizes import check_same_size, fit_size, resize_view
from .sparse import SparseViewConfig, depth_ranges, select_sources, view_selection_scores
from .views import choose_views, fit_sources, read_pairs, read_scan_list, view_ids_in

LAYOUTS = ("official", "mvsnet")
CALIBRATION = "dslr_calibration_undistorted"


@dataclass
class ETH3DConfig(MVSDataConfig):
    """ETH3D loader.

    Attributes:
        layout: "official" (the download) or "mvsnet" (preprocessed, ``cams_1`` + ``pair.txt``).
        num_views: reference + sources (7, as PatchmatchNet and IterMVS evaluate ETH3D).
        max_w, max_h: maximum size of the size rule.
        num_sources: sources kept per view by the official layout's view selection.
        pad_sources: repeat the first source for views with too few (else an error naming the view).
    """

    MODES: ClassVar[tuple[str, ...]] = ("test",)
    mode: str = "test"
    layout: str = "official"
    num_views: int = 7
    max_w: int = 1920
    max_h: int = 1280
    num_sources: int = 10
    pad_sources: bool = True

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.layout not in LAYOUTS:
            raise ConfigError(
                f"ETH3DConfig.layout must be one of {LAYOUTS}, got {self.layout!r}", key="layout"
            )


@dataclass
class _Scene:
    folder: Path
    image_paths: dict[int, Path]
    intrinsics: dict[int, np.ndarray]
    extrinsics: dict[int, np.ndarray]
    ranges: dict[int, tuple[float, float]]
    pairs: list[tuple[int, list[int]]]
    pair_path: Path


def read_official_scene(folder: Path, num_sources: int = 10) -> _Scene:
    """Cameras, depth ranges and source views of a scene in the official layout.

    Raises:
        ColmapError / FileNotFoundError: no or a malformed calibration, naming the file.
    """
    calib = folder / CALIBRATION
    if not calib.is_dir():
        raise FileNotFoundError(f"ETH3D scene {folder.name}: calibration folder {calib} not found")
    scene = read_text_model(calib)
    cfg = SparseViewConfig(num_sources=num_sources)
    ranges = depth_ranges(scene, cfg)
    pairs, _ = select_sources(view_selection_scores(scene, cfg), cfg.num_sources)
    views = range(len(scene.names))
    return _Scene(
        folder=folder,
        image_paths={v: folder / "images" / scene.names[v] for v in views},
        intrinsics={v: scene.intrinsics[v] for v in views},
        extrinsics={v: scene.extrinsics[v] for v in views},
        ranges={v: (float(ranges[v, 0]), float(ranges[v, 1])) for v in views},
        pairs=pairs,
        pair_path=calib / "images.txt",  # the pairs come from the model; errors name the model
    )


def read_mvsnet_scene(folder: Path) -> _Scene:
    """Cameras, depth ranges and source views of a scene in the preprocessed layout."""
    cams = folder / "cams_1"
    if not cams.is_dir():
        raise FileNotFoundError(f"ETH3D scene {folder.name}: camera folder {cams} not found")
    pair_path = folder / "pair.txt"
    pairs = read_pairs(pair_path, view_ids_in(cams, "_cam.txt"), f"{cams} (no camera file)")
    views = sorted({v for ref, srcs in pairs for v in [ref, *srcs]})
    out = _Scene(folder, {}, {}, {}, {}, pairs, pair_path)
    for v in views:
        cam_path = cams / f"{v:08d}_cam.txt"
        cam = read_cam_file(cam_path, depth_line="min_max")
        out.image_paths[v] = folder / "images" / f"{v:08d}.jpg"
        out.intrinsics[v], out.extrinsics[v] = cam.intrinsic, cam.extrinsic
        out.ranges[v] = depth_range_of(cam, cam_path, "file")
    return out


class ETH3DDataset(MVSDataset):
    """ETH3D scenes: reference + first num_views - 1 sources."""

    config_class = ETH3DConfig

    def __init__(self, config: ETH3DConfig) -> None:
        super().__init__(config)
        root = Path(config.root)
        if not root.is_dir():
            raise FileNotFoundError(f"ETH3D folder {root} not found")
        policy = "pad" if config.pad_sources else "error"
        self.scenes: dict[str, _Scene] = {}
        for name in read_scan_list(config.scans):
            folder = root / name
            if not folder.is_dir():
                raise FileNotFoundError(f"ETH3D scene folder {folder} not found")
            if config.layout == "official":
                scene = read_official_scene(folder, config.num_sources)
            else:
                scene = read_mvsnet_scene(folder)
            pairs = fit_sources(scene.pairs, config.num_views, policy, name, scene.pair_path)
            self.scenes[name] = scene
            self.metas += [(name, ref, srcs) for ref, srcs in pairs]
        self._check_not_empty(f"the scenes under {root}")

    def pair_file(self, scan: str) -> Path | list[tuple[int, list[int]]]:
        """The scene's pair file (preprocessed layout) or its computed pairs (official layout), which
        inference copies or writes beside the scene's depth maps, for fusion."""
        scene = self.scenes[scan]
        return scene.pair_path if self.config.layout == "mvsnet" else scene.pairs

    def load(self, meta, rng: np.random.Generator | None) -> dict:
        cfg = self.config
        name, ref, srcs = meta
        scene = self.scenes[name]
        views, _ = choose_views(ref, srcs, cfg.num_views)
        images, paths, Ks, Es = [], [], [], []
        for i, vid in enumerate(views):
            path = scene.image_paths[vid]
            img = read_image(path)
            if i == 0:
                width, height = fit_size(img.shape[1], img.shape[0], cfg.max_w, cfg.max_h, path=path)
            img, K = resize_view(img, scene.intrinsics[vid], width, height)
            images.append(img)
            paths.append(path)
            Ks.append(K)
            Es.append(scene.extrinsics[vid])
        check_same_size(images, paths, " after the size rule")
        d_min, d_max = scene.ranges[ref]
        if not 0 < d_min < d_max:
            raise MVSFormatError(
                scene.pair_path, f"view {ref}: depth range {d_min:g}..{d_max:g} is not 0 < min < max"
            )
        return make_sample(images, images[0], Ks, Es, (d_min, d_max), views, name, ref)
