"""Tests for monomvsnet.data.io: PFM, camera files, pair.txt and images."""

import pickle
import struct

import cv2
import numpy as np
import pytest

from monomvsnet.data.cams import CamFile, depth_range_from_cam, read_cam_file, write_cam_file
from monomvsnet.data.io import MVSFormatError, read_image, read_pfm, write_image, write_pfm
from monomvsnet.data.pairs import read_pair_file, write_pair_file

# ----------------------------------------------------------------------------------------------------
# PFM


@pytest.mark.parametrize("channels", [1, 3])
@pytest.mark.parametrize("little_endian", [True, False])
def test_pfm_round_trip(tmp_path, channels, little_endian):
    """write_pfm then read_pfm returns the same float32 values, native-endian, contiguous, writable."""
    rng = np.random.default_rng(0)
    shape = (5, 7) if channels == 1 else (5, 7, 3)
    arr = rng.normal(size=shape).astype(np.float32)
    path = tmp_path / "x.pfm"
    write_pfm(path, arr, little_endian=little_endian)
    out = read_pfm(path)
    assert out.shape == shape
    assert out.dtype == np.float32 and out.dtype.isnative
    assert out.flags.c_contiguous and out.flags.writeable
    np.testing.assert_array_equal(out, arr)


def test_pfm_known_bytes_little_endian_greyscale(tmp_path):
    """A hand-built 'Pf' file stores rows bottom first; read_pfm returns them top first, and
    write_pfm produces exactly those bytes."""
    top_to_bottom = np.array([[1, 2], [3, 4], [5, 6]], dtype=np.float32)  # H=3, W=2
    body = struct.pack("<6f", 5, 6, 3, 4, 1, 2)
    content = b"Pf\n2 3\n-1.000000\n" + body
    path = tmp_path / "known.pfm"
    path.write_bytes(content)
    np.testing.assert_array_equal(read_pfm(path), top_to_bottom)

    written = tmp_path / "written.pfm"
    write_pfm(written, top_to_bottom)
    assert written.read_bytes() == content


def test_pfm_known_bytes_big_endian_colour(tmp_path):
    """A hand-built big-endian 'PF' file (positive scale) decodes pixel-interleaved RGB, rows flipped."""
    # H=2, W=1: top pixel (1, 2, 3), bottom pixel (4, 5, 6); the file holds the bottom row first.
    content = b"PF\n1 2\n1.000000\n" + struct.pack(">6f", 4, 5, 6, 1, 2, 3)
    path = tmp_path / "known.pfm"
    path.write_bytes(content)
    out = read_pfm(path)
    np.testing.assert_array_equal(out, np.array([[[1, 2, 3]], [[4, 5, 6]]], dtype=np.float32))

    written = tmp_path / "written.pfm"
    write_pfm(written, out, little_endian=False)
    assert written.read_bytes() == content


def test_pfm_single_channel_3d_and_float64(tmp_path):
    """An [H, W, 1] float64 array is written as greyscale float32 and read back as [H, W]."""
    arr = np.arange(12, dtype=np.float64).reshape(3, 4, 1) / 7
    path = tmp_path / "x.pfm"
    write_pfm(path, arr)
    assert path.read_bytes().startswith(b"Pf\n4 3\n")
    np.testing.assert_array_equal(read_pfm(path), arr[:, :, 0].astype(np.float32))


def test_pfm_write_rejects_bad_dtype_and_shape(tmp_path):
    """Integer arrays and shapes other than HxW / HxWx1 / HxWx3 are refused."""
    with pytest.raises(TypeError, match="floating"):
        write_pfm(tmp_path / "a.pfm", np.zeros((2, 2), dtype=np.int32))
    with pytest.raises(ValueError, match=r"\(2, 2, 2\)"):
        write_pfm(tmp_path / "b.pfm", np.zeros((2, 2, 2), dtype=np.float32))


def test_pfm_truncated_names_file_and_sizes(tmp_path):
    """A PFM whose data is shorter than W*H*C*4 raises MVSFormatError naming the file and byte counts."""
    path = tmp_path / "depth_0001.pfm"
    path.write_bytes(b"Pf\n640 480\n-1.000000\n" + b"\0" * 1000)
    with pytest.raises(MVSFormatError) as exc:
        read_pfm(path)
    msg = str(exc.value)
    assert str(path) in msg
    assert "expected 1228800 bytes of float data" in msg and "found 1000" in msg
    assert isinstance(exc.value, ValueError)


