"""The inference-to-fusion file layout (monomvsnet.data.outputs): paths; one view written, read back."""

import numpy as np
import pytest

from monomvsnet.data.cams import CAM_NUM_DEPTH
from monomvsnet.data.io import MVSFormatError, write_pfm
from monomvsnet.data.outputs import (
    ScanOutputs,
    copy_cams_and_images,
    is_scan_dir,
    read_depth,
    read_view,
    write_maps,
    write_view,
)
from monomvsnet.data.pairs import write_pair_file

H, W = 12, 16


def _view(seed: int = 0):
    """A view with float32 values that no text or PFM rounding keeps by accident (random mantissas)."""
    rng = np.random.default_rng(seed)
    depth = rng.uniform(400.0, 900.0, (H, W)).astype(np.float32)
    depth[0, :3] = 0.0  # no depth
    confidence = rng.uniform(0.0, 1.0, (H, W)).astype(np.float32)
    image = np.empty((H, W, 3), np.uint8)
    image[:] = (200, 30, 90)  # one flat colour: JPEG keeps it within a few grey levels
    K = np.array([[rng.uniform(50, 60), 0, 7.3], [0, rng.uniform(50, 60), 5.9], [0, 0, 1]], np.float32)
    angle = rng.uniform(-0.5, 0.5)
    c, s = np.cos(angle), np.sin(angle)
    E = np.array([[c, 0, s, 12.5], [0, 1, 0, -3.25], [-s, 0, c, 601.0], [0, 0, 0, 1]], np.float32)
    depth_range = (float(np.float32(425.1)), float(np.float32(933.7)))
    return depth, confidence, image, K, E, depth_range


def test_paths_follow_the_documented_layout(tmp_path):
    """Every per-view file has the documented folder and name; a scan folder is one with depth_est/."""
    scan = ScanOutputs(tmp_path / "scan1")
    assert scan.depth(7) == tmp_path / "scan1/depth_est/00000007.pfm"
    assert scan.depth_png(7) == tmp_path / "scan1/depth_est/00000007.png"
    assert scan.confidence(7) == tmp_path / "scan1/confidence/00000007.pfm"
    assert scan.confidence_png(7) == tmp_path / "scan1/confidence/00000007.png"
    assert scan.cam(7) == tmp_path / "scan1/cams/00000007_cam.txt"
    assert scan.image(7) == tmp_path / "scan1/images/00000007.jpg"
    assert scan.pair == tmp_path / "scan1/pair.txt"
    assert not is_scan_dir(scan.root) and scan.view_ids() == []
    scan.make_dirs()
    assert is_scan_dir(scan.root)


def test_view_round_trip(tmp_path):
    """write_view then read_view: depth and confidence bit-exact float32 [H, W], cams exact (the float32
    values the network saw, widened to float64) with the depth line d_min interval CAM_NUM_DEPTH d_max,
    the image uint8 [H, W, 3] within JPEG loss, and the PNG previews written."""
    scan = ScanOutputs(tmp_path / "scan1")
    scan.make_dirs()
    depth, confidence, image, K, E, depth_range = _view()
    write_view(scan, 3, depth, confidence, image, K, E, depth_range)
    back = read_view(scan, 3)

    assert back.depth.dtype == np.float32 and back.depth.shape == (H, W)
    np.testing.assert_array_equal(back.depth, depth)
    assert back.confidence.dtype == np.float32 and back.confidence.shape == (H, W)
    np.testing.assert_array_equal(back.confidence, confidence)
    assert back.image.dtype == np.uint8 and back.image.shape == (H, W, 3)
    assert np.abs(back.image.astype(int) - image).max() <= 4
    np.testing.assert_array_equal(back.cam.intrinsic, K.astype(np.float64))
    np.testing.assert_array_equal(back.cam.extrinsic, E.astype(np.float64))
    assert (back.cam.depth_min, back.cam.depth_max) == depth_range
    assert back.cam.num_depth == CAM_NUM_DEPTH
    assert back.cam.depth_min + (CAM_NUM_DEPTH - 1) * back.cam.depth_interval == pytest.approx(depth_range[1])
    assert scan.depth_png(3).is_file() and scan.confidence_png(3).is_file()
    assert scan.view_ids() == [3]


def test_maps_without_previews_and_nan_depth(tmp_path):
    """write_maps(png=False) writes no PNG; a NaN depth (no depth) is read back as 0."""
    scan = ScanOutputs(tmp_path / "s")
    scan.make_dirs()
    depth = np.full((H, W), 500.0, np.float32)
    depth[2, 5] = np.nan
    write_maps(scan, 0, depth, np.ones((H, W), np.float32))
    assert not scan.depth_png(0).exists() and not scan.confidence_png(0).exists()
    back = read_depth(scan, 0)
    assert back[2, 5] == 0.0 and back[0, 0] == 500.0


def test_reader_names_a_bad_depth_file(tmp_path):
    """An infinite depth is an MVSFormatError naming the file."""
    scan = ScanOutputs(tmp_path / "s")
    scan.make_dirs()
    write_pfm(scan.depth(1), np.full((H, W), np.inf, np.float32))
    with pytest.raises(MVSFormatError, match="00000001.pfm"):
        read_depth(scan, 1)


def test_copy_cams_and_images_is_a_byte_copy(tmp_path):
    """The cameras, images and pair file of the listed views are copied byte for byte."""
    src, dst = ScanOutputs(tmp_path / "a"), ScanOutputs(tmp_path / "b")
    src.make_dirs()
    dst.make_dirs()
    for v in (0, 1):
        write_view(src, v, *_view(v), png=False)
    write_pair_file(src.pair, [(0, [1]), (1, [0])])
    copy_cams_and_images(src, dst, [0, 1])
    for v in (0, 1):
        assert dst.cam(v).read_bytes() == src.cam(v).read_bytes()
        assert dst.image(v).read_bytes() == src.image(v).read_bytes()
    assert dst.pair.read_bytes() == src.pair.read_bytes()
    assert dst.view_ids() == []  # depth maps are not copied
