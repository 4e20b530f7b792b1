"""A COLMAP text model (``cameras.txt``, ``images.txt``, ``points3D.txt``) read into a
:class:`~monomvsnet.sfm.colmap_model.SparseScene` without pycolmap, and written from one.

The text model is how ETH3D ships its calibration (``dslr_calibration_undistorted/``, PINHOLE cameras).
The rules are those of :func:`~monomvsnet.sfm.colmap_model.sparse_scene`: registered images sorted by
name become views 0..V-1, ``cam_from_world`` (quaternion ``qw qx qy qz`` and ``t``) is the world-to-camera
extrinsic, and the principal point moves by -0.5 px from COLMAP's pixel-corner origin to the MVSNet
pixel-centre convention. Only PINHOLE and SIMPLE_PINHOLE cameras (and radial ones with zero terms) are
accepted.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from ..sfm.colmap_model import ColmapError, SparseScene, intrinsic_problem
from ..utils.atomic import atomic_write_text

MODEL_FILES = ("cameras.txt", "images.txt", "points3D.txt")

# Parameter count and index of the first distortion term of the models that are a pinhole when every
# distortion term is zero (COLMAP's camera model list).
_CAMERA_PARAMS = {
    "SIMPLE_PINHOLE": (3, 3),
    "PINHOLE": (4, 4),
    "SIMPLE_RADIAL": (4, 3),
    "RADIAL": (5, 3),
    "OPENCV": (8, 4),
    "FULL_OPENCV": (12, 4),
}


def _data_lines(path: Path) -> list[tuple[int, str]]:
    """(1-based line number, text) of the lines that are not comments; blank lines kept (an image
    without observations has an empty second line)."""
    if not path.is_file():
        raise ColmapError(f"COLMAP text model file {path} not found")
    lines = path.read_text(encoding="utf-8").splitlines()
    return [(i + 1, line.strip()) for i, line in enumerate(lines) if not line.lstrip().startswith("#")]


def quaternion_to_rotation(q: np.ndarray) -> np.ndarray:
    """3x3 rotation of a unit quaternion (qw, qx, qy, qz), normalised first."""
    w, x, y, z = np.asarray(q, dtype=np.float64) / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def rotation_to_quaternion(R: np.ndarray) -> np.ndarray:
    """(qw, qx, qy, qz) with qw >= 0 of a 3x3 rotation (the eigenvector method, stable everywhere)."""
    R = np.asarray(R, dtype=np.float64)
    K = (
        np.array(
            [
                [R[0, 0] - R[1, 1] - R[2, 2], R[1, 0] + R[0, 1], R[2, 0] + R[0, 2], R[2, 1] - R[1, 2]],
                [R[1, 0] + R[0, 1], R[1, 1] - R[0, 0] - R[2, 2], R[2, 1] + R[1, 2], R[0, 2] - R[2, 0]],
                [R[2, 0] + R[0, 2], R[2, 1] + R[1, 2], R[2, 2] - R[0, 0] - R[1, 1], R[1, 0] - R[0, 1]],
                [R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1], R[0, 0] + R[1, 1] + R[2, 2]],
            ]
        )
        / 3.0
    )
    _, vectors = np.linalg.eigh(K)
    x, y, z, w = vectors[:, -1]
    q = np.array([w, x, y, z])
    return q if w >= 0 else -q


def _parse(path: Path, lineno: int, tokens: list[str], what: str) -> list[float]:
    try:
        return [float(t) for t in tokens]
    except ValueError:
        raise ColmapError(
            f"{path} line {lineno}: expected numbers in {what}, got {' '.join(tokens)[:60]!r}"
        ) from None


def _read_cameras(path: Path) -> dict[int, tuple[np.ndarray, tuple[int, int]]]:
    """{camera id: (K in the MVSNet convention, (width, height))}."""
    cameras = {}
    for lineno, line in _data_lines(path):
        if not line:
            continue
        tokens = line.split()
        if len(tokens) < 5:
            raise ColmapError(f"{path} line {lineno}: expected CAMERA_ID MODEL WIDTH HEIGHT PARAMS")
        model = tokens[1]
        values = _parse(path, lineno, [tokens[0], *tokens[2:]], "the camera line")
        cam_id, width, height, params = int(values[0]), int(values[1]), int(values[2]), values[3:]
        layout = _CAMERA_PARAMS.get(model)
        if layout is None or len(params) != layout[0] or any(params[layout[1] :]):
            raise ColmapError(
                f"{path} line {lineno}: camera {cam_id} is {model} with parameters "
                f"{' '.join(tokens[4:])[:60]}; MVS needs PINHOLE or SIMPLE_PINHOLE "
                "cameras (the undistorted calibration)"
            )
        if layout[1] == 3:  # one focal length
            fx = fy = params[0]
            cx, cy = params[1:3]
        else:
            fx, fy, cx, cy = params[:4]
        K = np.array([[fx, 0.0, cx - 0.5], [0.0, fy, cy - 0.5], [0.0, 0.0, 1.0]])
        problem = intrinsic_problem(K)
        if problem is not None:
            raise ColmapError(f"{path} line {lineno}: camera {cam_id}: {problem}")
        cameras[cam_id] = (K, (width, height))
    return cameras


def read_text_model(model_dir: str | os.PathLike, min_images: int = 2) -> SparseScene:
    """The :class:`SparseScene` of a COLMAP text model folder.

    Raises:
        ColmapError: a missing or malformed file (naming it and the line), a distorted camera, an image of
            an unknown camera, duplicate names, fewer than ``min_images`` images.
    """
    folder = Path(model_dir)
    cams_path, images_path, points_path = (folder / name for name in MODEL_FILES)
    cameras = _read_cameras(cams_path)
    lines = _data_lines(images_path)
    while lines and not lines[-1][1]:
        lines.pop()
    images = {}  # image id: (name, E, camera id)
    for k in range(0, len(lines), 2):
        lineno, line = lines[k]
        tokens = line.split()
        if len(tokens) < 10:
            raise ColmapError(
                f"{images_path} line {lineno}: expected IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME"
            )
        values = _parse(images_path, lineno, tokens[:9], "the image line")
        image_id, cam_id, name = int(values[0]), int(values[8]), " ".join(tokens[9:])
        if cam_id not in cameras:
            raise ColmapError(
                f"{images_path} line {lineno}: image {name} uses camera {cam_id}, not in {cams_path}"
            )
        E = np.eye(4)
        E[:3, :3], E[:3, 3] = quaternion_to_rotation(values[1:5]), values[5:8]
        images[image_id] = (name, E, cam_id)
    names = sorted(n for n, _, _ in images.values())
    if len(set(names)) != len(names):
        raise ColmapError(f"{images_path}: two images share a name; views are mapped by name")
    if len(names) < min_images:
        raise ColmapError(f"{images_path} lists {len(names)} image(s); MVS needs at least {min_images}")
    view_of_name = {n: v for v, n in enumerate(names)}
    view_of = {i: view_of_name[n] for i, (n, _, _) in images.items()}
    by_view = sorted(images.values(), key=lambda item: view_of_name[item[0]])
    points, obs_point, obs_view = [], [], []
    for lineno, line in _data_lines(points_path):
        if not line:
            continue
        tokens = line.split()
        values = _parse(points_path, lineno, tokens, "the point line")
        if len(values) < 8 or (len(values) - 8) % 2:
            raise ColmapError(
                f"{points_path} line {lineno}: expected ID X Y Z R G B ERROR (IMAGE_ID POINT2D_IDX)*"
            )
        views = sorted({view_of[int(i)] for i in values[8::2] if int(i) in view_of})
        if views:
            obs_point += [len(points)] * len(views)
            obs_view += views
            points.append(values[1:4])
    return SparseScene(
        names=names,
        intrinsics=np.stack([cameras[c][0] for _, _, c in by_view]),
        extrinsics=np.stack([E for _, E, _ in by_view]),
        sizes=np.array([cameras[c][1] for _, _, c in by_view], dtype=np.int64),
        points=np.array(points, dtype=np.float64).reshape(-1, 3),
        obs_point=np.array(obs_point, dtype=np.int64),
        obs_view=np.array(obs_view, dtype=np.int64),
    )


def write_text_model(
    scene: SparseScene, folder: str | os.PathLike, image_ids: list[int] | None = None
) -> None:
    """Write ``scene`` as a COLMAP text model (one PINHOLE camera per view, full precision).

    Args:
        scene: the model; K in the MVSNet convention (written with +0.5 px).
        folder: created if needed.
        image_ids: COLMAP image id of each view (default 1..V); any distinct positive ints.
    """
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    ids = list(range(1, len(scene.names) + 1)) if image_ids is None else list(image_ids)
    cams = ["# Camera list: CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]"]
    for v, K in enumerate(scene.intrinsics):
        w, h = scene.sizes[v]
        params = (K[0, 0], K[1, 1], K[0, 2] + 0.5, K[1, 2] + 0.5)
        cams.append(f"{v + 1} PINHOLE {int(w)} {int(h)} " + " ".join(repr(float(p)) for p in params))
    observations: list[list[str]] = [[] for _ in scene.names]
    tracks: list[list[str]] = [[] for _ in range(len(scene.points))]
    for p, v in zip(scene.obs_point.tolist(), scene.obs_view.tolist()):
        x = scene.extrinsics[v][:3, :3] @ scene.points[p] + scene.extrinsics[v][:3, 3]
        uv = (scene.intrinsics[v] @ x)[:2] / x[2] + 0.5
        tracks[p].append(f"{ids[v]} {len(observations[v])}")
        observations[v].append(f"{float(uv[0])!r} {float(uv[1])!r} {p + 1}")
    imgs = [
        "# Image list: IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME; POINTS2D[] (X, Y, POINT3D_ID)"
    ]
    for v in sorted(range(len(scene.names)), key=lambda v: ids[v]):
        E = scene.extrinsics[v]
        pose = [*rotation_to_quaternion(E[:3, :3]), *E[:3, 3]]
        imgs.append(f"{ids[v]} " + " ".join(repr(float(x)) for x in pose) + f" {v + 1} {scene.names[v]}")
        imgs.append(" ".join(observations[v]))
    pts = ["# 3D point list: POINT3D_ID, X, Y, Z, R, G, B, ERROR, TRACK[] as (IMAGE_ID, POINT2D_IDX)"]
    for p, xyz in enumerate(scene.points):
        pts.append(
            f"{p + 1} " + " ".join(repr(float(c)) for c in xyz) + " 128 128 128 0.5 " + " ".join(tracks[p])
        )
    for name, rows in zip(MODEL_FILES, (cams, imgs, pts)):
        atomic_write_text(folder / name, "\n".join(rows) + "\n")
