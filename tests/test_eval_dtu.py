"""Tests of the DTU evaluation (monomvsnet.eval.dtu, .pointcloud) and the depth metrics (.depth): hand-made
answers on tiny constructed clouds, the exact greedy decimation, MATLAB rounding and seeds."""

import csv
import json
import math

import numpy as np
import pytest
from helpers import make_gt

from monomvsnet.data.ply import read_ply_points, write_ply
from monomvsnet.eval import dtu
from monomvsnet.eval.depth import depth_metrics, mean_metrics
from monomvsnet.eval.pointcloud import capped_nn_distance, reduce_points


def sequential_reduce(points: np.ndarray, radius: float, order: np.ndarray) -> np.ndarray:
    """reducePts_haa.m written as its loop: a visited point still kept removes its neighbours (<= r)."""
    keep = np.ones(len(points), bool)
    for i in order:
        if keep[i]:
            near = np.linalg.norm(points - points[i], axis=1) <= radius
            keep[near] = False
            keep[i] = True
    return keep


@pytest.mark.parametrize("chunk", [10**9, 97])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_reduce_points_equals_the_sequential_greedy_pass(seed, chunk):
    """The vectorised decimation keeps exactly the points of the sequential MATLAB loop for the same visiting
    order (dense clusters, exact duplicates, several chunks), and no two kept points are within 0.2 mm."""
    rng = np.random.default_rng(seed)
    pts = np.concatenate([rng.uniform(0, 1.5, (600, 3)), rng.uniform(0, 0.3, (100, 3))])
    pts = np.concatenate([pts, pts[:20]])  # duplicates
    keep = reduce_points(pts, 0.2, np.random.default_rng(seed), chunk=chunk)
    order = np.random.default_rng(seed).permutation(len(pts))
    assert np.array_equal(keep, sequential_reduce(pts, 0.2, order))
    kept = pts[keep]
    d = np.linalg.norm(kept[:, None] - kept[None], axis=2)
    assert (d[np.triu_indices(len(kept), 1)] > 0.2).all() and 50 < keep.sum() < len(pts)


def test_matlab_rounding_of_the_mask_index():
    """The ObsMask voxel is round((X - BB_min) / Res + 1) with halves away from zero (MATLAB), not to even."""
    mask = np.zeros((5, 1, 1), bool)
    mask[2] = True  # 1-based index 3
    gt = dtu.DTUGroundTruth(np.zeros((1, 3)), mask, np.array([[0.0, 0, 0], [4, 0, 0]]), 1.0, np.zeros(4))
    # (1.5 + 1) = 2.5 -> 3 in MATLAB (numpy's rint gives 2); -0.5 + 1 = 0.5 -> 1, inside the grid.
    assert dtu.in_obs_mask(np.array([[1.5, 0, 0], [1.49, 0, 0], [2.49, 0, 0]]), gt).tolist() == [
        True,
        False,
        True,
    ]
    gt.obs_mask[:] = False
    gt.obs_mask[0] = True
    assert dtu.in_obs_mask(np.array([[-0.5, 0, 0], [-0.51, 0, 0]]), gt).tolist() == [True, False]


def test_capped_distance_outside_the_tiles():
    """MaxDistCP: queries outside the 60 mm tiles of BB, or with no target within 60 mm, get 60."""
    bb = np.array([[0.0, 0, 0], [100, 10, 10]])  # tiles cover x in [0, 120), y, z in [0, 60)
    target = np.array([[5.0, 5, 5], [119.0, 5, 5]])
    query = np.array([[6.0, 5, 5], [119.5, 5, 5], [121.0, 5, 5], [5.0, 5, -0.1], [5.0, 5, 55]])
    assert np.allclose(capped_nn_distance(query, target, bb), [1.0, 0.5, 60.0, 60.0, 50.0])


DATA = np.array(
    [
        [0.0, 0, 10.3],  # p1: 0.3 from A
        [0.0, 0, 10.3],  # a duplicate of p1: removed by the 0.2 mm decimation
        [5.0, 0, 10.6],  # p2: 0.6 from B
        [13.0, 0, 10],  # p4: 3.0 from C, outside the mask (accuracy ignores it; it covers C)
        [40.0, 0, 10],  # p5: in the mask, 30 mm from C (beyond 20 mm: not counted)
    ]
)


def test_hand_computed_accuracy_and_completeness(tmp_path):
    """acc = mean(0.3, 0.6) (p4 outside the mask, p5 beyond 20 mm); comp = mean(0.3, 0.6, 3.0) over A, B, C
    (D under the plane, E beyond 20 mm); overall = their mean; the duplicate is decimated away."""
    gt = dtu.load_ground_truth(make_gt(tmp_path), 1)
    out = dtu.evaluate_points(DATA, gt, np.random.default_rng(0))
    assert out["acc"] == pytest.approx(0.45) and out["comp"] == pytest.approx(1.3)
    assert out["overall"] == pytest.approx(0.875)
    assert (out["num_points"], out["num_reduced"], out["num_acc"], out["num_comp"]) == (5, 4, 2, 3)


