"""The built-in demo: its end-to-end run writes every output, and its scoring shows what it exists to show.

The demo's claim is that the network's fused cloud beats the median-plane baseline on the DTU protocol.
Training the network long enough for that takes minutes, so the claim's check is tested on the demo's
own scene and scoring path with the best possible "network", the ground-truth depth maps: they must beat
the baseline by a clear margin, and a wrong camera or depth maps given to the wrong views must make the
same check fail.
"""

import json
import logging
import re
import shutil

import numpy as np
import pytest

from monomvsnet.data.cams import read_cam_file, write_cam_file
from monomvsnet.data.io import read_image, read_pfm, write_image
from monomvsnet.data.outputs import ScanOutputs, write_maps
from monomvsnet.demo import (
    AFTER_TRAINING_IN_STEPS,
    SCENE_SIZE,
    SCENE_VIEWS,
    _clock,
    _Progress,
    fusion_config,
    run_demo,
    score_cloud,
    summary,
    write_plane_baseline,
)
from monomvsnet.fusion.scan import fuse_scan

pytestmark = (
    pytest.mark.slow
)  # the demo-size scene and four fusions (about 25 s of CPU); the end-to-end run more

# "A clear margin": the cloud's DTU overall is at most this fraction of the baseline's.
MARGIN = 0.5


def beats_baseline(net: dict, baseline: dict) -> bool:
    """The demo's claim: the cloud was scored and its overall is under MARGIN x the baseline's."""
    return net["overall"] is not None and net["overall"] < MARGIN * baseline["overall"]


@pytest.fixture(scope="module")
def demo_scene(tmp_path_factory, synthetic_scene, one_torch_thread):
    """The demo's scene (its size and views), with the GT-depth outputs in the inference layout and the
    median-plane baseline fused and scored from them, as the demo does."""
    root = tmp_path_factory.mktemp("demo_scene")
    rendered = synthetic_scene(
        num_views=SCENE_VIEWS, width=SCENE_SIZE[0], height=SCENE_SIZE[1], layouts=("generic", "dtu_eval")
    )
    scene = rendered / "generic"
    oracle = write_gt_outputs(scene, ScanOutputs(root / "oracle" / scene.name))
    write_plane_baseline(scene, oracle.root, root / "baseline" / scene.name)
    baseline = fuse_and_score(root / "baseline", root / "out", "baseline", rendered / "dtu_eval")
    return scene, root, oracle, baseline


def write_gt_outputs(scene, out: ScanOutputs) -> ScanOutputs:
    """What a perfect network would make inference write: GT depth, confidence 1, the scene's cameras."""
    out.make_dirs()
    for v in range(SCENE_VIEWS):
        depth = read_pfm(scene / "depths" / f"{v:08d}.pfm")
        write_maps(out, v, depth, np.ones_like(depth))
        shutil.copy(scene / "cams" / f"{v:08d}_cam.txt", out.cam(v))
        write_image(out.image(v), read_image(scene / "images" / f"{v:08d}.png"))
    shutil.copy(scene / "pair.txt", out.pair)
    return out


def fuse_and_score(input_dir, out_dir, name, gt_dir) -> dict:
    """Steps 4 and 5 of the demo for one cloud: its DTU dynamic fusion, then the DTU-protocol score."""
    out_dir.mkdir(exist_ok=True)
    cfg = fusion_config(input_dir, out_dir, f"{name}.ply")
    return score_cloud(name, fuse_scan(cfg, "generic").ply, gt_dir, seed=0)


def test_gt_depth_beats_the_baseline_by_a_clear_margin(demo_scene):
    """Exact depths through the demo's fusion and scoring: overall under MARGIN x the median planes'."""
    scene, root, oracle, baseline = demo_scene
    net = fuse_and_score(oracle.root.parent, root / "out", "oracle", scene.parent / "dtu_eval")
    assert baseline["points"] > 0 and baseline["overall"] > 0
    assert beats_baseline(net, baseline), (net, baseline)


def test_a_wrong_camera_fails_the_check(demo_scene, tmp_path):
    """The same depths with every camera shifted by 20 mm along its x axis: the check fails."""
    scene, root, oracle, baseline = demo_scene
    broken = ScanOutputs(tmp_path / "wrong_cam" / scene.name)
    shutil.copytree(oracle.root, broken.root)
    for v in range(SCENE_VIEWS):
        cam = read_cam_file(broken.cam(v))
        E = cam.extrinsic.copy()
        E[0, 3] += 20.0
        write_cam_file(
            broken.cam(v), E, cam.intrinsic, cam.depth_min, cam.depth_interval, cam.num_depth, cam.depth_max
        )
    net = fuse_and_score(broken.root.parent, tmp_path / "out", "wrong_cam", scene.parent / "dtu_eval")
    assert not beats_baseline(net, baseline), (net, baseline)


