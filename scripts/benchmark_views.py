"""Peak memory and time per reference view against the number of views: scripts/benchmark.py once per view
count, each in a process of its own (a peak RSS is a process's), one after the other.

    python scripts/benchmark_views.py --views 5,11,21 --height 832 --width 1152 --runs 1 --warmup 0

Every argument other than ``--views`` and ``--json`` goes to benchmark.py as is (``--stream-sources``:
the streamed sources of ``compute.stream_sources``). Prints one row per view
count (peak memory, seconds per view) and, between the first and the last count, the slope per extra
view and the ratio of the peaks; ``--json`` writes the rows and the slopes.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

HERE = Path(__file__).resolve().parent


def run_benchmark(views: int, extra: list[str]) -> dict:
    """benchmark.py with ``--views views`` in a child process; its JSON result."""
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "result.json"
        cmd = [sys.executable, str(HERE / "benchmark.py"), "--views", str(views), *extra, "--json", str(out)]
        subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL)
        return json.loads(out.read_text())


def summarise(rows: list[dict]) -> dict:
    """Slopes per extra view and the peak ratio between the first and the last row (by views)."""
    first, last = min(rows, key=lambda r: r["views"]), max(rows, key=lambda r: r["views"])
    extra = last["views"] - first["views"]
    return {
        "views": [r["views"] for r in rows],
        "peak_memory_gb_per_extra_view": (last["peak_memory_gb"] - first["peak_memory_gb"]) / extra,
        "seconds_per_extra_view": (last["seconds_per_view_median"] - first["seconds_per_view_median"])
        / extra,
        "peak_ratio_last_to_first": last["peak_memory_gb"] / first["peak_memory_gb"],
    }


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--views", default="5,11,21", help="comma-separated view counts (at least two)")
    p.add_argument("--json", type=Path, default=None)
    args, extra = p.parse_known_args(argv)
    counts = sorted({int(v) for v in args.views.split(",")})
    if len(counts) < 2 or counts[0] < 2:
        p.error(f"--views {args.views}: need two or more view counts of at least 2")
    rows = [run_benchmark(v, extra) for v in counts]
    result = {"rows": rows, **summarise(rows)}
    machine = ", ".join(f"{k} {v}" for k, v in rows[0]["machine"].items())
    streamed = ", sources streamed" if rows[0].get("streamed") else ""
    kind = rows[0]["peak_memory_kind"] + streamed
    print(f"{'views':>5}  {'peak GB':>8}  {'s/view':>7}  ({kind}; {machine})")
    for r in rows:
        print(f"{r['views']:>5}  {r['peak_memory_gb']:>8.3f}  {r['seconds_per_view_median']:>7.2f}")
    print(
        f"per extra view: {result['peak_memory_gb_per_extra_view']:.4f} GB, "
        f"{result['seconds_per_extra_view']:.3f} s; peak {counts[-1]} / {counts[0]} views: "
        f"{result['peak_ratio_last_to_first']:.2f}x"
    )
    if args.json:
        args.json.write_text(json.dumps(result, indent=2))
    return result


if __name__ == "__main__":
    main()