@pytest.mark.parametrize(
    "content, phrase",
    [
        (b"P6\n2 2\n255\n", "expected 'PF' or 'Pf'"),
        (b"Pf\n2 x\n-1\n", "bad dimensions"),
        (b"Pf\n2 0\n-1\n", "bad dimensions"),
        (b"Pf\n2 2\n0\n" + b"\0" * 16, "bad scale"),
        (b"Pf\n2 2\nabc\n" + b"\0" * 16, "bad scale"),
        (b"Pf\n2 2\n", "ends before the scale line"),
    ],
)
def test_pfm_malformed_header(tmp_path, content, phrase):
    """Bad magic, dimensions or scale lines raise MVSFormatError naming the file and the problem."""
    path = tmp_path / "bad.pfm"
    path.write_bytes(content)
    with pytest.raises(MVSFormatError, match=phrase) as exc:
        read_pfm(path)
    assert str(path) in str(exc.value)


def test_format_error_pickles():
    """MVSFormatError survives pickling (DataLoader workers send exceptions across processes)."""
    err = pickle.loads(pickle.dumps(MVSFormatError("a.txt", "bad", 3)))
    assert str(err) == "a.txt line 3: bad" and err.line == 3


# ----------------------------------------------------------------------------------------------------
# Camera files

KNOWN_CAM = """extrinsic
0.970263 0.00747983 0.241939 -191.02   \t
-0.0147429 0.999493 0.0282234 3.28832
-0.241605 -0.030951 0.969881 22.5401
0.0 0.0 0.0 1.0

intrinsic
2892.33 0 823.205
0 2883.18 619.072
0 0 1


425.0 2.5
"""


def test_cam_known_answer(tmp_path):
    """A hand-written DTU-style cam file (blank lines, trailing whitespace) parses to its numbers."""
    path = tmp_path / "00000000_cam.txt"
    path.write_text(KNOWN_CAM)
    cam = read_cam_file(path)
    assert cam.extrinsic.dtype == np.float64 and cam.extrinsic.shape == (4, 4)
    np.testing.assert_array_equal(cam.extrinsic[0], [0.970263, 0.00747983, 0.241939, -191.02])
    np.testing.assert_array_equal(cam.extrinsic[3], [0, 0, 0, 1])
    np.testing.assert_array_equal(cam.intrinsic, [[2892.33, 0, 823.205], [0, 2883.18, 619.072], [0, 0, 1]])
    assert (cam.depth_min, cam.depth_interval, cam.num_depth, cam.depth_max) == (425.0, 2.5, None, None)


def test_cam_four_number_depth_line(tmp_path):
    """'d_min interval num_depth d_max' fills all four depth fields, num_depth as int."""
    path = tmp_path / "cam.txt"
    path.write_text(KNOWN_CAM.replace("425.0 2.5", "2.5 0.01 128.0 3.78"))
    cam = read_cam_file(path)
    assert (cam.depth_min, cam.depth_interval, cam.num_depth, cam.depth_max) == (2.5, 0.01, 128, 3.78)
    assert isinstance(cam.num_depth, int)


@pytest.mark.parametrize("tail", ["", "0.0 0.0 0.0 0.0 \n"])
def test_cam_without_depth_line(tmp_path, tail):
    """A missing depth line, or the zero row the test scripts write, leaves all depth fields None."""
    path = tmp_path / "cam.txt"
    path.write_text(KNOWN_CAM.replace("425.0 2.5\n", tail))
    cam = read_cam_file(path)
    assert (cam.depth_min, cam.depth_interval, cam.num_depth, cam.depth_max) == (None, None, None, None)


@pytest.mark.parametrize(
    "depth",
    [
        {},
        {"depth_min": 425.0, "depth_interval": 2.5},
        {"depth_min": 0.1, "depth_interval": 1e-3, "num_depth": 192, "depth_max": 0.292},
    ],
)
def test_cam_round_trip_float32_exact(tmp_path, depth):
    """write_cam_file then read_cam_file gives back float32 inputs bit-exactly (as float64)."""
    rng = np.random.default_rng(1)
    ext = np.eye(4, dtype=np.float32)
    ext[:3] = rng.normal(size=(3, 4)).astype(np.float32) * 100
    intr = np.array([[1234.5678, 0, 800.123], [0, 1233.1, 600.9], [0, 0, 1]], dtype=np.float32)
    path = tmp_path / "cam.txt"
    write_cam_file(path, ext, intr, **depth)
    cam = read_cam_file(path, check=False)  # random matrices: no camera, only numbers
    np.testing.assert_array_equal(cam.extrinsic, ext.astype(np.float64))
    np.testing.assert_array_equal(cam.intrinsic, intr.astype(np.float64))
    np.testing.assert_array_equal(cam.extrinsic.astype(np.float32), ext)
    for key in ("depth_min", "depth_interval", "num_depth", "depth_max"):
        assert getattr(cam, key) == depth.get(key)


