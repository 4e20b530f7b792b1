"""The built-in demo runs every stage and writes its outputs (a short run; the README run uses 200 steps)."""

import json

import pytest

from monomvsnet.demo import run_demo, summary

pytestmark = pytest.mark.slow  # end to end; `pytest -m 'not slow'` skips it


def test_demo_pipeline_writes_cloud_depth_and_metrics(tmp_path):
    """render -> train (3 steps) -> infer -> fuse -> DTU evaluation: every output exists and is scored."""
    m = run_demo(tmp_path, seed=0, steps=3)
    assert (tmp_path / "metrics.json").is_file()
    assert json.loads((tmp_path / "metrics.json").read_text())["scene"]["views"] == 16
    assert len(list((tmp_path / "depth" / "generic" / "depth_est").glob("*.pfm"))) == 16
    assert len(list((tmp_path / "depth" / "generic" / "confidence").glob("*.png"))) == 16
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
    json.loads((tmp_path / "metrics.json").read_text(), parse_constant=lambda c: 1 / 0)  # strict JSON
