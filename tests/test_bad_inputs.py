"""Bad input gets a one-line error, and metrics never hide failure.

Each case builds a small valid input (the synthetic renderer's scene, rendered once per session, or a
hand-made file), corrupts one thing and checks that the reader, loader or evaluator raises a
:class:`~monomvsnet.utils.errors.UserError` whose one-line message names the file (or key) and the fault, or,
for the metrics, that the result reports the failure instead of a good score.
"""

import json
import logging
import math
import shutil
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from helpers import make_gt
from torch.utils.data import DataLoader

from monomvsnet.config.io import ConfigError
from monomvsnet.data.cams import read_cam_file, write_cam_file
from monomvsnet.data.io import MVSFormatError, read_image, read_pfm, write_image, write_pfm
from monomvsnet.data.pairs import read_pair_file, write_pair_file
from monomvsnet.data.ply import ply_vertex_count, read_ply_points, write_ply
from monomvsnet.data.registry import build_dataset
from monomvsnet.demo import score_cloud, summary
from monomvsnet.eval import depth as eval_depth
from monomvsnet.eval import dtu as eval_dtu
from monomvsnet.eval.metrics import depth_error_metrics
from monomvsnet.eval.tanks.evaluate import (
    evaluate_scene,
    read_crop_volume,
    read_transform,
    write_crop_volume,
    write_trajectory,
)
from monomvsnet.eval.tanks.submission import SubmissionError, package_submission, split_scenes
from monomvsnet.fusion.config import load_fusion_config
from monomvsnet.fusion.scan import run_fusion
from monomvsnet.sfm.colmap import ConvertConfig, write_scene
from monomvsnet.sfm.colmap_model import ColmapError, SparseScene
from monomvsnet.sfm.steps import ReconstructError, list_images
from monomvsnet.utils.errors import UserError, one_line

W = H = 128
V = 4


@pytest.fixture(scope="module")
def scene(synthetic_scene):
    """A 4-view 128x128 synthetic scene in the generic, DTU-test and DTU-training layouts (3 sources
    per view)."""
    layouts = ("generic", "dtu_test", "dtu_training")
    return synthetic_scene(seed=0, num_views=V, width=W, height=H, layouts=layouts, lights=1)


@pytest.fixture()
def generic(scene, tmp_path):
    """A writable copy of the generic scene."""
    shutil.copytree(scene / "generic", tmp_path / "generic")
    return tmp_path / "generic"


def raises_user_error(call, *fragments: str, kind: type = MVSFormatError) -> UserError:
    """Run ``call``; it must raise a UserError of type ``kind`` whose one-line message contains every
    fragment."""
    with pytest.raises(UserError) as info:
        call()
    assert isinstance(info.value, kind), type(info.value)
    message = one_line(info.value)
    assert "\n" not in message
    for fragment in fragments:
        assert str(fragment) in message, (fragment, message)
    return info.value


def truncate(path: Path, keep: float = 0.5) -> None:
    data = path.read_bytes()
    path.write_bytes(data[: int(len(data) * keep)])


