"""COLMAP sparse model -> generic MVSNet scene folder (images/, cams/, pair.txt).

``monomvsnet-colmap2mvs MODEL OUT [--images DIR]`` or :func:`convert_model`. MODEL is a COLMAP sparse
model folder (``cameras``, ``images``, ``points3D`` as ``.bin`` or ``.txt``, read through pycolmap), or a
COLMAP workspace holding ``sparse/`` or ``sparse/0/`` (then ``images/`` next to it is used when
``--images`` is not given, the layout of ``colmap image_undistorter``).

What the conversion does:

* **Cameras.** Only PINHOLE and SIMPLE_PINHOLE cameras are accepted (and SIMPLE_RADIAL / RADIAL / OPENCV
  / FULL_OPENCV ones whose distortion terms are all zero). A model with any other (distorted)
  camera is refused with the instruction to undistort it first, or, when its images are given, it is
  undistorted here with ``pycolmap.undistort_images`` into a temporary folder and that result is
  converted.
* **Views by name.** The registered images, sorted by name, become views 0..V-1; COLMAP's image ids
  (extraction order, not necessarily contiguous) are never used as view ids. ``image_names.txt`` lists
  ``view_id name`` for every view.
* **Convention.** COLMAP's ``cam_from_world`` is already the MVSNet world-to-camera extrinsic. COLMAP puts
  pixel centres at +0.5 (the image origin is the corner of the first pixel), MVSNet and this package at
  integers (see :mod:`monomvsnet.geometry`), so ``cx_mvs = cx_colmap - 0.5`` and ``cy_mvs = cy_colmap - 0.5``.
* **Depth range** per view, from the z of the sparse points that view observes (its track entries):
  ``depth_min = (1 - near_margin) * P_lo`` and ``depth_max = (1 + far_margin) * P_hi`` with the
  percentiles ``(P_lo, P_hi) = (1, 99)`` and margins of 10 % near and 15 % far by default
  (:class:`ConvertConfig`). The percentiles drop outlier points; the margins cover the surface
  between and around the sparse points (sparse points sit on texture, so the nearest and farthest surface
  is rarely a point). A view that observes fewer than ``min_view_points`` points uses every point in
  front of it that projects into the image instead. The cam files carry
  ``depth_min depth_interval num_depth depth_max`` with ``depth_interval = (max - min) / (num_depth - 1)``.
* **Source views** by the MVSNet score: ``s(i, j) = sum over points seen by both of G(theta)``, where theta
  is the angle (degrees) between the rays from the point to the two camera centres and
  ``G = exp(-(theta - theta0)^2 / (2 sigma^2))`` with ``sigma = sigma1`` for ``theta <= theta0`` and
  ``sigma2`` above (theta0 5, sigma1 1, sigma2 10). Each view keeps its best ``num_sources`` (10) views
  with a positive score, best first, in pair.txt.
"""

from __future__ import annotations

import argparse
import logging
import os
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from ..data.cams import CAM_NUM_DEPTH, write_cam_file
from ..data.io import MVSFormatError, imread_checked, imwrite_atomic
from ..data.pairs import write_pair_file
from ..data.sparse import SparseViewConfig, depth_ranges, select_sources, view_selection_scores
from ..utils.atomic import (
    atomic_copy,
    atomic_write_text,
    recover_interrupted_swap,
    remove_dir,
    replace_dir,
)
from ..utils.errors import run_cli
from ..utils.run_dir import check_inputs_apart, check_output_folder, claim_staging, mark_folder, release_lock
from .colmap_model import (
    ColmapError,
    SparseScene,
    distorted_cameras,
    find_model_dir,
    intrinsic_problem,
    read_reconstruction,
    sparse_scene,
    undistort_model,
)

logger = logging.getLogger(__name__)

COPY_SUFFIXES = (".jpg", ".jpeg", ".png")  # what the generic loader reads; anything else becomes PNG


@dataclass
class ConvertConfig(SparseViewConfig):
    """Parameters of the COLMAP -> MVSNet conversion (see the module docstring for the rules): the fields of
    the depth ranges and the view selection (:class:`~monomvsnet.data.sparse.SparseViewConfig`) and these.

    Attributes:
        num_depth: hypotheses declared on the cam files' depth line
            (:data:`~monomvsnet.data.cams.CAM_NUM_DEPTH`).
        overwrite: replace a non-empty output folder (as a whole, once the conversion has succeeded);
            without it such a folder is an error.
    """

    num_depth: int = CAM_NUM_DEPTH
    overwrite: bool = False

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.num_depth < 2:
            raise ValueError(f"need num_depth >= 2, got {self.num_depth}")


