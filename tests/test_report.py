"""The report (python -m monomvsnet.report): panel rows, their colour scales, the fusion masks it shows, the
self-contained page and its refusals.

The scene: the renderer's 6 views at 160x128 written in test.py's layout with the GT depth plus 0.5 mm
noise, except in a left band of every view where the "prediction" is the GT itself, confidence 0.9 with a
low-confidence band; then the DTU dynamic fusion.
"""

import html.parser
import json
import re
import shutil

import numpy as np
import pytest

from monomvsnet.config.resources import shipped_preset
from monomvsnet.data.cams import read_cam_file
from monomvsnet.data.io import read_image, read_pfm, write_image
from monomvsnet.data.outputs import ScanOutputs, write_maps
from monomvsnet.fusion.config import load_fusion_config
from monomvsnet.fusion.scan import fuse_scan
from monomvsnet.report.cli import main
from monomvsnet.report.inputs import find_run, load_view, scan_depth_range
from monomvsnet.report.panels import draw_row
from monomvsnet.utils.run_dir import MARKER

VIEWS = 6
EXACT_COLUMNS = 40  # columns 0..39 of every view: the prediction is the GT


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory, synthetic_scene, one_torch_thread):
    """A test.py output folder (with its config.yaml) of the scene, fused (record next to the PLY)."""
    root = tmp_path_factory.mktemp("report")
    scene = synthetic_scene(seed=0, num_views=VIEWS, width=160, height=128, layouts=("generic",)) / "generic"
    out = root / "outputs"
    layout = ScanOutputs(out / "scan1")
    layout.make_dirs()
    rng = np.random.default_rng(0)
    for v in range(VIEWS):
        gt = read_pfm(scene / "depths" / f"{v:08d}.pfm")
        depth = np.where(gt > 0, gt + 0.5 * rng.standard_normal(gt.shape), 0).astype(np.float32)
        depth[:, :EXACT_COLUMNS] = gt[:, :EXACT_COLUMNS]
        conf = np.full(gt.shape, 0.9, np.float32)
        conf[50:60] = 0.3
        write_maps(layout, v, depth, conf)
        shutil.copy(scene / "cams" / f"{v:08d}_cam.txt", layout.cam(v))
        write_image(layout.image(v), read_image(scene / "images" / f"{v:08d}.png"))
    shutil.copy(scene / "pair.txt", layout.pair)
    (out / "config.yaml").write_text("output_dir: outputs\n")
    cfg = load_fusion_config(shipped_preset("fusion_dtu"), input_dir=str(out))
    fuse_scan(cfg, "scan1")
    return root, out, scene


def report_argv(run_dir, *extra):
    root, out, scene = run_dir
    return [str(out), "--gt", str(scene / "depths"), *extra]


@pytest.fixture(scope="module")
def report(run_dir):
    """The report folder of the fused run, with GT."""
    root, out, scene = run_dir
    assert main(report_argv(run_dir, "--out", str(root / "rep"))) == 0
    return root / "rep"


def test_one_row_per_view_and_the_tables(report):
    """Every view gets its PNG row, embedded once in the page; report.json has per-view metrics and counts."""
    pngs = sorted(p.name for p in (report / "scan1").glob("*.png"))
    assert pngs == [f"{v:08d}.png" for v in range(VIEWS)]
    page = (report / "index.html").read_text()
    assert page.count("data:image/png;base64,") == VIEWS
    summary = json.loads((report / "report.json").read_text())["scans"]["scan1"]
    assert sorted(summary["views"]) == [str(v) for v in range(VIEWS)]
    assert all(0 < v["metrics"]["mae"] < 1 for v in summary["views"].values())  # 0.5 mm noise on most pixels
    assert all(0 < v["fusion"]["kept"] <= v["fusion"]["valid"] for v in summary["views"].values())
    assert (report / MARKER).is_file()


def test_depth_colour_bar_spans_the_scans_depth_range(run_dir):
    """Each row's depth and GT colour bars run from the scan's nearest to its farthest searched depth
    (the cameras' depth lines), the same for every view."""
    root, out, scene = run_dir
    cams = [read_cam_file(out / "scan1" / "cams" / f"{v:08d}_cam.txt") for v in range(VIEWS)]
    expected = (min(c.depth_min for c in cams), max(c.depth_max for c in cams))
    assert expected[1] - expected[0] > 1.0 and len({c.depth_min for c in cams}) > 1  # views differ
    (scan,) = find_run(out, gt=str(scene / "depths")).scans
    assert scan_depth_range(scan) == pytest.approx(expected, abs=0)
    for v in (0, 3):
        row = draw_row(load_view(scan, v), scan_depth_range(scan))
        for name in ("depth", "gt"):
            bar = row.images[name].colorbar
            assert bar.ax.get_ylim() == pytest.approx(expected, rel=1e-9)
            assert (row.images[name].norm.vmin, row.images[name].norm.vmax) == pytest.approx(expected)


