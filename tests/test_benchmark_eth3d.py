"""scripts/benchmark_eth3d.py end to end on small clouds: the measured fields, the JSON, the table."""

import json
from pathlib import Path

import pytest

pytestmark = pytest.mark.slow  # end to end (the evaluation runs as a child process)

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture()
def bench_eth3d(monkeypatch):
    monkeypatch.syspath_prepend(str(REPO / "scripts"))
    import benchmark_eth3d

    return benchmark_eth3d


def test_room_scans_hit_the_walls(bench_eth3d):
    """Every scan point lies on a wall of the room box (one coordinate at the box's min or max)."""
    for origin, yaw in zip(bench_eth3d.SCANNERS, (0.3, 3.4)):
        hits = bench_eth3d.room_hits(origin, bench_eth3d.scan_directions(5000, yaw))
        assert len(hits) == 5000
        on_wall = (abs(hits - bench_eth3d.ROOM[0]) < 1e-9) | (abs(hits - bench_eth3d.ROOM[1]) < 1e-9)
        assert on_wall.any(axis=1).all()


def test_benchmark_reports_time_memory_and_scores(bench_eth3d, tmp_path):
    """A 20 k-point GT and a 10 k-point reconstruction: the counts asked for, positive wall and CPU time and
    peak RSS, the scores of the evaluation's own JSON (complete at 0.5 m: the reconstruction is GT points
    drawn at random with 5 mm noise, which leaves no GT point 0.5 m from it; below 100 % accurate: 5 % of
    its points are outliers spread through the room), and the Markdown table with the machine, the date and
    the commit above the numbers."""
    out, table = tmp_path / "bench.json", tmp_path / "bench.md"
    argv = ["--gt-points", "20000", "--points", "10000", "--work-dir", str(tmp_path / "clouds")]
    assert bench_eth3d.main([*argv, "--json", str(out), "--markdown", str(table)]) == 0
    report = json.loads(out.read_text())
    evaluation = json.loads((tmp_path / "clouds" / "result.json").read_text())
    assert report["gt_points"] == 20000 and report["points"] == 10000
    assert report["seconds"] > 0 and report["cpu_seconds"] > 0 and report["peak_rss_gb"] > 0.01
    assert (
        report["accuracy"] == evaluation["accuracy"] and report["completeness"] == evaluation["completeness"]
    )
    assert report["completeness"][-1] == 1.0
    assert 0.8 < report["accuracy"][-1] < 1.0
    assert report["accuracy"] == sorted(report["accuracy"])  # nested tolerances
    assert len(report["load_before"]) == len(report["load_after"]) == 3
    text = table.read_text()
    assert text.startswith(
        f"Machine: {report['machine']}; date: {report['date']}; commit: {report['commit']};"
    )
    assert "| 20,000 | 10,000 |" in text and f"{report['peak_rss_gb']:.2f} GB" in text