def test_cam_round_trip_float64_exact(tmp_path):
    """Arbitrary float64 matrices survive a write/read round trip exactly."""
    rng = np.random.default_rng(2)
    ext, intr = rng.normal(size=(4, 4)), rng.normal(size=(3, 3))
    path = tmp_path / "cam.txt"
    write_cam_file(path, ext, intr)
    cam = read_cam_file(path, check=False)  # random matrices: no camera, only numbers
    np.testing.assert_array_equal(cam.extrinsic, ext)
    np.testing.assert_array_equal(cam.intrinsic, intr)


def _cam_lines() -> list[str]:
    return KNOWN_CAM.split("\n")


@pytest.mark.parametrize(
    "edit, expected",
    [
        # line 4 (1-based) is extrinsic row 3
        (lambda ls: ls.__setitem__(3, "-0.241605 -0.030951 0.969881"), "line 4: expected 4 numbers, found 3"),
        (lambda ls: ls.__setitem__(6, "intrinsics_missing"), "line 7: expected the 'intrinsic' header"),
        (lambda ls: ls.__setitem__(6, "2892.33 0 823.205"), "line 7: expected the 'intrinsic' header"),
        (lambda ls: ls.__setitem__(0, "extrinsics"), "line 1: expected the 'extrinsic' header"),
        (lambda ls: ls.__setitem__(8, "0 abc 619.072"), "line 9: expected a number, found 'abc'"),
        (lambda ls: ls.__setitem__(2, "0 nan 0 0"), "line 3: non-finite value 'nan'"),
        (lambda ls: ls.__setitem__(12, "425.0"), "line 13: expected 2 to 4 numbers, found 1"),
        (lambda ls: ls.__setitem__(12, "425.0 -2.5"), "line 13: depth_interval must be positive"),
        (lambda ls: ls.__setitem__(12, "425.0 2.5 19.5"), "line 13: num_depth must be a positive integer"),
        (lambda ls: ls.append("1 2 3"), "line 15: unexpected content after the depth line"),
        (lambda ls: ls.__delitem__(slice(8, None)), "line 9: expected intrinsic row 2 of 3, found the end"),
    ],
)
def test_cam_errors_name_file_and_line(tmp_path, edit, expected):
    """Each malformed cam file names the file, the 1-based line and what was expected."""
    lines = _cam_lines()
    edit(lines)
    folder = tmp_path / "cams"
    folder.mkdir()
    path = folder / "00000003_cam.txt"
    path.write_text("\n".join(lines))
    with pytest.raises(MVSFormatError) as exc:
        read_cam_file(path)
    assert f"{path} {expected}" in str(exc.value)


def test_cam_tnt_min_max(tmp_path):
    """With depth_line='min_max' the two numbers are d_min and d_max (Tanks and Temples cams_1)."""
    path = tmp_path / "cam.txt"
    path.write_text(KNOWN_CAM.replace("425.0 2.5", "0.512 7.25"))
    cam = read_cam_file(path, depth_line="min_max")
    assert (cam.depth_min, cam.depth_interval, cam.num_depth, cam.depth_max) == (0.512, None, None, 7.25)
    assert depth_range_from_cam(cam, mode="file") == (0.512, 7.25)

    # Written in the min_max variant, it reads back the same.
    write_cam_file(tmp_path / "w.txt", cam.extrinsic, cam.intrinsic, depth_min=0.512, depth_max=7.25)
    again = read_cam_file(tmp_path / "w.txt", depth_line="min_max")
    assert (again.depth_min, again.depth_max) == (0.512, 7.25)


def test_cam_min_max_rejects_interval_line(tmp_path):
    """Reading an interval-style line as min_max fails with a hint instead of a silently wrong range."""
    path = tmp_path / "cam.txt"
    path.write_text(KNOWN_CAM)
    with pytest.raises(MVSFormatError, match=r"line 13: depth_max 2.5 is not greater.*depth_line='interval'"):
        read_cam_file(path, depth_line="min_max")
    with pytest.raises(ValueError, match="depth_line"):
        read_cam_file(path, depth_line="minmax")