def photo(seed: int = 0, size=(96, 80)) -> np.ndarray:
    """A textured RGB image (smooth noise, so that JPEG data spans the whole file)."""
    rng = np.random.default_rng(seed)
    small = rng.integers(0, 255, (size[1] // 8, size[0] // 8, 3), dtype=np.uint8)
    return cv2.resize(small, size, interpolation=cv2.INTER_CUBIC)


# ----------------------------------------------------------------------------------------------------
# Images


def _jpeg_with_thumbnail(path: Path) -> bytes:
    """A JPEG whose APP1 segment embeds a complete thumbnail JPEG (with its own FFD9), as EXIF does."""
    ok, thumb = cv2.imencode(".jpg", photo(1, (16, 16)))
    assert ok
    ok, main = cv2.imencode(".jpg", photo(2))
    assert ok
    payload = b"Exif\0\0" + thumb.tobytes()
    app1 = b"\xff\xe1" + (len(payload) + 2).to_bytes(2, "big") + payload
    data = main.tobytes()
    data = data[:2] + app1 + data[2:]
    path.write_bytes(data)
    return data


@pytest.mark.parametrize(
    "case, fragment",
    [
        ("garbage", "OpenCV could not decode"),
        ("truncated_jpeg", "truncated JPEG"),
        ("truncated_progressive_jpeg", "truncated JPEG"),
        ("truncated_jpeg_with_thumbnail", "truncated JPEG"),
        ("png_without_iend", ("truncated PNG", "could not decode")),  # libpng itself fails on most
    ],
)
def test_bad_image_is_a_format_error(tmp_path, case, fragment):
    """An image that does not decode, or decodes only partly (OpenCV fills a truncated JPEG with grey and
    warns only), is an MVSFormatError naming the file and the fault."""
    path = tmp_path / ("photo.png" if "png" in case else "photo.jpg")
    if case == "garbage":
        path.write_bytes(b"this is not a JPEG file")
    elif case == "truncated_jpeg":
        write_image(path, photo())
        truncate(path, 0.6)
    elif case == "truncated_progressive_jpeg":
        ok, data = cv2.imencode(".jpg", photo(), [cv2.IMWRITE_JPEG_PROGRESSIVE, 1])
        path.write_bytes(data.tobytes()[: int(len(data) * 0.7)])
    elif case == "truncated_jpeg_with_thumbnail":
        data = _jpeg_with_thumbnail(path)
        path.write_bytes(data[:-200])  # the thumbnail's FFD9 is still there, the main image's is not
    else:
        write_image(path, photo())
        data = path.read_bytes()
        path.write_bytes(data[: data.rfind(b"IEND") - 4])
    err = raises_user_error(lambda: read_image(path), str(path))
    assert any(f in str(err) for f in ((fragment,) if isinstance(fragment, str) else fragment)), str(err)


@pytest.mark.parametrize("case", ["padding", "progressive", "thumbnail", "png"])
def test_complete_images_still_read(tmp_path, case):
    """No false alarm: complete JPEGs (with bytes after the end marker, progressive, with an EXIF-style
    thumbnail) and PNGs read as before."""
    path = tmp_path / ("a.png" if case == "png" else "a.jpg")
    if case == "progressive":
        ok, data = cv2.imencode(".jpg", photo(), [cv2.IMWRITE_JPEG_PROGRESSIVE, 1])
        path.write_bytes(data.tobytes())
    elif case == "thumbnail":
        _jpeg_with_thumbnail(path)
    else:
        write_image(path, photo())
        if case == "padding":
            path.write_bytes(path.read_bytes() + b"\0" * 16 + b"trailer")
    assert read_image(path).shape[2] == 3


def test_truncated_image_in_a_loader_names_the_file(scene, tmp_path):
    """The DTU test loader reading a truncated reference JPEG raises an MVSFormatError naming it
    (instead of feeding a half-grey image to the network)."""
    shutil.copytree(scene / "dtu_test", tmp_path / "dtu_test")
    image = tmp_path / "dtu_test" / "scan1" / "images" / "00000000.jpg"
    truncate(image)
    dataset = build_dataset("dtu_test", root=tmp_path / "dtu_test", scans=["scan1"], num_views=3)
    raises_user_error(lambda: dataset[0], str(image), "truncated JPEG")


@pytest.mark.parametrize("name", ["IMG_0001.HEIC", "photo.heif", "DSC_0002.NEF", "frame.dng"])
def test_reconstruct_refuses_heic_and_raw(tmp_path, name):
    """HEIC/HEIF and camera RAW files among the photos are refused by name (the README promises it),
    not silently ignored."""
    for i in range(2):
        write_image(tmp_path / f"{i}.jpg", photo(i))
    (tmp_path / name).write_bytes(b"\0" * 64)
    raises_user_error(
        lambda: list_images(tmp_path), name, "convert them to JPEG first", kind=ReconstructError
    )


def test_reconstruct_lists_truncated_photos(tmp_path):
    """A truncated JPEG among the photos is listed as one that cannot be decoded."""
    for i in range(3):
        write_image(tmp_path / f"{i}.jpg", photo(i))
    truncate(tmp_path / "1.jpg")
    raises_user_error(
        lambda: list_images(tmp_path), "1 of 3 image(s)", "1.jpg", "truncated", kind=ReconstructError
    )


# ----------------------------------------------------------------------------------------------------
# Camera files


def _cam():
    """A valid camera: rotation about z by 30 degrees, 600 mm away, f = 300."""
    a = np.deg2rad(30)
    E = np.eye(4)
    E[:3, :3] = [[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]]
    E[:3, 3] = [1.0, 2.0, 600.0]
    K = np.array([[300.0, 0, 63.5], [0, 300.0, 63.5], [0, 0, 1]])
    return E, K


def _edit_rotation_scale(E, K):
    E[:3, :3] *= 2


def _edit_reflection(E, K):
    E[:3, 2] *= -1


CAM_CASES = {
    "fx_zero": (lambda E, K: K.__setitem__((0, 0), 0.0), {}, "focal lengths must be positive"),
    "fy_negative": (lambda E, K: K.__setitem__((1, 1), -300.0), {}, "fy=-300"),
    "k_last_row": (lambda E, K: K.__setitem__((2, 2), 2.0), {}, "not a pinhole matrix"),
    "k_lower_left": (lambda E, K: K.__setitem__((1, 0), 5.0), {}, "not a pinhole matrix"),
    "rotation_scaled_by_2": (_edit_rotation_scale, {}, "rotation is not a rotation"),
    "rotation_reflection": (_edit_reflection, {}, "det R = -1"),
    "e_last_row": (lambda E, K: E.__setitem__((3, 2), 1.0), {}, "extrinsic last row must be 0 0 0 1"),
    "depth_min_zero": (None, {"depth_min": 0.0, "depth_interval": 2.5}, "depth_min must be positive"),
    "depth_min_negative": (None, {"depth_min": -5.0, "depth_interval": 2.5}, "depth_min must be positive"),
    "interval_zero": (None, {"depth_min": 425.0, "depth_interval": 0.0}, "depth_interval must be positive"),
    "depth_max_below_min": (
        None,
        {"depth_min": 425.0, "depth_interval": 2.5, "num_depth": 192, "depth_max": 400.0},
        "is not greater than depth_min",
    ),
}


@pytest.mark.parametrize("case", sorted(CAM_CASES))
def test_cam_file_that_is_no_camera(tmp_path, case):
    """A cam file that parses but is no camera (bad focal length, K or E last row, a rotation that is
    not orthonormal with det +1, a depth range that is not positive) is an MVSFormatError naming the
    file and the fault."""
    edit, depth, fragment = CAM_CASES[case]
    E, K = _cam()
    if edit is not None:
        edit(E, K)
    path = tmp_path / "00000007_cam.txt"
    write_cam_file(path, E, K, **(depth or {"depth_min": 425.0, "depth_interval": 2.5}))
    raises_user_error(lambda: read_cam_file(path), str(path), fragment)


@pytest.mark.parametrize(
    "line, fragment",
    [("-0.5 1.0", "depth_min must be positive"), ("2.0 1.0", "is not greater than depth_min")],
)
def test_min_max_depth_line(tmp_path, line, fragment):
    """The Tanks and Temples "d_min d_max" line needs 0 < d_min < d_max."""
    E, K = _cam()
    path = tmp_path / "cam.txt"
    write_cam_file(path, E, K)
    path.write_text(path.read_text() + line + "\n")
    raises_user_error(lambda: read_cam_file(path, depth_line="min_max"), str(path), fragment)


def test_inf_in_cam_file(tmp_path):
    """An infinite matrix entry is a non-finite value naming the file and line."""
    E, K = _cam()
    path = tmp_path / "cam.txt"
    write_cam_file(path, E, K)
    path.write_text(path.read_text().replace("600.0", "inf", 1))
    raises_user_error(lambda: read_cam_file(path), f"{path} line 4", "non-finite value 'inf'")


def test_valid_cameras_still_read(scene):
    """No false alarm: the renderer's cameras (generic, DTU test) all pass the checks."""
    for path in sorted(scene.rglob("*_cam.txt")):
        assert read_cam_file(path).intrinsic[0, 0] > 0


def test_bad_cam_in_a_loader_names_the_file(generic):
    """The generic loader reading a cam whose rotation is scaled by 2 names that cam file."""
    path = generic / "cams" / "00000002_cam.txt"
    cam = read_cam_file(path)
    E = cam.extrinsic.copy()
    E[:3, :3] *= 2
    write_cam_file(path, E, cam.intrinsic, cam.depth_min, cam.depth_interval, cam.num_depth, cam.depth_max)
    dataset = build_dataset("generic", root=generic, num_views=3)
    index = next(i for i, meta in enumerate(dataset.metas) if meta[1] == 2)
    raises_user_error(lambda: dataset[index], str(path), "rotation is not a rotation")


def test_colmap_never_writes_a_singular_k(tmp_path):
    """write_scene (the scene writer of colmap_to_mvs) refuses a camera with focal length 0 before
    writing anything, naming the view and its image."""
    K = np.array([[100.0, 0, 31.5], [0, 100.0, 23.5], [0, 0, 1]])
    Ks = np.stack([K, K * np.array([[0.0], [1], [1]])])  # view 1: fx = 0
    E = np.stack([np.eye(4), np.eye(4)])
    E[1, 0, 3] = -10.0
    points = np.array([[0.0, 0, 100], [5, 0, 100], [0, 5, 110]])
    scene = SparseScene(
        names=["a.jpg", "b.jpg"],
        intrinsics=Ks,
        extrinsics=E,
        sizes=np.array([[64, 48], [64, 48]]),
        points=points,
        obs_point=np.array([0, 1, 2, 0, 1, 2]),
        obs_view=np.array([0, 0, 0, 1, 1, 1]),
    )
    out = tmp_path / "scene"
    raises_user_error(
        lambda: write_scene(scene, out, ConvertConfig(), None),
        "view 1",
        "b.jpg",
        "singular",
        kind=ColmapError,
    )
    assert not (out / "cams").exists()


# ----------------------------------------------------------------------------------------------------
# Depth and confidence maps (fusion and evaluation inputs)


def fusion_inputs(scene: Path, out: Path, scan: str = "scan1") -> Path:
    """test.py's output layout from the renderer's GT: depth, confidence 1, cams, JPEG images, pair."""
    root = out / scan
    for name in ("depth_est", "confidence", "cams", "images"):
        (root / name).mkdir(parents=True)
    gen = scene / "generic"
    for v in range(V):
        depth = read_pfm(gen / "depths" / f"{v:08d}.pfm")
        write_pfm(root / "depth_est" / f"{v:08d}.pfm", depth)
        write_pfm(root / "confidence" / f"{v:08d}.pfm", np.ones_like(depth))
        shutil.copy(gen / "cams" / f"{v:08d}_cam.txt", root / "cams")
        write_image(root / "images" / f"{v:08d}.jpg", read_image(gen / "images" / f"{v:08d}.png"))
    shutil.copy(gen / "pair.txt", root / "pair.txt")
    return root


def _poke(path: Path, value: float) -> None:
    values = read_pfm(path)
    values[5, 7] = value
    write_pfm(path, values)


@pytest.mark.parametrize(
    "kind, value, fragment",
    [
        ("depth_est", np.inf, "infinite depth value"),
        ("depth_est", -3.0, "negative depth value"),
        ("confidence", np.nan, "NaN confidence value"),
        ("confidence", -np.inf, "infinite confidence value"),
    ],
)
def test_fusion_refuses_bad_depth_or_confidence(scene, tmp_path, kind, value, fragment):
    """Fusion refuses an infinite or negative depth and a NaN or infinite confidence, naming the file
    and the first bad pixel."""
    root = fusion_inputs(scene, tmp_path)
    path = root / kind / "00000001.pfm"
    _poke(path, value)
    cfg = load_fusion_config(None, [], str(tmp_path))
    raises_user_error(lambda: run_fusion(cfg), str(path), fragment, "row 5, column 7")


def test_fusion_still_reads_nan_depth_as_zero(scene, tmp_path):
    """The documented rule is kept: a NaN depth is read as 0 (no depth), and fusion runs; the generic
    read_pfm still reads such a file."""
    root = fusion_inputs(scene, tmp_path)
    path = root / "depth_est" / "00000001.pfm"
    _poke(path, np.nan)
    assert np.isnan(read_pfm(path)[5, 7])
    (result,) = run_fusion(load_fusion_config(None, [], str(tmp_path)))
    assert result.num_points > 0


@pytest.mark.parametrize(
    "which, value, fragment",
    [("gt", np.nan, "NaN depth value"), ("gt", -1.0, "negative depth"), ("pred", np.inf, "infinite depth")],
)
def test_depth_evaluation_refuses_corrupt_maps(tmp_path, which, value, fragment):
    """eval.depth refuses a GT map with NaN or negative values and a prediction with inf, naming it."""
    pred_dir, gt_dir = tmp_path / "pred", tmp_path / "gt"
    pred_dir.mkdir()
    gt_dir.mkdir()
    gt = np.full((8, 10), 500.0, np.float32)
    write_pfm(gt_dir / "00000000.pfm", gt)
    write_pfm(pred_dir / "00000000.pfm", gt + 1)
    path = (gt_dir if which == "gt" else pred_dir) / "00000000.pfm"
    _poke(path, value)
    raises_user_error(lambda: eval_depth.evaluate_folder(pred_dir, gt_dir), str(path), fragment)


def test_depth_evaluation_of_another_size_names_both_files_and_the_option(tmp_path):
    """python -m monomvsnet.eval.depth on a 10x8 prediction against a 20x16 GT: exit 2 with one line naming
    both files, both sizes and --resize (before, a ValueError traceback); with --resize it is evaluated."""
    pred_dir, gt_dir = tmp_path / "pred", tmp_path / "gt"
    pred_dir.mkdir()
    gt_dir.mkdir()
    write_pfm(gt_dir / "00000000.pfm", np.full((16, 20), 500.0, np.float32))
    write_pfm(pred_dir / "00000000.pfm", np.full((8, 10), 500.0, np.float32))
    cmd = [sys.executable, "-m", "monomvsnet.eval.depth", "--pred", str(pred_dir), "--gt", str(gt_dir)]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    errors = [line for line in proc.stderr.splitlines() if "error: " in line]
    assert proc.returncode == 2 and len(errors) == 1 and "Traceback" not in proc.stderr, proc.stderr
    for fragment in (pred_dir / "00000000.pfm", gt_dir / "00000000.pfm", "10x8", "20x16", "--resize"):
        assert str(fragment) in errors[0], (fragment, errors[0])
    assert subprocess.run([*cmd, "--resize"], capture_output=True, timeout=300).returncode == 0


# ----------------------------------------------------------------------------------------------------
# Pair files, view counts and image sizes


def _drop_sources(pair: Path, view: int, keep: int) -> None:
    pairs = [(r, s[:keep] if r == view else s) for r, s in read_pair_file(pair)]
    write_pair_file(pair, pairs)


def test_reference_without_sources_is_an_error(generic):
    """A reference with no sources in pair.txt is an error naming the file and the view (no padding)."""
    _drop_sources(generic / "pair.txt", 2, 0)
    raises_user_error(
        lambda: build_dataset("generic", root=generic, num_views=3, pad_sources=False),
        str(generic / "pair.txt"),
        "view 2 has no source views",
    )


def test_reference_without_sources_warns_with_padding(generic, caplog):
    """With pad_sources, a reference without sources is left out with a warning naming the view."""
    _drop_sources(generic / "pair.txt", 2, 0)
    with caplog.at_level(logging.WARNING, logger="monomvsnet.data.views"):
        dataset = build_dataset("generic", root=generic, num_views=3, pad_sources=True)
    assert [meta[1] for meta in dataset.metas] == [0, 1, 3]
    assert "view 2 (0)" in caplog.text and "left out" in caplog.text


@pytest.mark.parametrize("name", ["generic", "dtu_test"])
def test_too_many_views_warns_when_padding(scene, generic, caplog, name):
    """num_views=50 with 3 sources: padding (generic pad_sources, the DTU-test rule) repeats the first
    source with a warning naming the views, their source counts and num_views (not 46 silent repeats)."""
    with caplog.at_level(logging.WARNING, logger="monomvsnet.data.views"):
        if name == "generic":
            dataset = build_dataset("generic", root=generic, num_views=50, pad_sources=True)
        else:
            dataset = build_dataset("dtu_test", root=scene / "dtu_test", scans=["scan1"], num_views=50)
    assert len(dataset.metas[0][2]) == 49
    assert "num_views=50" in caplog.text and "view 0 (3)" in caplog.text and "repeated" in caplog.text


@pytest.mark.parametrize("name", ["generic", "dtu_train"])
def test_too_many_views_is_an_error_without_padding(scene, generic, name):
    """Without padding (generic pad_sources=False; DTU training never pads), num_views greater than
    1 + the sources is an error naming the pair file, the view and the counts."""
    if name == "generic":
        build = lambda: build_dataset("generic", root=generic, num_views=6, pad_sources=False)  # noqa: E731
    else:
        root = scene / "dtu_training"
        build = lambda: build_dataset("dtu_train", root=root, scans=["scan1"], num_views=6)  # noqa: E731
    raises_user_error(build, "pair.txt", "view 0 has 3 source views", "num_views=6 needs 5")


@pytest.mark.parametrize("num_views", [1, 0])
def test_num_views_below_two_is_a_config_error(generic, num_views):
    """num_views < 2 is a ConfigError naming the field."""
    raises_user_error(
        lambda: build_dataset("generic", root=generic, num_views=num_views), "num_views", kind=ConfigError
    )


@pytest.mark.parametrize("name", ["generic", "dtu_test"])
def test_image_too_small_for_the_network(scene, tmp_path, name):
    """A 40x30 image is too small for the network (64 pixels per side after the loader's resize): an
    MVSFormatError naming the file and its size."""
    if name == "generic":
        shutil.copytree(scene / "generic", tmp_path / "s")
        image = tmp_path / "s" / "images" / "00000000.png"
        dataset = lambda: build_dataset("generic", root=tmp_path / "s", num_views=3)  # noqa: E731
    else:
        shutil.copytree(scene / "dtu_test", tmp_path / "s")
        image = tmp_path / "s" / "scan1" / "images" / "00000000.jpg"
        dataset = lambda: build_dataset("dtu_test", root=tmp_path / "s", scans=["scan1"], num_views=3)  # noqa: E731
    write_image(image, cv2.resize(read_image(image), (40, 30)))
    raises_user_error(lambda: dataset()[0], str(image), "40x30", "at least 64 pixels")


# ----------------------------------------------------------------------------------------------------
# Point clouds and the Tanks and Temples side files


def _cloud(path: Path, n: int = 50) -> np.ndarray:
    xyz = np.random.default_rng(0).normal(size=(n, 3)).astype(np.float32)
    write_ply(path, xyz, np.zeros((n, 3), np.uint8))
    return xyz


@pytest.mark.parametrize(
    "case, fragment",
    [
        ("truncated", "truncated PLY: the header declares 50 vertices"),
        ("count_too_small", "vertex count does not match the data"),
        ("nan", "non-finite coordinates"),
        ("ascii_truncated", "early end-of-file"),
    ],
)
def test_bad_ply_is_a_format_error(tmp_path, case, fragment):
    """A PLY whose data does not match its header's vertex count (truncated, or more data than
    declared) or that has non-finite coordinates is an MVSFormatError naming the file."""
    path = tmp_path / "cloud.ply"
    xyz = _cloud(path)
    if case == "truncated":
        truncate(path, 0.8)
    elif case == "count_too_small":
        path.write_bytes(path.read_bytes().replace(b"element vertex 50", b"element vertex 40"))
    elif case == "nan":
        xyz[7, 2] = np.nan
        write_ply(path, xyz)
    else:
        lines = ["ply", "format ascii 1.0", "element vertex 5", *(f"property float {c}" for c in "xyz")]
        lines += ["end_header", "0 0 0", "1 1 1"]
        path.write_text("\n".join(lines) + "\n")
    raises_user_error(lambda: read_ply_points(path), str(path), fragment)


def test_dtu_evaluation_refuses_a_truncated_cloud(tmp_path):
    """eval.dtu on a truncated submission raises an MVSFormatError naming it (not a score of a part)."""
    gt = make_gt(tmp_path)
    ply = tmp_path / "mvsnet001_l3.ply"
    _cloud(ply, 200)
    truncate(ply, 0.5)
    raises_user_error(lambda: eval_dtu.evaluate_scan(ply, gt, 1), str(ply), "truncated PLY")


def test_tanks_package_refuses_a_truncated_ply(tmp_path):
    """`eval.tanks package` lists a truncated PLY as unreadable in its one error and writes nothing,
    instead of packaging and md5-ing it."""
    fused = tmp_path / "fused"
    fused.mkdir()
    for scene_name in split_scenes("intermediate"):
        _cloud(fused / f"{scene_name}.ply", 20)
        write_trajectory(fused / f"{scene_name}.log", [np.eye(4)] * 2)
    truncate(fused / "Horse.ply", 0.7)
    err = raises_user_error(
        lambda: package_submission(fused, "intermediate", tmp_path / "sub"),
        "Horse.ply",
        "truncated PLY",
        "(unreadable)",
        kind=SubmissionError,
    )
    assert "Family" not in str(err)
    assert not (tmp_path / "sub").exists()
    assert ply_vertex_count(fused / "Family.ply") == 20


def _crop(path: Path) -> dict:
    write_crop_volume(path, [[-1, -1, 0], [1, -1, 0], [1, 1, 0], [-1, 1, 0]], -1.0, 1.0)
    return json.loads(path.read_text())


CROP_CASES = {
    "missing_axis_min": (lambda d: d.pop("axis_min"), "lacks key(s) ['axis_min']"),
    "missing_polygon": (lambda d: d.pop("bounding_polygon"), "bounding_polygon"),
    "polygon_2d_points": (
        lambda d: d.__setitem__("bounding_polygon", [[0, 0], [1, 0], [1, 1]]),
        "at least 3 points of 3 finite numbers",
    ),
    "polygon_nan": (
        lambda d: d["bounding_polygon"][1].__setitem__(0, float("nan")),
        "at least 3 points of 3 finite numbers",
    ),
    "axis_range_empty": (lambda d: d.__setitem__("axis_max", -2.0), "is not below axis_max"),
    "axis_inf": (lambda d: d.__setitem__("axis_min", float("-inf")), "axis_min must be a finite number"),
    "bad_axis": (lambda d: d.__setitem__("orthogonal_axis", "W"), "orthogonal_axis must be X, Y or Z"),
    "wrong_class": (lambda d: d.__setitem__("class_name", "Box"), "expected a SelectionPolygonVolume"),
}


@pytest.mark.parametrize("case", sorted(CROP_CASES) + ["not_json"])
def test_bad_crop_volume_names_the_file_and_key(tmp_path, case):
    """A crop JSON with a missing key, a wrong shape or non-finite numbers is an MVSFormatError naming
    the file and the key (open3d reads it as an empty volume: F = 0 %)."""
    path = tmp_path / "Barn.json"
    data = _crop(path)
    if case == "not_json":
        path.write_text("{ not json")
        fragment = "not a JSON file"
    else:
        edit, fragment = CROP_CASES[case]
        edit(data)
        path.write_text(json.dumps(data))
    raises_user_error(lambda: read_crop_volume(path), str(path), fragment)


@pytest.mark.parametrize(
    "text, fragment",
    [
        ("1 0 0\n0 1 0\n0 0 1\n", "expected a 4x4 matrix (16 numbers), found 9"),
        ("1 0 0 0\n0 1 0 0\n0 0 nan 0\n0 0 0 1\n", "non-finite value"),
        ("1 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 1 1\n", "last row must be 0 0 0 1"),
        ("1 0 0 0\n0 1 0 0\n0 0 x 0\n0 0 0 1\n", "not a table of numbers"),
    ],
)
def test_bad_transform_file(tmp_path, text, fragment):
    """A _trans.txt that is not a finite 4x4 similarity (shape, NaN, last row) names the file."""
    path = tmp_path / "Barn_trans.txt"
    path.write_text(text)
    raises_user_error(lambda: read_transform(path), str(path), fragment)


def test_tanks_evaluation_with_a_broken_crop_is_an_error(tmp_path):
    """evaluate_scene with a crop JSON that lacks a key raises (naming the file and key) instead of
    returning F = 0."""
    gt_dir = tmp_path / "Barn"
    gt_dir.mkdir()
    _cloud(gt_dir / "Barn.ply", 100)
    _cloud(tmp_path / "rec.ply", 100)
    np.savetxt(gt_dir / "Barn_trans.txt", np.eye(4))
    data = _crop(gt_dir / "Barn.json")
    del data["orthogonal_axis"]
    (gt_dir / "Barn.json").write_text(json.dumps(data))
    raises_user_error(
        lambda: evaluate_scene(tmp_path / "rec.ply", gt_dir, "Barn"), "Barn.json", "orthogonal_axis"
    )


def test_tanks_log_that_does_not_match_the_reference(tmp_path):
    """A reconstruction .log with another number of cameras than the reference COLMAP log is an
    MVSFormatError naming the log; a .log with a NaN pose names its lines."""
    gt_dir = tmp_path / "Barn"
    gt_dir.mkdir()
    _cloud(gt_dir / "Barn.ply", 100)
    _cloud(tmp_path / "rec.ply", 100)
    np.savetxt(gt_dir / "Barn_trans.txt", np.eye(4))
    _crop(gt_dir / "Barn.json")
    write_trajectory(gt_dir / "Barn_COLMAP_SfM.log", [np.eye(4)] * 3)
    log = tmp_path / "rec.log"
    write_trajectory(log, [np.eye(4)] * 2)
    evaluate = lambda: evaluate_scene(tmp_path / "rec.ply", gt_dir, "Barn", log=log)  # noqa: E731
    raises_user_error(evaluate, str(log), "the log has 2 cameras, the reference COLMAP log 3")
    pose = np.eye(4)
    pose[0, 3] = np.nan
    write_trajectory(log, [np.eye(4)] * 2 + [pose])
    raises_user_error(evaluate, f"{log} lines 11-15", "non-finite value in the pose")


# ----------------------------------------------------------------------------------------------------
# Metrics never hide failure


def _depth_folders(tmp_path: Path, preds: list[np.ndarray], gt: np.ndarray) -> tuple[Path, Path]:
    pred_dir, gt_dir = tmp_path / "pred", tmp_path / "gt"
    pred_dir.mkdir()
    gt_dir.mkdir()
    for vid, pred in enumerate(preds):
        write_pfm(pred_dir / f"{vid:08d}.pfm", pred.astype(np.float32))
        write_pfm(gt_dir / f"{vid:08d}.pfm", gt.astype(np.float32))
    return pred_dir, gt_dir


@pytest.mark.parametrize("hole", [np.nan, 0.0])
def test_all_invalid_prediction_is_missing_not_perfect(tmp_path, hole):
    """An all-NaN (or all-zero) prediction is a missing image (NaN metrics), counted in the mean's
    num_missing, never 0 % of pixels above 2/4/8 mm."""
    gt = np.full((6, 8), 500.0)
    pred_dir, gt_dir = _depth_folders(tmp_path, [gt + 1.0, np.full_like(gt, hole)], gt)
    result = eval_depth.evaluate_folder(pred_dir, gt_dir)
    bad = result["images"][1]
    assert bad["missing"] and all(math.isnan(bad[k]) for k in ("mae", "e2", "e4", "e8"))
    mean = result["mean"]
    assert mean["num_missing"] == 1 and mean["num_images"] == 1 and mean["mae"] == pytest.approx(1.0)


def test_holes_count_as_errors_above_every_threshold(tmp_path):
    """Half the GT pixels without a prediction (NaN or 0): e2 = e4 = e8 = 50 %, invalid = 50 %, MAE over
    the predicted half."""
    gt = np.full((2, 4), 500.0)
    pred = gt + 1.0
    pred[0, :2] = np.nan
    pred[1, :2] = 0.0
    m = eval_depth.depth_metrics(pred, gt)
    assert (m["e2"], m["e4"], m["e8"], m["invalid"]) == (50.0, 50.0, 50.0, 50.0)
    assert m["mae"] == pytest.approx(1.0) and (m["num_pixels"], m["num_valid"]) == (8, 4)


def test_depth_json_is_strict_json_with_null(tmp_path):
    """eval.depth --json writes strict JSON: a missing image's metrics are null, not a bare NaN."""
    gt = np.full((6, 8), 500.0)
    pred_dir, gt_dir = _depth_folders(tmp_path, [np.full_like(gt, np.nan)], gt)
    out = tmp_path / "m.json"
    assert eval_depth.main(["--pred", str(pred_dir), "--gt", str(gt_dir), "--json", str(out)]) == 0
    data = json.loads(out.read_text(), parse_constant=lambda c: pytest.fail(f"bare {c} in the JSON"))
    assert data["images"]["0"]["mae"] is None and data["mean"]["num_missing"] == 1


def test_dtu_json_of_an_empty_cloud_is_null(tmp_path):
    """eval.dtu on an empty cloud: acc/comp NaN in the result, null in dtu_eval.json (strict JSON)."""
    gt = make_gt(tmp_path)
    pred = tmp_path / "pred"
    pred.mkdir()
    write_ply(pred / "mvsnet001_l3.ply", np.zeros((0, 3)))
    assert eval_dtu.main(["--pred", str(pred), "--gt", str(gt)]) == 0
    text = (pred / "dtu_eval.json").read_text()
    data = json.loads(text, parse_constant=lambda c: pytest.fail(f"bare {c} in the JSON"))
    assert data["scans"][0]["acc"] is None and data["mean"]["overall"] is None


def test_trainer_metric_counts_nan_prediction_as_error():
    """The trainer's metric (the same definition): a NaN prediction is an error at every threshold,
    not 0 %; for valid predictions the numbers are those of the plain per-image formula."""
    gt = torch.full((2, 1, 4), 100.0)
    depth = gt + torch.tensor([[[1.0, 3.0, 5.0, 9.0]], [[1.0, 1.0, 1.0, 1.0]]])
    depth[1, 0, :2] = float("nan")
    m = depth_error_metrics(depth, gt, torch.ones_like(gt, dtype=torch.bool))
    assert [m[f"thres{t}mm_error"].item() for t in (2, 4, 8)] == [0.625, 0.5, 0.375]
    assert m["abs_depth_error"].item() == pytest.approx((4.5 + 1.0) / 2)


def test_demo_reports_an_empty_cloud(tmp_path):
    """The demo scores an empty cloud as "empty cloud" with null numbers, not as the 20 mm cut-off."""
    result = score_cloud("monomvsnet", None, tmp_path, 0)
    assert result["acc"] is None and result["comp"] is None and result["note"] == "empty cloud"
    good = {"acc": 1.0, "comp": 2.0, "overall": 1.5, "points": 10}
    metrics = {
        "weights": "w",
        "scene": {"size": [320, 256], "views": 16, "seed": 0},
        "point_cloud_mm": {
            "monomvsnet": {**result, "depth_mae_mm": 3.0, "depth_err>4mm": 0.1, "depth_views_missing": 0},
            "baseline_median_plane": good,
        },
        "seconds": {},
        "outputs": {"ply": "None", "depth": "d"},
    }
    text = summary(metrics)
    assert "empty cloud" in text and "20.00" not in text


# ----------------------------------------------------------------------------------------------------
# DataLoader workers


def _corrupt(folder: Path, what: str) -> Path:
    """Corrupt view 0 of a generic scene: a file that __getitem__ refuses."""
    if what in ("cam_rotation", "cam_no_depth_line"):
        path = folder / "cams" / "00000000_cam.txt"
        cam = read_cam_file(path)
        E = cam.extrinsic.copy()
        if what == "cam_rotation":
            E[:3, :3] *= 2
            write_cam_file(path, E, cam.intrinsic, cam.depth_min, cam.depth_interval)
        else:
            write_cam_file(path, E, cam.intrinsic)
    elif what == "image_too_small":
        path = folder / "images" / "00000000.png"
        write_image(path, cv2.resize(read_image(path), (40, 30)))
    elif what == "image_truncated":
        path = folder / "images" / "00000000.png"
        write_image(path.with_suffix(".jpg"), read_image(path))
        path.unlink()
        path = path.with_suffix(".jpg")
        truncate(path)
    else:
        path = folder / "depths" / "00000000.pfm"
        truncate(path, 0.9)
    return path


@pytest.fixture
def quick_worker_shutdown(monkeypatch):
    """PyTorch joins each worker of a loader that stopped on an error with a timeout of
    MP_STATUS_CHECK_INTERVAL (5 s) when the iterator is collected: 10 s per case with 2 workers, paid
    by whichever test runs when the garbage collector gets to it. Shorten it, and collect here."""
    import gc

    import torch.utils.data._utils as loader_utils

    monkeypatch.setattr(loader_utils, "MP_STATUS_CHECK_INTERVAL", 0.2)
    yield
    gc.collect()


@pytest.mark.parametrize(
    "what", ["cam_rotation", "cam_no_depth_line", "image_too_small", "image_truncated", "pfm_truncated"]
)
def test_worker_errors_are_user_errors_with_the_same_message(generic, what, quick_worker_shutdown):
    """A corrupt cam, image or GT PFM read in a DataLoader worker (num_workers=2) reaches the main
    process as a UserError whose one_line() is the message of the num_workers=0 case (and names the
    file)."""
    path = _corrupt(generic, what)
    dataset = build_dataset("generic", root=generic, num_views=3)
    messages = []
    for workers in (0, 2):
        loader = DataLoader(dataset, batch_size=1, num_workers=workers)
        with pytest.raises(Exception) as info:
            for _ in loader:
                pass
        assert isinstance(info.value, UserError), type(info.value)
        messages.append(one_line(info.value))
        del info  # its traceback holds the loader's iterator and so its workers
    assert messages[0] == messages[1] and str(path) in messages[0]


def test_one_line_error_through_a_subprocess(generic):
    """Through a separate process (num_workers=2, as test.py runs): the error type survives pickling and
    one_line() gives a single line naming the file."""
    path = _corrupt(generic, "image_too_small")
    code = (
        "import sys\n"
        "from torch.utils.data import DataLoader\n"
        "from monomvsnet.data.registry import build_dataset\n"
        "from monomvsnet.utils.errors import UserError, one_line\n"
        f"ds = build_dataset('generic', root={str(generic)!r}, num_views=3)\n"
        "try:\n"
        "    list(DataLoader(ds, batch_size=1, num_workers=2))\n"
        "except UserError as exc:\n"
        "    sys.stderr.write('error: ' + one_line(exc) + '\\n')\n"
        "    sys.exit(2)\n"
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    lines = [line for line in proc.stderr.splitlines() if line.startswith("error:")]
    assert proc.returncode == 2 and len(lines) == 1 and str(path) in lines[0], proc.stderr


# ------------------------------------------------------------------------------------------- ONNX models


def _images_graph(path: Path, views: int, size: int) -> None:
    """A one-node ONNX graph whose input ``images`` has the export's shape [1, views, 3, size, size]."""
    pytest.importorskip("onnx", reason='needs the onnx extra: pip install -e ".[onnx]"')
    from onnx import TensorProto, helper

    images = helper.make_tensor_value_info("images", TensorProto.FLOAT, [1, views, 3, size, size])
    out = helper.make_tensor_value_info("out", TensorProto.FLOAT, [1, views, 3, size, size])
    graph = helper.make_graph([helper.make_node("Identity", ["images"], ["out"])], "g", [images], [out])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 18)])
    model.ir_version = 10
    path.write_bytes(model.SerializeToString())


