"""What the steps of ``monomvsnet-reconstruct`` share and its first four steps: the options
(:class:`ReconstructConfig`) and error, the timed log line of every step (:class:`Step`), step 1 (the
photos, each checked to decode) and steps 2-4 (pycolmap's SIFT features, matching and incremental
mapping). The pipeline and its outputs: :mod:`monomvsnet.sfm.reconstruct`.
"""

from __future__ import annotations

import logging
import os
import time
from dataclasses import dataclass, field
from pathlib import Path

import cv2

from ..config.sections import WeightsSection
from ..data.io import MVSFormatError, imread_checked
from ..utils.errors import UserError
from .colmap import ConvertConfig
from .colmap_model import import_pycolmap

logger = logging.getLogger(__name__)

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".tif", ".tiff", ".bmp", ".webp")
# Photo formats OpenCV does not decode: refused by name rather than ignored (docs/own-photos.md).
UNSUPPORTED_PHOTO_SUFFIXES = (
    ".heic", ".heif", ".hif", ".avif",  # HEIF containers (phones)
    ".dng", ".raw", ".cr2", ".cr3", ".crw", ".nef", ".nrw", ".arw", ".srf", ".sr2", ".orf", ".rw2",
    ".raf", ".pef", ".srw", ".x3f", ".3fr", ".erf", ".kdc", ".mrw", ".mos", ".iiq", ".rwl",  # camera RAW
)  # fmt: skip
MATCHERS = ("exhaustive", "sequential")
STOPS = ("sfm", "scene", "depth", "ply")
NUM_STEPS = 8


class ReconstructError(UserError, RuntimeError):
    """A step cannot run or failed; the message says why and what to try."""


@dataclass
class ReconstructConfig:
    """Options of :func:`reconstruct`.

    Attributes:
        camera_model: COLMAP model estimated by SfM; SIMPLE_RADIAL (COLMAP's default) suits most photos,
            PINHOLE/SIMPLE_PINHOLE images that are already undistorted.
        single_camera: one camera shared by all images (one device, fixed zoom); else COLMAP's AUTO mode.
        matcher: "exhaustive" or "sequential".
        max_num_features: SIFT features per image.
        max_image_size: longest side of the undistorted (MVS) images (COLMAP's undistorter rescales
            larger ones); None or 0 keeps the full size. 1600 keeps CPU inference practical (a 1600x1200
            view takes about 25 times as long as the 320x256 synthetic one).
        seed: pycolmap random seed (RANSAC, mapping), for repeatable runs.
        until: last output to produce: "sfm", "scene", "depth" or "ply".
        overwrite: replace this command's earlier outputs in OUT_DIR (else they are an error).
        convert: conversion parameters.
        weights: MonoMVSNet checkpoint and backbone weights, or ``random`` for the untrained network
            (smoke tests only): the inference run's ``weights`` section (as test.py's).
        inference_config: YAML file or shipped preset name of the inference run; None: the shipped
            ``generic_test`` preset (``configs/generic_test.yaml``; the defaults of InferenceConfig where
            it is not there).
        inference_overrides: dotted KEY=VALUE overrides of that run (e.g. ``dataset.max_w=1152``).
        fusion_config, fusion_overrides: the same for fusion (None: the shipped ``fusion_tnt``, the
            Tanks and Temples dynamic fusion, whose base setting is meant for your own scenes).
    """

    camera_model: str = "SIMPLE_RADIAL"
    single_camera: bool = False
    matcher: str = "exhaustive"
    max_num_features: int = 8192
    max_image_size: int | None = 1600
    seed: int = 0
    until: str = "ply"
    overwrite: bool = False
    convert: ConvertConfig = field(default_factory=ConvertConfig)
    weights: WeightsSection = field(default_factory=WeightsSection)
    inference_config: str | None = None
    inference_overrides: list[str] = field(default_factory=list)
    fusion_config: str | None = None
    fusion_overrides: list[str] = field(default_factory=list)

    def __post_init__(self) -> None:
        if self.matcher not in MATCHERS:
            raise ValueError(f"matcher must be one of {MATCHERS}, got {self.matcher!r}")
        if self.until not in STOPS:
            raise ValueError(f"until must be one of {STOPS}, got {self.until!r}")


