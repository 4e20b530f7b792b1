"""Known-answer tests of monomvsnet.eval.eth3d (the ETH3D multi-view evaluation) on synthetic laser scans:
two scanners, each scanning a flat wall 2 m away on a regular grid of beam directions, written as scan PLYs
in the scanners' frames with a MeshLab project holding the scan-to-global matrices."""

import json
import logging
import math

import numpy as np
import pytest

from monomvsnet.data.ply import write_ply
from monomvsnet.eval.eth3d import ETH3DEvalConfig, evaluate, read_mlp, write_mlp
from monomvsnet.eval.eth3d.cli import main
from monomvsnet.eval.eth3d.evaluate import _classify_in_scan, accuracy, completeness

WALL = 2.0  # metres from each scanner, on the scan frame's plane x = WALL
HALF_ANGLE, STEP = 0.12, 8e-4  # radians: the beam grid (1.6 mm apart on the wall, inside every beam cone)
SHIFT = 0.03  # between tolerances 0.02 and 0.05, also after the 1/cos of the oblique rays (< 1.5 %)
TOLS = (0.01, 0.02, 0.05, 0.1, 0.2, 0.5)


def rot_z(deg: float) -> np.ndarray:
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def rot_x(deg: float) -> np.ndarray:
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def rigid(R: np.ndarray, t) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return T


# Scanner A at the global origin looking along +x; scanner B 5 m away, turned round and tilted, so each
# wall lies behind the other scanner (each scan sees only its own wall).
POSES = [rigid(np.eye(3), (0.0, 0.0, 0.0)), rigid(rot_z(180.0) @ rot_x(10.0), (0.3, 5.0, 0.2))]


def beam_directions(half_angle: float = HALF_ANGLE, step: float = STEP) -> np.ndarray:
    a = np.arange(-half_angle, half_angle + 1e-12, step)
    az, el = np.meshgrid(a, a)
    return np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], -1).reshape(-1, 3)


def wall_points(distance: float = WALL) -> np.ndarray:
    """[N, 3] scan-frame hits of the beam grid on the plane x = distance."""
    d = beam_directions()
    return d * (distance / d[:, 0])[:, None]