@pytest.mark.parametrize(
    "case, fragment",
    [
        ("truncated", "not a readable ONNX model"),
        ("not onnx", "not a readable ONNX model"),
        ("sidecar of another export", "come from different exports"),
        ("sidecar without model_config", "lacks model_config"),
        ("sidecar with views=0", "views=0"),
        ("sidecar of another format", "not a monomvsnet"),
    ],
)
def test_onnx_model_that_does_not_fit_its_sidecar(scene, tmp_path, case, fragment):
    """test.py runtime=onnxruntime with an ONNX file that is truncated, not ONNX, or disagrees with its
    sidecar (views, a missing field, a value out of range, another format): exit 2 with one line naming the
    file, before any output is written."""
    pytest.importorskip("onnxruntime", reason='needs the onnx extra: pip install -e ".[onnx]"')
    from monomvsnet.config.model import ModelConfig
    from monomvsnet.export.exporter import SIDECAR_FORMAT

    model = tmp_path / "model.onnx"
    _images_graph(model, views=3, size=64)
    meta = {"format": SIDECAR_FORMAT, "views": 3, "height": 64, "width": 64}
    meta["model_config"] = ModelConfig().to_dict()
    if case == "truncated":
        truncate(model)
    elif case == "not onnx":
        model.write_text("this is a text file named model.onnx\n")
    elif case == "sidecar of another export":
        meta["views"] = 5
    elif case == "sidecar without model_config":
        del meta["model_config"]
    elif case == "sidecar with views=0":
        meta["views"] = 0
    else:
        meta["format"] = "something else"
    model.with_suffix(".json").write_text(json.dumps(meta))
    out = tmp_path / "out"
    cmd = [
        sys.executable,
        "test.py",
        "--config",
        "configs/generic_test.yaml",
        f"dataset.root={scene / 'generic'}",
    ]
    cmd += [f"output_dir={out}", "runtime=onnxruntime", f"onnx_model={model}", "dataset.num_views=3"]
    proc = subprocess.run(
        cmd, cwd=Path(__file__).resolve().parents[1], capture_output=True, text=True, timeout=300
    )
    errors = [line for line in proc.stderr.splitlines() if "error: " in line]
    assert proc.returncode == 2 and len(errors) == 1 and "Traceback" not in proc.stderr, proc.stderr[-3000:]
    assert fragment in errors[0] and "model." in errors[0], errors[0]
    assert not out.exists()
