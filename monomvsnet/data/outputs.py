"""The per-scan file layout between inference and fusion: its paths and the read/write of one view.

Inference writes, under its ``output_dir``, one folder per scan; fusion, the demo and the depth
evaluation read it. This module is the only place that names these files::

    {scan}/depth_est/{ref:08d}.pfm     final depth, float32, processed full resolution (0 = no depth)
    {scan}/depth_est/{ref:08d}.png     colour map (viridis, min-max over depth > 0), optional
    {scan}/confidence/{ref:08d}.pfm    its confidence, float32, same size
    {scan}/confidence/{ref:08d}.png    colour map (viridis, min-max), optional
    {scan}/cams/{ref:08d}_cam.txt      E (world-to-camera) and K of the processed image, exactly the
                                       float32 values the network saw; depth line
                                       "d_min interval num_depth d_max" of the range it searched, with
                                       num_depth = :data:`~monomvsnet.data.io.CAM_NUM_DEPTH`
    {scan}/images/{ref:08d}.jpg        the processed reference image (fusion colours), JPEG quality 95
    {scan}/pair.txt                    the view selection (a byte copy of the dataset's pair file)

A folder is a scan folder if it holds ``depth_est/`` (:func:`is_scan_dir`). Every file is written
atomically (:mod:`monomvsnet.utils.atomic`).
"""

from __future__ import annotations

import os
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..data.cams import CAM_NUM_DEPTH, CamFile, read_cam_file, write_cam_file
from ..data.io import check_depth_values, imwrite_atomic, read_image, read_pfm, write_image, write_pfm
from ..utils.atomic import atomic_copy
from ..utils.visualize import colorize

PathLike = str | os.PathLike

DEPTH_DIR = "depth_est"
CONFIDENCE_DIR = "confidence"
CAMS_DIR = "cams"
IMAGES_DIR = "images"
PAIR_NAME = "pair.txt"
# The per-view files, by kind: (folder, file name after the 8-digit view id).
VIEW_FILES = {
    "depth": (DEPTH_DIR, ".pfm"),
    "confidence": (CONFIDENCE_DIR, ".pfm"),
    "cam": (CAMS_DIR, "_cam.txt"),
    "image": (IMAGES_DIR, ".jpg"),
}
_VIEW_ID = re.compile(r"\d{8}")


@dataclass(frozen=True)
class ScanOutputs:
    """The files of one scan folder, ``{output_dir}/{scan}`` (module docstring).

    Attributes:
        root: the scan folder.
    """

    root: Path

    def __post_init__(self) -> None:
        object.__setattr__(self, "root", Path(self.root))

    def path(self, kind: str, view: int) -> Path:
        """The file of ``kind`` ("depth", "confidence", "cam" or "image", :data:`VIEW_FILES`) of a view."""
        folder, suffix = VIEW_FILES[kind]
        return self.root / folder / f"{view:08d}{suffix}"

    def depth(self, view: int) -> Path:
        return self.path("depth", view)

    def confidence(self, view: int) -> Path:
        return self.path("confidence", view)

    def cam(self, view: int) -> Path:
        return self.path("cam", view)

    def image(self, view: int) -> Path:
        return self.path("image", view)

    def depth_png(self, view: int) -> Path:
        return self.depth(view).with_suffix(".png")

    def confidence_png(self, view: int) -> Path:
        return self.confidence(view).with_suffix(".png")

    @property
    def depth_dir(self) -> Path:
        return self.root / DEPTH_DIR

    @property
    def pair(self) -> Path:
        return self.root / PAIR_NAME

    def make_dirs(self) -> None:
        """Create the scan folder and its per-view folders."""
        for folder, _ in VIEW_FILES.values():
            (self.root / folder).mkdir(parents=True, exist_ok=True)

    def view_ids(self) -> list[int]:
        """Sorted ids of the views that have a depth map."""
        if not self.depth_dir.is_dir():
            return []
        return sorted(int(p.stem) for p in self.depth_dir.glob("*.pfm") if _VIEW_ID.fullmatch(p.stem))


def is_scan_dir(path: PathLike) -> bool:
    """Whether ``path`` is a scan folder of the layout (it holds ``depth_est/``)."""
    return (Path(path) / DEPTH_DIR).is_dir()