def _copy_image(src: Path, dst_stem: Path, size: tuple[int, int]) -> str:
    """Copy (JPEG/PNG) or convert (anything else, to PNG) one image; check its size against its camera."""
    if not src.is_file():
        raise ColmapError(f"image {src} (named in the model) not found")
    try:
        pixels = imread_checked(src, cv2.IMREAD_COLOR, "image", "the image (corrupt or unsupported format)")
    except MVSFormatError as exc:
        raise ColmapError(f"image {src}: {exc.problem}") from None
    if (pixels.shape[1], pixels.shape[0]) != tuple(size):
        raise ColmapError(
            f"image {src} is {pixels.shape[1]}x{pixels.shape[0]} but its camera is {size[0]}x{size[1]}: "
            "are these the images of this model (the undistorted ones for an undistorted model)?"
        )
    suffix = src.suffix.lower()
    if suffix in COPY_SUFFIXES:
        dst = dst_stem.with_suffix(suffix)
        atomic_copy(src, dst)
    else:
        dst = dst_stem.with_suffix(".png")
        imwrite_atomic(dst, pixels)
    return dst.name


def write_scene(scene: SparseScene, out_dir: Path, cfg: ConvertConfig, image_dir: Path | None) -> dict:
    """Write cams/, pair.txt, image_names.txt and (with ``image_dir``) images/ of a converted scene."""
    for v, name in enumerate(scene.names):  # never write a camera file that is no camera
        problem = intrinsic_problem(scene.intrinsics[v])
        if problem is not None:
            raise ColmapError(f"view {v} (image {name}): {problem}; no scene written")
    ranges = depth_ranges(scene, cfg)
    pairs, pair_scores = select_sources(view_selection_scores(scene, cfg), cfg.num_sources)
    (out_dir / "cams").mkdir(parents=True, exist_ok=True)
    for v in range(len(scene.names)):
        d_min, d_max = ranges[v]
        write_cam_file(
            out_dir / "cams" / f"{v:08d}_cam.txt",
            scene.extrinsics[v],
            scene.intrinsics[v],
            d_min,
            (d_max - d_min) / (cfg.num_depth - 1),
            cfg.num_depth,
            d_max,
        )
    write_pair_file(out_dir / "pair.txt", pairs, pair_scores)
    atomic_write_text(out_dir / "image_names.txt", "".join(f"{v} {n}\n" for v, n in enumerate(scene.names)))
    if image_dir is not None:
        (out_dir / "images").mkdir(exist_ok=True)
        for v, name in enumerate(scene.names):
            _copy_image(image_dir / name, out_dir / "images" / f"{v:08d}", scene.sizes[v])
    no_src = [v for v, srcs in pairs if not srcs]
    if no_src:
        logger.warning("views %s share no sparse point with any other view: they get no source views", no_src)
    return {
        "num_views": len(scene.names),
        "num_points": len(scene.points),
        "depth_ranges": ranges.tolist(),
        "pairs": pairs,
        "images": image_dir is not None,
    }