def test_depth_maps_of_the_wrong_views_fail_the_check(demo_scene, tmp_path):
    """Exact depth maps, each written for the view 8 ids away (another arc: a broken fusion input): the check
    fails."""
    scene, root, oracle, baseline = demo_scene
    broken = ScanOutputs(tmp_path / "shuffled" / scene.name)
    shutil.copytree(oracle.root, broken.root)
    for v in range(SCENE_VIEWS):
        shutil.copy(oracle.depth((v + SCENE_VIEWS // 2) % SCENE_VIEWS), broken.depth(v))
    net = fuse_and_score(broken.root.parent, tmp_path / "out", "shuffled", scene.parent / "dtu_eval")
    assert not beats_baseline(net, baseline), (net, baseline)


def test_demo_pipeline_writes_cloud_depth_and_metrics(tmp_path, caplog):
    """render -> train (3 steps) -> infer -> fuse -> DTU evaluation -> report: every output exists and is
    scored (a short run of the README's run), the report has a row per view; each stage after training says
    the expected remaining time."""
    with caplog.at_level(logging.INFO, logger="monomvsnet.demo"):
        m = run_demo(tmp_path, seed=0, steps=3)
    stage_lines = [r.getMessage() for r in caplog.records if r.getMessage().startswith(("[3/5]", "[4/5]"))]
    assert len(stage_lines) == 2 and all(
        re.search(r"elapsed \d+:\d\d, about \d+:\d\d left", t) for t in stage_lines
    )
    assert (tmp_path / "metrics.json").is_file()
    assert json.loads((tmp_path / "metrics.json").read_text())["scene"]["views"] == 16
    depth = ScanOutputs(tmp_path / "depth" / "generic")
    assert depth.view_ids() == list(range(16))
    assert all(depth.confidence_png(v).is_file() for v in range(16))
    net = m["point_cloud_mm"]["monomvsnet"]
    assert net["depth_mae_mm"] > 0 and 0 <= net["depth_err>4mm"] <= 1
    # 3 steps may leave the network's cloud empty: then it is recorded as such (null, "empty cloud"),
    # never as the 20 mm cut-off; the baseline's planes always give points.
    for name, r in m["point_cloud_mm"].items():
        if r["points"] == 0:
            assert name == "monomvsnet" and r["acc"] is None and r["note"] == "empty cloud"
            assert "empty cloud" in summary(m)
        else:
            assert 0 <= r["acc"] <= 20 and 0 <= r["comp"] <= 20
    assert "MonoMVSNet" in summary(m) and "median-depth planes" in summary(m)
    # The report: one panel row per view, each embedded in the page with the comparison with the baseline.
    report = tmp_path / "report"
    assert m["outputs"]["report"] == str(report / "index.html") and f"report: {report}" in summary(m)
    assert sorted(p.name for p in (report / "generic").iterdir()) == [f"{v:08d}.png" for v in range(16)]
    page = (report / "index.html").read_text()
    assert page.count("data:image/png;base64,") == 16 and "against the baseline" in page
    per_view = json.loads((report / "report.json").read_text())["scans"]["generic"]["views"]
    assert sorted(per_view, key=int) == [str(v) for v in range(16)]
    assert all(v["metrics"] is not None for v in per_view.values())  # the demo's scene gives the GT
    json.loads((tmp_path / "metrics.json").read_text(), parse_constant=lambda c: 1 / 0)  # strict JSON


def test_remaining_time_counts_the_stages_still_to_come():
    """After training, the remaining time is the later stages' cost in training steps times the step time."""
    progress = _Progress()
    assert "left" not in progress.line("inference")  # no step timed yet: no estimate
    progress.step_seconds = 10.0
    assert progress.line("inference").endswith(
        f"about {_clock(10.0 * sum(AFTER_TRAINING_IN_STEPS.values()))} left"
    )
    assert progress.line("evaluation").endswith(
        f"about {_clock(10.0 * AFTER_TRAINING_IN_STEPS['evaluation'])} left"
    )
    assert _clock(125.4) == "2:05"