def test_cam_write_rejects_inexpressible_depth_fields(tmp_path):
    """Combinations the positional depth line cannot express are refused."""
    eye4, eye3 = np.eye(4), np.eye(3)
    with pytest.raises(ValueError, match="num_depth"):
        write_cam_file(tmp_path / "a.txt", eye4, eye3, depth_min=1.0, depth_interval=0.1, depth_max=2.0)
    with pytest.raises(ValueError, match="without depth_min"):
        write_cam_file(tmp_path / "b.txt", eye4, eye3, depth_interval=0.1)
    with pytest.raises(ValueError, match=r"\[4, 4\]"):
        write_cam_file(tmp_path / "c.txt", eye3, eye3)


def test_depth_range_dtu_train_and_test():
    """DTU d_min 425, interval 2.5, scale 1.06: train d_max 933.8 (192 steps), test 931.15 (191 steps)."""
    cam = CamFile(np.eye(4), np.eye(3), depth_min=425.0, depth_interval=2.5)
    lo, hi = depth_range_from_cam(cam, interval_scale=1.06, num_depth=192, mode="train")
    assert lo == 425.0 and hi == pytest.approx(933.8, abs=1e-9)
    lo, hi = depth_range_from_cam(cam, interval_scale=1.06, num_depth=192, mode="test")
    assert lo == 425.0 and hi == pytest.approx(931.15, abs=1e-9)
    assert depth_range_from_cam(cam) == (425.0, 425.0 + 192 * 2.5)


def test_depth_range_test_mode_resplits_file_num_depth():
    """Test mode re-splits a file declaring n hypotheses of width i into num_depth steps of n*i/num_depth."""
    cam = CamFile(np.eye(4), np.eye(3), depth_min=425.0, depth_interval=5.0, num_depth=96, depth_max=905.0)
    _, hi = depth_range_from_cam(cam, interval_scale=1.06, num_depth=192, mode="test")
    assert hi == pytest.approx(931.15, abs=1e-9)
    # Training ignores the file's num_depth.
    _, hi = depth_range_from_cam(cam, interval_scale=1.0, num_depth=192, mode="train")
    assert hi == pytest.approx(425.0 + 192 * 5.0)


def test_depth_range_missing_fields():
    """Modes that need a field the camera lacks raise ValueError."""
    no_depth = CamFile(np.eye(4), np.eye(3))
    min_max = CamFile(np.eye(4), np.eye(3), depth_min=1.0, depth_max=2.0)
    with pytest.raises(ValueError, match="no depth line"):
        depth_range_from_cam(no_depth)
    with pytest.raises(ValueError, match="depth_interval"):
        depth_range_from_cam(min_max, mode="test")
    with pytest.raises(ValueError, match="mode"):
        depth_range_from_cam(min_max, mode="val")


# ----------------------------------------------------------------------------------------------------
# pair.txt

KNOWN_PAIR = """3
0
2 1 2346.41 2 2036.53
1
2 0 1801.5 2 1500
2

0 \n"""


def test_pair_known_answer(tmp_path):
    """A hand-written pair.txt (float scores, blank line, empty source list) parses to ids in file order."""
    path = tmp_path / "pair.txt"
    path.write_text(KNOWN_PAIR)
    assert read_pair_file(path) == [(0, [1, 2]), (1, [0, 2]), (2, [])]
    assert read_pair_file(path, num_views=3) == [(0, [1, 2]), (1, [0, 2]), (2, [])]


def test_pair_round_trip(tmp_path):
    """write_pair_file then read_pair_file gives back the pairs, with and without scores."""
    pairs = [(i, [(i + k) % 5 for k in range(1, 4)]) for i in range(5)]
    write_pair_file(tmp_path / "a.txt", pairs)
    assert read_pair_file(tmp_path / "a.txt") == pairs
    scores = [[3.5, 2.25, 1e-3]] * 5
    write_pair_file(tmp_path / "b.txt", pairs, scores)
    assert read_pair_file(tmp_path / "b.txt", num_views=5) == pairs
    assert (tmp_path / "b.txt").read_text().split("\n")[2] == "3 1 3.5 2 2.25 3 0.001"


def test_pair_source_view_does_not_exist(tmp_path):
    """A source id that is not a listed view raises, naming the file, the line and the valid range."""
    path = tmp_path / "pair.txt"
    path.write_text(KNOWN_PAIR.replace("2 0 1801.5 2 1500", "2 0 1801.5 57 1500"))
    with pytest.raises(MVSFormatError) as exc:
        read_pair_file(path)
    assert f"{path} line 5: source view 57 does not exist (views are 0..2)" in str(exc.value)
    # With num_views the ids only need to be < num_views (sources need not be references).
    tnt = tmp_path / "new_pair.txt"
    tnt.write_text("1\n0\n2 5 1.0 9 0.5\n")
    assert read_pair_file(tnt, num_views=10) == [(0, [5, 9])]
    with pytest.raises(MVSFormatError, match=r"line 3: source view 9 does not exist \(views are 0..7\)"):
        read_pair_file(tnt, num_views=8)
    with pytest.raises(MVSFormatError, match=r"line 3: source view 5 does not exist \(views are 0..0\)"):
        read_pair_file(tnt)