def list_images(image_dir: str | os.PathLike) -> list[str]:
    """Names of the images in ``image_dir`` (top level, sorted), each checked to decode.

    Raises:
        ReconstructError: missing or empty folder, HEIC/HEIF or camera RAW photos (listed: convert them
            to JPEG first), no file with an image suffix, fewer than 2 images, or files that do not
            decode or are truncated (all of them listed).
    """
    folder = Path(image_dir)
    if not folder.is_dir():
        raise ReconstructError(f"image folder {folder} does not exist")
    files = sorted(p for p in folder.iterdir() if p.is_file() and not p.name.startswith("."))
    if not files:
        raise ReconstructError(f"image folder {folder} is empty: put the photos (JPEG or PNG) there")
    unsupported = [p.name for p in files if p.suffix.lower() in UNSUPPORTED_PHOTO_SUFFIXES]
    listed = f"{', '.join(unsupported[:10])}{' ...' if len(unsupported) > 10 else ''}"
    images = [p for p in files if p.suffix.lower() in IMAGE_SUFFIXES]
    others = sorted({p.suffix.lower() or p.name for p in files if p not in images})
    if not images:
        raise ReconstructError(
            f"no images in {folder}: found {len(files)} file(s) of type {', '.join(others)}; "
            f"supported are {', '.join(IMAGE_SUFFIXES)} (convert e.g. HEIC or RAW photos to JPEG first"
            + (f": {listed})" if unsupported else ")")
        )
    bad = [p.name for p in images if not _decodes(p)]
    if bad:
        raise ReconstructError(
            f"{len(bad)} of {len(images)} image(s) in {folder} cannot be decoded (corrupt, truncated or not "
            f"the format their suffix says): {', '.join(bad[:10])}{' ...' if len(bad) > 10 else ''}; "
            "remove or re-export them"
        )
    if unsupported:
        raise ReconstructError(
            f"{len(unsupported)} photo(s) in {folder} are HEIC/HEIF or camera RAW, which cannot be read: "
            f"{listed}; convert them to JPEG first (or remove them)"
        )
    if others:
        logger.warning(
            "ignoring %d file(s) of type %s in %s", len(files) - len(images), ", ".join(others), folder
        )
    if len(images) < 2:
        raise ReconstructError(
            f"only {len(images)} image in {folder}: MVS needs at least 2 overlapping photos"
        )
    return [p.name for p in images]


def _decodes(path: Path) -> bool:
    """The image decodes and is complete (a reduced greyscale decode is enough to tell)."""
    try:
        imread_checked(path, cv2.IMREAD_REDUCED_GRAYSCALE_8, "image", "the image")
    except MVSFormatError:
        return False
    return True


class Step:
    """Context manager logging '[k/N] what' at the start and its time at the end."""

    def __init__(self, k: int, what: str) -> None:
        self.k, self.what, self.seconds = k, what, 0.0

    def __enter__(self) -> Step:
        logger.info("[%d/%d] %s ...", self.k, NUM_STEPS, self.what)
        self._t0 = time.perf_counter()
        return self

    def __exit__(self, exc_type, *_) -> None:
        self.seconds = round(time.perf_counter() - self._t0, 2)
        if exc_type is None:
            logger.info("[%d/%d] done in %.1f s", self.k, NUM_STEPS, self.seconds)


def run_sfm(image_dir: Path, names: list[str], sfm_dir: Path, cfg: ReconstructConfig) -> tuple[Path, dict]:
    """Steps 2-4: features, matches and incremental mapping into ``sfm_dir``.

    Returns:
        (folder of the largest model, summary with per-step seconds and registered / unregistered names).

    Raises:
        ReconstructError: SfM produced no model.
    """
    pycolmap = import_pycolmap()
    models = [m for m in pycolmap.CameraModelId.__members__ if m != "INVALID"]
    if cfg.camera_model not in models:
        raise ReconstructError(f"unknown camera model {cfg.camera_model!r}; COLMAP's are {', '.join(models)}")
    pycolmap.set_random_seed(cfg.seed)
    sfm_dir.mkdir(parents=True, exist_ok=True)
    database = sfm_dir / "database.db"
    times = {}

    with Step(2, f"feature extraction ({len(names)} images, {cfg.camera_model})") as t:
        extraction = pycolmap.FeatureExtractionOptions()
        extraction.sift.max_num_features = cfg.max_num_features
        pycolmap.extract_features(
            database,
            image_dir,
            image_names=names,
            camera_mode=pycolmap.CameraMode.SINGLE if cfg.single_camera else pycolmap.CameraMode.AUTO,
            reader_options=pycolmap.ImageReaderOptions(camera_model=cfg.camera_model),
            extraction_options=extraction,
        )
    times["features_s"] = t.seconds
    with Step(3, f"{cfg.matcher} matching") as t:
        if cfg.matcher == "exhaustive":
            pycolmap.match_exhaustive(database)
        else:
            pycolmap.match_sequential(database)
    times["matching_s"] = t.seconds

    with Step(4, "incremental mapping") as t:
        options = pycolmap.IncrementalPipelineOptions()
        options.random_seed = cfg.seed
        (sfm_dir / "sparse").mkdir(exist_ok=True)
        models = pycolmap.incremental_mapping(database, image_dir, sfm_dir / "sparse", options)
    times["mapping_s"] = t.seconds
    if not models:
        raise ReconstructError(
            f"SfM could not build a model from the {len(names)} images (no image pair with enough matches to "
            "start): the photos need more overlap (60-80 % between neighbours), more texture, or less blur"
        )
    best = max(models, key=lambda k: models[k].num_reg_images())
    rec = models[best]
    registered = sorted(rec.images[i].name for i in rec.reg_image_ids())
    missing = sorted(set(names) - set(registered))
    if len(models) > 1:
        logger.warning(
            "SfM split the images into %d models (registered: %s); keeping model %d",
            len(models),
            ", ".join(str(m.num_reg_images()) for m in models.values()),
            best,
        )
    if missing:
        logger.warning("%d image(s) not registered: %s", len(missing), ", ".join(missing))
    return sfm_dir / "sparse" / str(best), {
        **times,
        "num_models": len(models),
        "registered": registered,
        "not_registered": missing,
        "num_sparse_points": rec.num_points3D(),
        "mean_reprojection_error_px": rec.compute_mean_reprojection_error(),
    }
