"""A COLMAP sparse model read through pycolmap and checked for MVS: the model folder (itself,
``sparse/`` or ``sparse/0/``), the pinhole test of its cameras, the registered views sorted by name with K
in the MVSNet pixel-centre convention (:class:`SparseScene`), and pycolmap's undistortion.

The rules are those of the conversion, :mod:`monomvsnet.sfm.colmap`, which writes the MVSNet scene.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..utils.errors import UserError

PINHOLE_MODELS = ("SIMPLE_PINHOLE", "PINHOLE")
# Perspective models that are a pinhole when all their distortion terms are zero (COLMAP's undistorter
# copies such cameras unchanged). Fisheye models are not: their projection differs even with zero terms.
RADIAL_MODELS = ("SIMPLE_RADIAL", "RADIAL", "OPENCV", "FULL_OPENCV")
INSTALL_HINT = "pip install 'pycolmap>=4' (or: pip install 'monomvsnet[colmap]')"
# Tested with 4.0.0 and 4.2.1. 3.13 differs in the SfM principal point (1 px), 3.12 has no
# FeatureExtractionOptions, 3.10-3.11 expose Image.cam_from_world as a property, not a method.
MIN_PYCOLMAP = (4, 0)


class ColmapError(UserError, RuntimeError):
    """A COLMAP model or image folder that cannot be converted; the message says what to do."""


def import_pycolmap():
    """The pycolmap module, or a ColmapError with the install command (pycolmap is an optional extra)."""
    try:
        import pycolmap
    except ImportError as exc:
        raise ColmapError(f"this step needs pycolmap, which is not installed: {INSTALL_HINT}") from exc
    version = getattr(pycolmap, "__version__", "0")
    numbers = tuple(int(x) for x in version.split(".")[:2] if x.isdigit())
    if numbers < MIN_PYCOLMAP:
        raise ColmapError(f"pycolmap {version} is too old, this needs >= 4.0: {INSTALL_HINT}")
    return pycolmap


@dataclass(eq=False)
class SparseScene:
    """A registered COLMAP model in MVSNet conventions, views sorted by image name.

    Attributes:
        names: [V] image names as stored in the model (paths relative to its image folder).
        intrinsics: [V, 3, 3] K in the MVSNet pixel-centre convention.
        extrinsics: [V, 4, 4] world-to-camera.
        sizes: [V, 2] image (width, height).
        points: [P, 3] sparse 3-D points.
        obs_point, obs_view: [M] one entry per observation: point index and view index.
    """

    names: list[str]
    intrinsics: np.ndarray
    extrinsics: np.ndarray
    sizes: np.ndarray
    points: np.ndarray
    obs_point: np.ndarray
    obs_view: np.ndarray


def find_model_dir(path: str | os.PathLike) -> Path:
    """The sparse-model folder of ``path``: itself, ``path/sparse`` or ``path/sparse/0``.

    Raises:
        ColmapError: none of them holds ``cameras.bin`` or ``cameras.txt``.
    """
    path = Path(path)
    for cand in (path, path / "sparse", path / "sparse" / "0"):
        if (cand / "cameras.bin").is_file() or (cand / "cameras.txt").is_file():
            return cand
    if not path.exists():
        raise ColmapError(f"COLMAP model folder {path} does not exist")
    raise ColmapError(
        f"no COLMAP sparse model in {path}: expected cameras/images/points3D (.bin or .txt) there, "
        "in sparse/ or in sparse/0/"
    )


def read_reconstruction(model_dir: str | os.PathLike):
    """pycolmap.Reconstruction of a model folder (see :func:`find_model_dir`), with a clear error."""
    pycolmap = import_pycolmap()
    model_dir = find_model_dir(model_dir)
    try:
        return pycolmap.Reconstruction(model_dir)
    except Exception as exc:  # pycolmap raises plain RuntimeErrors (or ValueError) for broken files
        raise ColmapError(f"could not read the COLMAP model in {model_dir}: {exc}") from exc


def is_pinhole(camera) -> bool:
    """True for PINHOLE / SIMPLE_PINHOLE, and for the radial / OpenCV models with all distortion terms 0."""
    name = camera.model.name
    if name in PINHOLE_MODELS:
        return True
    extra = np.asarray(camera.params, dtype=np.float64)[list(camera.extra_params_idxs())]
    return name in RADIAL_MODELS and not np.any(extra)


def distorted_cameras(rec) -> dict[int, str]:
    """{camera_id: model name} of the registered images' cameras that are no pinhole (:func:`is_pinhole`)."""
    used = {rec.images[i].camera_id for i in rec.reg_image_ids()}
    return {c: rec.cameras[c].model.name for c in sorted(used) if not is_pinhole(rec.cameras[c])}