@dataclass(frozen=True, eq=False)
class ViewOutput:
    """One view's files, read back.

    Attributes:
        depth: [H, W] float32, NaN read as 0 (no depth).
        confidence: [H, W] float32.
        image: [H, W, 3] uint8 RGB.
        cam: its camera file (K, E and the searched depth range).
    """

    depth: np.ndarray
    confidence: np.ndarray
    image: np.ndarray
    cam: CamFile


# ----------------------------------------------------------------------------------------------------
# Writing


def write_maps(
    scan: ScanOutputs, view: int, depth: np.ndarray, confidence: np.ndarray, png: bool = False
) -> None:
    """Write a view's depth and confidence maps ([H, W] float32), with their colour maps if ``png``."""
    write_pfm(scan.depth(view), depth)
    write_pfm(scan.confidence(view), confidence)
    if png:
        imwrite_atomic(scan.depth_png(view), colorize(depth, depth > 0))
        imwrite_atomic(scan.confidence_png(view), colorize(confidence))


def write_view(
    scan: ScanOutputs,
    view: int,
    depth: np.ndarray,
    confidence: np.ndarray,
    image: np.ndarray,
    K: np.ndarray,
    E: np.ndarray,
    depth_range: tuple[float, float],
    png: bool = True,
) -> None:
    """Write one reference view's files (module docstring) into folders that exist
    (:meth:`ScanOutputs.make_dirs`).

    Args:
        depth, confidence: [H, W] float32.
        image: [H, W, 3] uint8 RGB, the processed reference image.
        K, E: [3, 3] and [4, 4] of the processed image.
        depth_range: (d_min, d_max) the network searched.
        png: also write the colour maps of depth and confidence.
    """
    write_maps(scan, view, depth, confidence, png)
    d_min, d_max = (float(d) for d in depth_range)
    # CAM_NUM_DEPTH steps from d_min end at d_max: a loader in DTU's "test" mode reads the range back.
    write_cam_file(
        scan.cam(view),
        E,
        K,
        depth_min=d_min,
        depth_interval=(d_max - d_min) / (CAM_NUM_DEPTH - 1),
        num_depth=CAM_NUM_DEPTH,
        depth_max=d_max,
    )
    write_image(scan.image(view), image)


def copy_cams_and_images(src: ScanOutputs, dst: ScanOutputs, views: list[int]) -> None:
    """Byte copies of the cameras and images of ``views`` and of the pair file, from ``src`` into ``dst``
    (whose folders must exist)."""
    for view in views:
        for kind in ("cam", "image"):
            atomic_copy(src.path(kind, view), dst.path(kind, view))
    atomic_copy(src.pair, dst.pair)


# ----------------------------------------------------------------------------------------------------
# Reading


def read_depth(scan: ScanOutputs, view: int) -> np.ndarray:
    """A predicted depth map, checked (finite or NaN, >= 0), NaN read as 0.

    Raises:
        MVSFormatError: a malformed PFM or an infinite or negative depth, naming the file.
    """
    path = scan.depth(view)
    depth = read_pfm(path)
    check_depth_values(depth, path, "depth", allow_nan=True)
    return np.nan_to_num(depth, nan=0.0)


def read_confidence(scan: ScanOutputs, view: int) -> np.ndarray:
    """A confidence map, checked (finite).

    Raises:
        MVSFormatError: a malformed PFM or a NaN or infinite value, naming the file.
    """
    path = scan.confidence(view)
    confidence = read_pfm(path)
    check_depth_values(confidence, path, "confidence")
    return confidence


def read_cam(scan: ScanOutputs, view: int) -> CamFile:
    """A view's camera file (:func:`~monomvsnet.data.io.read_cam_file`, checked)."""
    return read_cam_file(scan.cam(view))


def read_view_image(scan: ScanOutputs, view: int) -> np.ndarray:
    """A view's image, [H, W, 3] uint8 RGB."""
    return read_image(scan.image(view))


def read_view(scan: ScanOutputs, view: int) -> ViewOutput:
    """Every file of one view (:class:`ViewOutput`)."""
    return ViewOutput(
        read_depth(scan, view), read_confidence(scan, view), read_view_image(scan, view), read_cam(scan, view)
    )
