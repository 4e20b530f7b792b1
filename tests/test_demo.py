"""The built-in demo runs every stage and writes its outputs (a short run; the README run uses 200 steps)."""

import json

from monomvsnet.demo import run_demo, summary


def test_demo_pipeline_writes_cloud_depth_and_metrics(tmp_path):
    """render -> train (3 steps) -> infer -> fuse -> DTU evaluation: every output exists and is scored."""
    m = run_demo(tmp_path, seed=0, steps=3)
    assert (tmp_path / "metrics.json").is_file()
    assert json.loads((tmp_path / "metrics.json").read_text())["scene"]["views"] == 16
    assert len(list((tmp_path / "depth" / "generic" / "depth_est").glob("*.pfm"))) == 16
    assert len(list((tmp_path / "depth" / "generic" / "confidence").glob("*.png"))) == 16
    net = m["point_cloud_mm"]["monomvsnet"]
    assert net["depth_mae_mm"] > 0 and 0 <= net["depth_err>4mm"] <= 1
    for r in m["point_cloud_mm"].values():
        assert 0 <= r["acc"] <= 20 and 0 <= r["comp"] <= 20
    assert "MonoMVSNet" in summary(m) and "median-depth planes" in summary(m)