def test_error_panel_is_exactly_zero_where_the_prediction_is_the_gt(run_dir):
    """The error drawn is 0.0 exactly in the band where the prediction was replaced by the GT, non-zero
    (the noise) on the GT pixels elsewhere, and not drawn (NaN) where there is no GT."""
    root, out, scene = run_dir
    (scan,) = find_run(out, gt=str(scene / "depths")).scans
    data = load_view(scan, 2)
    row = draw_row(data, scan_depth_range(scan))
    gt = data.gt
    band = gt[:, :EXACT_COLUMNS] > 0
    assert band.sum() > 1000
    assert np.all(row.error[:, :EXACT_COLUMNS][band] == 0.0)
    rest = row.error[:, EXACT_COLUMNS:][gt[:, EXACT_COLUMNS:] > 0]
    assert np.mean(rest != 0.0) > 0.99
    assert np.all(np.isnan(row.error[gt == 0]))
    # What the panel shows is that array: the image's data.
    shown = np.ma.getdata(row.images["error"].get_array())
    assert np.array_equal(np.nan_to_num(shown, nan=-1), np.nan_to_num(row.error, nan=-1))


def test_kept_masks_are_fusions_own(run_dir, tmp_path):
    """The fusion record's masks are the final masks fusion writes with save_masks, pixel for pixel, and
    they add up to the PLY's points."""
    root, out, scene = run_dir
    (scan,) = find_run(out).scans
    cfg = load_fusion_config(
        shipped_preset("fusion_dtu"), ["save_masks=true", f"output={tmp_path}"], input_dir=str(out)
    )
    result = fuse_scan(cfg, "scan1")
    total = 0
    for v in range(VIEWS):
        saved = read_image(tmp_path / "scan1" / "mask" / f"{v:08d}_final.png")[..., 0] > 0
        assert np.array_equal(scan.fusion.masks[v], saved)
        total += int(scan.fusion.masks[v].sum())
    assert 0 < total == result.num_points == scan.fusion.record["num_points"]


class _Links(html.parser.HTMLParser):
    def __init__(self):
        super().__init__()
        self.links, self.tags = [], []

    def handle_starttag(self, tag, attrs):
        self.tags.append(tag)
        self.links += [v for k, v in attrs if k in ("src", "href", "srcset", "action", "data") and v]


def test_page_needs_no_network(report):
    """No http(s) URL anywhere in the page, every src/href is an embedded data: URI, no script or
    external style sheet."""
    text = (report / "index.html").read_text()
    assert re.search(r"https?:", text) is None and "//" not in re.sub(r"data:[^\"']*", "", text)
    parser = _Links()
    parser.feed(text)
    assert parser.links and all(link.startswith("data:image/png;base64,") for link in parser.links)
    assert "script" not in parser.tags and "link" not in parser.tags


def one_error_line(capsys) -> str:
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("monomvsnet-report: error: ") and "Traceback" not in err[0]
    return err[0]


def test_bad_inputs_get_one_line_errors(run_dir, tmp_path, capsys):
    """Exit 2 and one line naming the problem: a folder that is no test.py output, a missing view, a
    missing GT file, a missing folder, a view whose confidence map is missing (and no report folder left)."""
    root, out, scene = run_dir
    (tmp_path / "photos").mkdir()
    assert main([str(tmp_path / "photos")]) == 2
    assert "not a test.py output folder" in one_error_line(capsys)
    assert main(report_argv(run_dir, "--views", "1", "17", "--out", str(tmp_path / "r"))) == 2
    assert "view 17 not in" in one_error_line(capsys) and not (tmp_path / "r").exists()
    assert main([str(out), "--gt", str(tmp_path / "photos"), "--out", str(tmp_path / "r")]) == 2
    assert "GT depth of scan scan1 view 0 not found" in one_error_line(capsys)
    assert main([str(tmp_path / "nothing")]) == 2
    assert "no such folder" in one_error_line(capsys)
    broken = tmp_path / "broken"
    shutil.copytree(out / "scan1", broken / "scan1")
    (broken / "scan1" / "confidence" / "00000004.pfm").unlink()  # view 4 keeps its depth map
    assert main([str(broken), "--out", str(tmp_path / "r")]) == 2
    assert f"{broken / 'scan1' / 'confidence' / '00000004.pfm'}: No such file" in one_error_line(capsys)
    assert not (tmp_path / "r").exists()


def test_report_folder_never_replaces_a_folder_it_did_not_make(run_dir, tmp_path, capsys):
    """Default OUT_DIR/report only for a project output folder; an existing folder needs --overwrite and the
    marker: a user's folder is left as it was, the report's own is replaced."""
    root, out, scene = run_dir
    bare = tmp_path / "bare"
    shutil.copytree(out / "scan1", bare / "scan1")  # a scan folder but no config.yaml
    assert main([str(bare)]) == 2
    assert "--out" in one_error_line(capsys) and not (bare / "report").exists()
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "notes.txt").write_text("keep")
    assert main([str(out), "--views", "0", "--out", str(mine)]) == 2
    assert "never replaced" in one_error_line(capsys)
    assert main([str(out), "--views", "0", "--out", str(mine), "--overwrite"]) == 2
    assert MARKER in one_error_line(capsys) and (mine / "notes.txt").read_text() == "keep"
    assert main([str(out), "--views", "0", "1"]) == 0  # default: outputs/report
    capsys.readouterr()
    assert sorted(p.name for p in (out / "report" / "scan1").iterdir()) == ["00000000.png", "00000001.png"]
    assert main([str(out), "--views", "4", "--overwrite"]) == 0
    assert [p.name for p in (out / "report" / "scan1").iterdir()] == ["00000004.png"]
    shutil.rmtree(out / "report")