def to_global(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    return points @ T[:3, :3].T + T[:3, 3]


def cells(points: np.ndarray, shift: float) -> int:
    """Occupied cells of one averaging grid (cell = floor(p / 0.01 + shift), float32 as the protocol)."""
    keys = np.floor(points.astype(np.float32) * np.float32(100.0) + np.float32(shift)).astype(np.int64)
    return len(np.unique(keys, axis=0))


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    """{"mlp": project path, "gt": [N, 3] global GT points, "scans": [scan-frame points per scan]}."""
    root = tmp_path_factory.mktemp("eth3d_gt")
    (root / "dslr_scan_eval").mkdir()
    scans = [wall_points(), wall_points()]
    names = []
    for k, points in enumerate(scans):
        names.append(f"scan{k + 1}.ply")
        write_ply(root / "dslr_scan_eval" / names[-1], points)
    mlp = root / "dslr_scan_eval" / "scan_alignment.mlp"
    write_mlp(mlp, list(zip(names, POSES)))
    scans = [s.astype(np.float32).astype(np.float64) for s in scans]
    gt = np.concatenate([to_global(T, s) for T, s in zip(POSES, scans)])
    return {"root": root, "mlp": mlp, "gt": gt, "scans": scans}


def score(scene, recon: np.ndarray, name: str, tmp_path, tolerances=TOLS) -> dict:
    path = tmp_path / name
    write_ply(path, recon)
    return evaluate(path, scene["mlp"], ETH3DEvalConfig(tolerances=tolerances))


def test_mlp_round_trip(scene):
    """write_mlp / read_mlp keep the file names (resolved against the project folder) and the matrices."""
    scans = read_mlp(scene["mlp"])
    assert [s.path for s in scans] == [scene["mlp"].parent / f"scan{k}.ply" for k in (1, 2)]
    for info, T in zip(scans, POSES):
        np.testing.assert_array_equal(info.global_T_scan, T)


def test_ground_truth_scores_100(scene, tmp_path):
    """The GT itself (both scans in the global frame) is 100 % complete and accurate at every tolerance."""
    r = score(scene, scene["gt"], "gt.ply", tmp_path)
    assert r["tolerances"] == list(TOLS) and r["num_gt_points"] == len(scene["gt"]) and r["num_scans"] == 2
    np.testing.assert_allclose(r["completeness"], 1.0, atol=1e-12)
    np.testing.assert_allclose(r["accuracy"], 1.0, atol=1e-12)
    np.testing.assert_allclose(r["f1"], 1.0, atol=1e-12)


def test_shift_towards_the_scanners(scene, tmp_path):
    """The GT moved 3 cm towards its scanner (free space): inaccurate and incomplete below 3 cm, accurate
    and complete from 5 cm on."""
    recon = np.concatenate([to_global(T, s - [SHIFT, 0, 0]) for T, s in zip(POSES, scene["scans"])])
    r = score(scene, recon, "near.ply", tmp_path)
    expected = [0.0, 0.0, 1.0, 1.0, 1.0, 1.0]
    np.testing.assert_allclose(r["completeness"], expected, atol=0.005)
    np.testing.assert_allclose(r["accuracy"], expected, atol=0.005)


def test_points_behind_the_surface_are_unobserved(scene, tmp_path):
    """The protocol's occlusion rule: points 3 cm behind the walls are accurate from 5 cm on and unobserved
    (not counted: accuracy 0 with no counted cell) below; added to the GT they change nothing, nor do
    points outside every beam (beside the walls, behind the scanners)."""
    behind = np.concatenate([to_global(T, s + [SHIFT, 0, 0]) for T, s in zip(POSES, scene["scans"])])
    r = score(scene, behind, "behind.ply", tmp_path)
    np.testing.assert_allclose(r["accuracy"], [0.0, 0.0, 1.0, 1.0, 1.0, 1.0], atol=0.005)
    np.testing.assert_allclose(r["completeness"], [0.0, 0.0, 1.0, 1.0, 1.0, 1.0], atol=0.005)
    far_behind = to_global(POSES[0], wall_points(WALL + 0.5)[::50])
    d = beam_directions(0.1, 0.01)
    beside = to_global(POSES[0], (d @ rot_z(40.0).T) * 2.0)  # 40 degrees off the scanned field
    back = to_global(POSES[0], -d * 1.5)  # behind scanner A, in front of nothing B scanned
    r = score(scene, np.concatenate([scene["gt"], behind, far_behind, beside, back]), "mix.ply", tmp_path)
    np.testing.assert_allclose(r["accuracy"], 1.0, atol=1e-12)
    np.testing.assert_allclose(r["completeness"], 1.0, atol=1e-12)


def test_subsampled_reconstruction(scene, tmp_path):
    """A random 30 % of the GT: 100 % accurate; 30 % complete at a tolerance below the 1.6 mm point spacing,
    100 % complete at 1 cm (about 120 GT points lie within 1 cm of each GT point)."""
    keep = np.random.default_rng(0).random(len(scene["gt"])) < 0.3
    r = score(scene, scene["gt"][keep], "sub.ply", tmp_path, tolerances=(0.0005, 0.01, 0.05))
    np.testing.assert_allclose(r["completeness"], [0.3, 1.0, 1.0], atol=0.005)
    np.testing.assert_allclose(r["accuracy"], 1.0, atol=1e-12)


def test_outliers_in_free_space(scene, tmp_path):
    """144 outliers 1 m in front of wall A, 1.8 cm apart (one cell each in both grids), are inaccurate at
    every tolerance: accuracy = GT cells / (GT cells + 2 x 144) over the two grids (cells are averaged,
    not points); completeness stays 100 %."""
    g = np.linspace(-0.1, 0.1, 12)
    yy, zz = np.meshgrid(g, g)
    outliers = np.stack([np.full(144, 1.0), yy.ravel(), zz.ravel()], 1)
    recon = np.concatenate([scene["gt"], outliers])
    r = score(scene, recon, "out.ply", tmp_path)
    c = cells(scene["gt"], 0.0) + cells(scene["gt"], 0.5)
    np.testing.assert_allclose(r["accuracy"], c / (c + 2 * 144), atol=1e-9)
    assert r["accuracy"][0] < 1.0 - 0.02  # the outliers matter: more than 2 percentage points here
    np.testing.assert_allclose(r["completeness"], 1.0, atol=1e-12)


def test_empty_reconstruction_scores_zero(scene, tmp_path, caplog):
    """A reconstruction without points scores 0 everywhere and says so."""
    with caplog.at_level(logging.WARNING):
        r = score(scene, np.zeros((0, 3)), "empty.ply", tmp_path)
    assert r["completeness"] == [0.0] * 6 and r["accuracy"] == [0.0] * 6 and r["f1"] == [0.0] * 6
    assert "no points" in caplog.text


def _brute_force(scan: np.ndarray, p: np.ndarray, tols2: np.ndarray, cfg: ETH3DEvalConfig):
    """The beam rule point by point, against every scan point."""
    first, front = [], []
    for q in p:
        r = np.linalg.norm(q)
        beam = cfg.beam_start_radius + r * math.tan(math.radians(cfg.beam_divergence_halfangle_deg))
        u = scan / np.linalg.norm(scan, axis=1, keepdims=True)
        along = u @ q
        inside = (along >= 0) & (np.sum((q - along[:, None] * u) ** 2, axis=1) <= beam**2)
        d2 = np.sum((scan[inside] - q) ** 2, axis=1)
        first.append(np.searchsorted(tols2, d2.min() if len(d2) else np.inf))
        front.append(bool(np.any(along[inside] < np.linalg.norm(scan[inside], axis=1))))
    return np.array(first), np.array(front)


def test_beam_search_matches_brute_force():
    """The KD-tree cone search (with its re-queries for crowded cones) classifies random points exactly as
    the rule applied to every scan point does; wide beams put hundreds of scan points in a cone."""
    from scipy.spatial import cKDTree

    rng = np.random.default_rng(1)
    scan = rng.normal(size=(3000, 3)) * [3.0, 1.0, 0.5] + [4.0, 0.0, 0.0]
    p = scan[rng.integers(0, 3000, 400)] * rng.uniform(0.9, 1.1, (400, 1)) + rng.normal(size=(400, 3)) * 0.05
    p = np.concatenate([p, scan[:20], [[0.001, 0.0, 0.0]]])  # scan points; within a beam of the scanner
    cfg = ETH3DEvalConfig(
        tolerances=(0.02, 0.1, 0.3), beam_start_radius=0.15, beam_divergence_halfangle_deg=2
    )
    tols2 = np.asarray(cfg.tolerances) ** 2
    ranges = np.linalg.norm(scan, axis=1)
    tree = cKDTree(scan / ranges[:, None])
    first, front = _classify_in_scan(tree, scan, ranges, p, tols2, cfg)
    ref_first, ref_front = _brute_force(scan, p, tols2, cfg)
    np.testing.assert_array_equal(first, ref_first)
    np.testing.assert_array_equal(front, ref_front)
    assert len(set(first.tolist())) == 4 and front.any() and not front.all()  # every class occurs


def test_chunks_do_not_change_the_scores(scene):
    """Processing in chunks of 7919 points gives the scores of one chunk (cells spanning chunks merge)."""
    rng = np.random.default_rng(2)
    recon = scene["gt"][rng.random(len(scene["gt"])) < 0.5] + rng.normal(size=(1, 3)) * 0.004
    infos = read_mlp(scene["mlp"])
    scans = list(zip(infos, scene["scans"]))
    big, small = ETH3DEvalConfig(chunk=10**7), ETH3DEvalConfig(chunk=7919)
    np.testing.assert_allclose(completeness(scans, recon, small), completeness(scans, recon, big), rtol=1e-12)
    np.testing.assert_allclose(accuracy(scans, recon, small), accuracy(scans, recon, big), rtol=1e-12)


def test_cli_prints_the_official_lines_and_writes_json(scene, tmp_path, capsys):
    """The CLI prints the official program's four result lines and writes the same numbers as JSON."""
    write_ply(tmp_path / "gt.ply", scene["gt"][::7])
    out = tmp_path / "eval" / "r.json"
    argv = ["--reconstruction", str(tmp_path / "gt.ply"), "--gt", str(scene["mlp"]), "--json", str(out)]
    assert main(argv + ["--tolerances", "0.01,0.0005", "--workers", "1"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[0] == "Tolerances: 0.0005 0.01"
    assert lines[1].startswith("Completenesses: ") and lines[3].startswith("F1-scores: ")
    r = json.loads(out.read_text())
    assert lines[2] == "Accuracies: " + " ".join(f"{v:g}" for v in r["accuracy"])
    assert r["accuracy"] == [1.0, 1.0] and r["completeness"][1] == 1.0
    assert abs(r["completeness"][0] - 1 / 7) < 0.01  # every 7th GT point, below the point spacing


def _one_line_error(capsys, argv, *fragments):
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.startswith("monomvsnet.eval.eth3d: error: ") and err.count("\n") == 1, err
    for fragment in fragments:
        assert fragment in err, err


def test_bad_inputs_get_one_line_errors(scene, tmp_path, capsys):
    """float64 or missing coordinates, an .mlp naming a missing scan, a missing file, bad tolerances:
    exit 2 with one line naming the problem."""
    import plyfile

    gt = ["--gt", str(scene["mlp"])]
    v = np.zeros(4, [("x", "<f8"), ("y", "<f8"), ("z", "<f8")])
    plyfile.PlyData([plyfile.PlyElement.describe(v, "vertex")]).write(str(tmp_path / "f64.ply"))
    _one_line_error(capsys, ["--reconstruction", str(tmp_path / "f64.ply"), *gt], "float32", "x is float64")
    v = np.zeros(4, [("x", "<f4"), ("y", "<f4")])
    plyfile.PlyData([plyfile.PlyElement.describe(v, "vertex")]).write(str(tmp_path / "xy.ply"))
    _one_line_error(capsys, ["--reconstruction", str(tmp_path / "xy.ply"), *gt], "no z coordinate")
    write_ply(tmp_path / "ok.ply", scene["gt"][:10])
    ok = ["--reconstruction", str(tmp_path / "ok.ply")]
    write_mlp(tmp_path / "missing.mlp", [("scan1.ply", np.eye(4)), ("nowhere.ply", np.eye(4))])
    (tmp_path / "scan1.ply").write_bytes((scene["mlp"].parent / "scan1.ply").read_bytes())
    _one_line_error(capsys, [*ok, "--gt", str(tmp_path / "missing.mlp")], "nowhere.ply", "does not exist")
    bad = np.eye(4)
    bad[3, 0] = 1.0
    write_mlp(tmp_path / "row.mlp", [("scan1.ply", bad)])
    _one_line_error(capsys, [*ok, "--gt", str(tmp_path / "row.mlp")], "not 0 0 0 1")
    (tmp_path / "junk.mlp").write_text("<MeshLabProject><MeshGroup>")
    _one_line_error(capsys, [*ok, "--gt", str(tmp_path / "junk.mlp")], "junk.mlp", "XML")
    _one_line_error(capsys, ["--reconstruction", str(tmp_path / "none.ply"), *gt], "none.ply")
    _one_line_error(capsys, [*ok, *gt, "--tolerances", "0.1,abc"], "--tolerances")
    _one_line_error(capsys, [*ok, *gt, "--tolerances", "-0.1"], "non-negative")