def _intrinsic(camera) -> np.ndarray:
    # COLMAP pixel centres are at +0.5, ours at integers.
    cx, cy = camera.principal_point_x - 0.5, camera.principal_point_y - 0.5
    return np.array([[camera.focal_length_x, 0.0, cx], [0.0, camera.focal_length_y, cy], [0.0, 0.0, 1.0]])


def intrinsic_problem(K: np.ndarray) -> str | None:
    """Why a 3x3 pinhole K cannot be written (non-finite, a focal length <= 0: singular), or None."""
    K = np.asarray(K, dtype=np.float64)
    if K.shape != (3, 3) or not np.isfinite(K).all():
        return f"its intrinsic matrix is not a finite 3x3 matrix: {K.tolist()}"
    if not (K[0, 0] > 0 and K[1, 1] > 0) or abs(np.linalg.det(K)) < 1e-12:
        return f"its intrinsic matrix is singular (focal lengths fx={K[0, 0]:g}, fy={K[1, 1]:g} must be > 0)"
    return None


def sparse_scene(rec, min_images: int = 2) -> SparseScene:
    """Convert a pycolmap Reconstruction with pinhole cameras to a :class:`SparseScene`.

    Raises:
        ColmapError: fewer than ``min_images`` registered images, a distorted camera, or two images with
            the same name.
    """
    reg = list(rec.reg_image_ids())
    if len(reg) < min_images:
        raise ColmapError(
            f"the model has {len(reg)} registered image(s); MVS needs at least {min_images} "
            "(SfM could not register more: add overlapping, textured photos)"
        )
    bad = distorted_cameras(rec)
    if bad:
        listed = ", ".join(f"camera {c}: {m}" for c, m in bad.items())
        raise ColmapError(
            f"the model has distorted cameras ({listed}); MVS needs PINHOLE or SIMPLE_PINHOLE. "
            "Undistort first (colmap image_undistorter --input_path MODEL --image_path IMAGES "
            "--output_path DENSE, then convert DENSE), or pass the images (--images) and the model is "
            "undistorted here with pycolmap"
        )
    by_name = {rec.images[i].name: i for i in reg}
    if len(by_name) != len(reg):
        raise ColmapError(
            "two registered images share a name; views are mapped by name, names must be unique"
        )
    names = sorted(by_name)
    view_of = {by_name[n]: v for v, n in enumerate(names)}
    Ks, Es, sizes = [], [], []
    for name in names:
        image = rec.images[by_name[name]]
        camera = rec.cameras[image.camera_id]
        E = np.eye(4)
        E[:3] = image.cam_from_world().matrix()
        K = _intrinsic(camera)
        problem = intrinsic_problem(K)
        if problem is not None:
            raise ColmapError(
                f"camera {image.camera_id} ({camera.model.name}, used by image {name}): {problem}; "
                "the model cannot be converted (re-run SfM or fix the camera)"
            )
        Ks.append(K)
        Es.append(E)
        sizes.append((camera.width, camera.height))
    points, obs_point, obs_view = [], [], []
    for point in rec.points3D.values():
        views = [view_of[e.image_id] for e in point.track.elements if e.image_id in view_of]
        if views:
            obs_point += [len(points)] * len(views)
            obs_view += views
            points.append(point.xyz)
    return SparseScene(
        names=names,
        intrinsics=np.stack(Ks),
        extrinsics=np.stack(Es),
        sizes=np.array(sizes, dtype=np.int64),
        points=np.array(points, dtype=np.float64).reshape(-1, 3),
        obs_point=np.array(obs_point, dtype=np.int64),
        obs_view=np.array(obs_view, dtype=np.int64),
    )


def undistort_model(
    model_dir: str | os.PathLike,
    image_dir: str | os.PathLike,
    out_dir: str | os.PathLike,
    max_image_size: int | None = None,
) -> tuple[Path, Path]:
    """Undistort a model and its images with pycolmap (COLMAP workspace under ``out_dir``).

    Returns:
        (undistorted model folder, undistorted image folder).
    """
    pycolmap = import_pycolmap()
    out_dir = Path(out_dir)
    options = pycolmap.UndistortCameraOptions()
    if max_image_size:
        options.max_image_size = int(max_image_size)
    try:
        pycolmap.undistort_images(out_dir, find_model_dir(model_dir), image_dir, undistort_options=options)
    except Exception as exc:
        raise ColmapError(
            f"undistortion of {model_dir} with the images in {image_dir} failed: {exc}"
        ) from exc
    return out_dir / "sparse", out_dir / "images"