def test_pair_truncated(tmp_path):
    """A file with fewer view blocks than its header announces raises, naming the file."""
    path = tmp_path / "pair.txt"
    path.write_text("\n".join(KNOWN_PAIR.split("\n")[:5]) + "\n")
    with pytest.raises(MVSFormatError, match="expected 3 view blocks, found 2") as exc:
        read_pair_file(path)
    assert str(path) in str(exc.value)
    path.write_text("\n".join(KNOWN_PAIR.split("\n")[:4]) + "\n")
    with pytest.raises(MVSFormatError, match="line 5: expected the source list of reference view 1"):
        read_pair_file(path)


@pytest.mark.parametrize(
    "old, new, expected",
    [
        ("2 1 2346.41 2 2036.53", "3 1 2346.41 2 2036.53", "line 3: expected 7 entries"),
        (
            "2 1 2346.41 2 2036.53",
            "2 1.0 2346.41 2 2036.53",
            "line 3: expected a non-negative integer, found '1.0'",
        ),
        ("2 1 2346.41 2 2036.53", "2 1 high 2 2036.53", "line 3: expected a number, found 'high'"),
        ("3\n0\n", "3\nzero\n", "line 2: expected a non-negative integer, found 'zero'"),
        ("3\n0\n", "3\n0 1\n", "line 2: expected 1 integer (reference view id), found 2 values"),
        ("1\n2 0", "0\n2 0", "line 4: reference view 0 listed twice (first at line 2)"),
        ("0 \n", "0\n4\n", "line 9: unexpected content after the 3 view blocks"),
    ],
)
def test_pair_errors(tmp_path, old, new, expected):
    """Wrong entry counts, non-integer ids, bad scores, duplicate or extra views name file and line."""
    path = tmp_path / "pair.txt"
    text = KNOWN_PAIR.replace(old, new)
    assert text != KNOWN_PAIR
    path.write_text(text)
    with pytest.raises(MVSFormatError) as exc:
        read_pair_file(path)
    assert f"{path} {expected}" in str(exc.value)


# ----------------------------------------------------------------------------------------------------
# Images


def test_image_round_trip_rgb_order(tmp_path):
    """write_image/read_image round-trip a PNG exactly, in RGB order (the file itself is BGR)."""
    rng = np.random.default_rng(3)
    rgb = rng.integers(0, 256, size=(6, 9, 3), dtype=np.uint8)
    rgb[0, 0] = (255, 0, 0)
    path = tmp_path / "img.png"
    write_image(path, rgb)
    out = read_image(path)
    assert out.dtype == np.uint8 and out.shape == (6, 9, 3)
    np.testing.assert_array_equal(out, rgb)
    assert tuple(cv2.imread(str(path))[0, 0]) == (0, 0, 255)


def test_image_greyscale_expanded(tmp_path):
    """A greyscale file is read as three equal channels."""
    grey = np.arange(12, dtype=np.uint8).reshape(3, 4) * 20
    cv2.imwrite(str(tmp_path / "g.png"), grey)
    out = read_image(tmp_path / "g.png")
    assert out.shape == (3, 4, 3)
    np.testing.assert_array_equal(out[..., 1], grey)


def test_image_errors_name_file(tmp_path):
    """Missing files, undecodable files and bad arrays raise clear errors naming the file."""
    missing = tmp_path / "nope.jpg"
    with pytest.raises(FileNotFoundError, match="nope.jpg"):
        read_image(missing)
    garbage = tmp_path / "garbage.png"
    garbage.write_bytes(b"not an image at all")
    with pytest.raises(MVSFormatError, match="garbage.png: OpenCV could not decode"):
        read_image(garbage)
    with pytest.raises(TypeError, match="uint8"):
        write_image(tmp_path / "f.png", np.zeros((2, 2, 3), dtype=np.float32))
    with pytest.raises(ValueError, match=r"\[H, W, 3\]"):
        write_image(tmp_path / "f.png", np.zeros((2, 2), dtype=np.uint8))
    with pytest.raises(OSError, match="failed to write"):
        write_image(tmp_path / "no_such_dir" / "f.png", np.zeros((2, 2, 3), dtype=np.uint8))