def test_cli_table_csv_json_and_vis(tmp_path, capsys):
    """The CLI evaluates every mvsnet{scan:03d}_l3.ply, prints the table, writes CSV/JSON (per scan and the
    mean over scans) and coloured error clouds; the same seed gives the same numbers."""
    gt_root = make_gt(tmp_path, 1)
    make_gt(tmp_path / "second", 4)
    for sub in ("Points/stl/stl004_total.ply", "ObsMask/ObsMask4_10.mat", "ObsMask/Plane4.mat"):
        (gt_root / sub).write_bytes((tmp_path / "second" / "gt" / sub).read_bytes())
    pred = tmp_path / "pred"
    pred.mkdir()
    write_ply(pred / "mvsnet001_l3.ply", DATA)
    write_ply(pred / "mvsnet004_l3.ply", DATA[[0, 2]])  # acc 0.45; comp mean(0.3, 0.6, 5.036)
    assert dtu.main(["--pred", str(pred), "--gt", str(gt_root), "--vis"]) == 0
    table = capsys.readouterr().out
    assert "mean" in table and "0.4500" in table
    report = json.loads((pred / "dtu_eval.json").read_text())
    comp4 = (0.3 + 0.6 + math.hypot(5, 0.6)) / 3
    assert [s["scan"] for s in report["scans"]] == [1, 4]
    assert report["mean"]["comp"] == pytest.approx((1.3 + comp4) / 2)
    assert report["mean"]["overall"] == pytest.approx((0.45 + (1.3 + comp4) / 2) / 2)
    rows = list(csv.DictReader(open(pred / "dtu_eval.csv")))
    assert rows[-1]["scan"] == "mean" and float(rows[0]["acc"]) == pytest.approx(0.45)
    d2s = read_ply_points(pred / "vis" / "vis_001_d2s.ply")
    assert len(d2s) == 4 and len(read_ply_points(pred / "vis" / "vis_001_s2d.ply")) == 5
    assert (
        dtu.main(
            ["--pred", str(pred), "--gt", str(gt_root), "--scans", "1", "--out", str(tmp_path / "again")]
        )
        == 0
    )
    again = json.loads((tmp_path / "again" / "dtu_eval.json").read_text())
    assert again["scans"][0] == {**report["scans"][0], "seconds": again["scans"][0]["seconds"]}


def test_seed_reproducibility_on_a_dense_cloud(tmp_path):
    """On a cloud denser than 0.2 mm the decimation order matters; a fixed seed gives identical numbers."""
    gt = dtu.load_ground_truth(make_gt(tmp_path), 1)
    rng = np.random.default_rng(5)
    cloud = np.array([0.0, 0, 10]) + rng.uniform(-0.5, 0.5, (3000, 3)) * [20, 2, 1]
    a = dtu.evaluate_points(cloud, gt, np.random.default_rng(3))
    b = dtu.evaluate_points(cloud, gt, np.random.default_rng(3))
    c = dtu.evaluate_points(cloud, gt, np.random.default_rng(4))
    assert (a["acc"], a["comp"], a["num_reduced"]) == (b["acc"], b["comp"], b["num_reduced"])
    assert a["num_reduced"] < len(cloud) and not np.array_equal(a["reduced"], c["reduced"])


def test_missing_ground_truth_is_reported(tmp_path, capsys):
    """A scan without its GT files: exit code 2 and the missing file named."""
    pred = tmp_path / "pred"
    pred.mkdir()
    write_ply(pred / "mvsnet009_l3.ply", DATA)
    assert dtu.main(["--pred", str(pred), "--gt", str(make_gt(tmp_path))]) == 2
    assert "stl009_total.ply" in capsys.readouterr().err


def test_depth_metrics_known_answer():
    """MAE and the percentages of errors > 2, 4, 8 mm over pixels with GT > 0, per image then averaged."""
    gt = np.array([[100.0, 100, 100, 100, 0]])
    pred = gt + np.array([[1.0, -3, 5, 9, 50]])  # the last pixel has no GT
    m = depth_metrics(pred, gt)
    assert m["mae"] == pytest.approx(4.5) and (m["e2"], m["e4"], m["e8"]) == (75.0, 50.0, 25.0)
    assert m["num_pixels"] == 4
    assert depth_metrics(pred, gt, mask=np.array([[1, 1, 0, 0, 0]], bool))["mae"] == pytest.approx(2.0)
    mean = mean_metrics([m, depth_metrics(gt, gt)])
    assert (
        mean["mae"] == pytest.approx(2.25) and mean["e2"] == pytest.approx(37.5) and mean["num_images"] == 2
    )
    assert math.isnan(depth_metrics(pred, np.zeros_like(gt))["mae"])