def convert_model(
    model_dir: str | os.PathLike,
    out_dir: str | os.PathLike,
    image_dir: str | os.PathLike | None = None,
    cfg: ConvertConfig | None = None,
    max_image_size: int | None = None,
) -> dict:
    """Convert a COLMAP sparse model (and its images) to a generic MVSNet scene folder.

    Args:
        model_dir: sparse model folder or COLMAP workspace (see :func:`find_model_dir`).
        out_dir: scene folder to write (images/, cams/, pair.txt, image_names.txt).
        image_dir: the images the model's names refer to; None: ``<workspace>/images`` when ``model_dir``
            is a workspace that has one, else no images/ is written (cams and pairs only).
        cfg: conversion parameters.
        max_image_size: longest side of undistorted images (only used when the model is undistorted here).

    Returns:
        Summary dict: num_views, num_points, depth_ranges [V][2], pairs, images (bool), undistorted (bool).

    The scene is written into the sibling folder ``.{out name}.incomplete`` and moved to ``out_dir``
    when it is complete, so ``out_dir`` never holds half a scene or a mix of two; a non-empty
    ``out_dir`` is refused unless ``cfg.overwrite`` and it is a scene of this command that holds no file of
    the user's (:func:`monomvsnet.utils.run_dir.check_output_folder`); then it is replaced as a whole after
    success.

    Raises:
        ColmapError: with what to do (missing/broken model, distorted model without images, fewer than 2
            registered images, images that do not match the model, a non-empty ``out_dir``).
    """
    cfg = cfg or ConvertConfig()
    out_dir = Path(out_dir)
    recover_interrupted_swap(out_dir)
    given = Path(model_dir)
    # The given MODEL may be a COLMAP workspace that holds the output (MODEL/mvs): checked fully against
    # the model folder found in it below.
    check_inputs_apart(out_dir, {"MODEL": given}, "OUT", ColmapError, inside_ok=True)
    inputs = {"--images": image_dir}
    check_output_folder(
        out_dir,
        "colmap2mvs",
        replace=cfg.overwrite,
        option="OUT",
        hint="pass --overwrite to replace it (as a whole, once the conversion has succeeded)",
        inputs=inputs,
        error=ColmapError,
    )
    model_dir = find_model_dir(given)
    if image_dir is None and model_dir != given and (given / "images").is_dir():
        image_dir = given / "images"
        logger.info("using the workspace images in %s", image_dir)
    image_dir = None if image_dir is None else Path(image_dir)
    check_inputs_apart(out_dir, {"MODEL": model_dir, "the images": image_dir}, "OUT", ColmapError)
    staging, lock = claim_staging(out_dir, "OUT", ColmapError)
    try:
        summary = _convert(model_dir, staging, image_dir, cfg, max_image_size)
        mark_folder(staging, "colmap2mvs")
        replace_dir(staging, out_dir)
    except BaseException:
        remove_dir(staging)
        raise
    finally:
        release_lock(lock)
    return summary


def _convert(
    model_dir: Path, out_dir: Path, image_dir: Path | None, cfg: ConvertConfig, max_image_size: int | None
) -> dict:
    """convert_model's work, into the (empty) folder ``out_dir``."""
    rec = read_reconstruction(model_dir)
    bad = distorted_cameras(rec)
    if not bad or image_dir is None:
        summary = write_scene(sparse_scene(rec), out_dir, cfg, image_dir)
        return {**summary, "undistorted": False}
    logger.info("undistorting (cameras %s) with pycolmap", ", ".join(f"{c}: {m}" for c, m in bad.items()))
    with tempfile.TemporaryDirectory(dir=out_dir, prefix=".undistort-") as tmp:
        und_model, und_images = undistort_model(model_dir, image_dir, tmp, max_image_size)
        summary = write_scene(sparse_scene(read_reconstruction(und_model)), out_dir, cfg, und_images)
    return {**summary, "undistorted": True}


def main(argv: list[str] | None = None) -> int:
    """Console script ``monomvsnet-colmap2mvs``: the exit status (2 with ``error: ...`` for a user error)."""
    return run_cli(_main, argv, prog="monomvsnet-colmap2mvs")


def _main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("model", type=Path, help="COLMAP sparse model folder (.bin or .txt) or workspace")
    parser.add_argument("out", type=Path, help="output MVSNet scene folder")
    parser.add_argument(
        "--images", type=Path, help="the model's image folder (needed for images/ and undistortion)"
    )
    parser.add_argument("--num-sources", type=int, default=ConvertConfig.num_sources)
    parser.add_argument("--num-depth", type=int, default=ConvertConfig.num_depth)
    parser.add_argument("--near-margin", type=float, default=ConvertConfig.near_margin)
    parser.add_argument("--far-margin", type=float, default=ConvertConfig.far_margin)
    parser.add_argument(
        "--max-image-size", type=int, help="longest side of undistorted images (default: keep)"
    )
    parser.add_argument(
        "--overwrite",
        action="store_true",
        help="replace a non-empty OUT as a whole once the conversion succeeded",
    )
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(message)s")
    cfg = ConvertConfig(
        num_depth=args.num_depth,
        near_margin=args.near_margin,
        far_margin=args.far_margin,
        num_sources=args.num_sources,
        overwrite=args.overwrite,
    )
    s = convert_model(args.model, args.out, args.images, cfg, args.max_image_size)
    d = np.array(s["depth_ranges"])
    logger.info(
        "wrote %d views (%s), %d sparse points, depth %.4g..%.4g, to %s",
        s["num_views"],
        "with images" if s["images"] else "cams and pairs only, no images/",
        s["num_points"],
        d[:, 0].min(),
        d[:, 1].max(),
        args.out,
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
