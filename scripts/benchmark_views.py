"""Peak memory and time per reference view against the number of views: scripts/benchmark.py once per view
count, each in a process of its own (a peak RSS is a process's), one after the other.

    python scripts/benchmark_views.py --views 5,11,21 --height 832 --width 1152 --runs 1 --warmup 0

Every argument other than ``--views``, ``--base``, ``--rounds``, ``--table`` and ``--json`` goes to
benchmark.py as is (``--stream-sources``: the streamed sources of ``compute.stream_sources``). Prints one
row per view count (peak memory, seconds per view) and, between the first and the last count, the slope
per extra view and the ratio of the peaks; ``--json`` writes the rows and the slopes.

``--base REV`` also runs the benchmark.py of git revision ``REV`` of this repository (its files extracted
to a temporary folder, run with this Python), alternating with this checkout view count by view count,
``--rounds`` times, and prints the ratio of the time per extra view (this checkout / the base).
``--table`` prints the result as the Markdown table of docs/many-views.md, with the machine, the date
and the commit in its header; ``--table FILE`` prints the table of an earlier ``--json`` result and stops.
"""

from __future__ import annotations

import argparse
import datetime
import json
import subprocess
import sys
import tarfile
import tempfile
from pathlib import Path

HERE = Path(__file__).resolve().parent
REPO = HERE.parent
THIS = "this checkout"


def run_benchmark(views: int, extra: list[str], code: Path | None = None) -> dict:
    """benchmark.py (of ``code``, default this checkout) with ``--views views`` in a child process; its
    JSON result."""
    script = (code or REPO) / "scripts" / "benchmark.py"
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "result.json"
        cmd = [sys.executable, str(script), "--views", str(views), *extra, "--json", str(out)]
        subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL)
        return json.loads(out.read_text())


def checkout_of(rev: str, into: Path) -> Path:
    """The files of git revision ``rev`` of this repository, extracted under ``into``."""
    into.mkdir(parents=True, exist_ok=True)
    tar = into / "base.tar"
    subprocess.run(["git", "-C", str(REPO), "archive", "-o", str(tar), rev], check=True)
    with tarfile.open(tar) as f:
        f.extractall(into / "base", filter="data")
    tar.unlink()
    return into / "base"


def commit_of(rev: str = "HEAD") -> str:
    """The short commit of ``rev`` (with ``+`` when this checkout has uncommitted changes), or ``?``."""
    try:
        run = lambda *a: subprocess.run(["git", "-C", str(REPO), *a], capture_output=True, text=True)  # noqa: E731
        commit = run("rev-parse", "--short", rev).stdout.strip() or "?"
        dirty = rev == "HEAD" and run("status", "--porcelain", "--untracked-files=no").stdout.strip()
        return commit + ("+" if dirty else "")
    except OSError:
        return "?"


def summarise(rows: list[dict]) -> dict:
    """Slopes per extra view and the peak ratio between the first and the last row (by views)."""
    first, last = min(rows, key=lambda r: r["views"]), max(rows, key=lambda r: r["views"])
    extra = last["views"] - first["views"]

    def slope(key: str) -> float | None:
        if key not in first or key not in last:
            return None
        return (last[key] - first[key]) / extra

    return {
        "views": [r["views"] for r in rows],
        "peak_memory_gb_per_extra_view": slope("peak_memory_gb"),
        "seconds_per_extra_view": slope("seconds_per_view_median"),
        "cpu_seconds_per_extra_view": slope("cpu_seconds_per_view_median"),
        "peak_ratio_last_to_first": last["peak_memory_gb"] / first["peak_memory_gb"],
    }


def describe(row: dict) -> tuple[str, str]:
    """The machine and the kind of peak memory of one benchmark.py result, as the printouts name them."""
    machine = ", ".join(f"{k} {v}" for k, v in row["machine"].items())
    return machine, row["peak_memory_kind"] + (", sources streamed" if row.get("streamed") else "")


def markdown_table(result: dict) -> str:
    """The rounds of each side as the Markdown table of docs/many-views.md; the header names the machine,
    the date, the commits and the benchmark.py arguments. Peaks in GiB (benchmark.py's ``peak_memory_gb``)."""
    first = result["runs"][0]["rows"][0]
    machine, kind = describe(first)
    lo, hi = min(result["views"]), max(result["views"])
    lines = [
        f"Measured {result['date']} on {machine}; torch {first.get('torch', '?')}; {THIS} "
        f"{result['commit']}{''.join(f', {s}' for s in result['sides'] if s != THIS)}; benchmark.py "
        f"`{' '.join(result['arguments'])}`; peak: {kind}.",
        "",
        f"| code | round | peak GiB, {lo} / {hi} views | GiB per extra view | {hi} / {lo} views "
        f"| s per view, {lo} / {hi} views | s per extra view | CPU s per extra view | load before |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for run in result["runs"]:
        rows = sorted(run["rows"], key=lambda r: r["views"])
        a, b, s = rows[0], rows[-1], run["summary"]
        cpu = s["cpu_seconds_per_extra_view"]
        load = "/".join(f"{r.get('load_average_before', ['?'])[0]}" for r in rows)
        lines.append(
            f"| {run['side']} | {run['round'] + 1} | {a['peak_memory_gb']:.3f} / {b['peak_memory_gb']:.3f} "
            f"| {s['peak_memory_gb_per_extra_view']:.4f} | {s['peak_ratio_last_to_first']:.2f}x "
            f"| {a['seconds_per_view_median']:.2f} / {b['seconds_per_view_median']:.2f} "
            f"| {s['seconds_per_extra_view']:.3f} | {'' if cpu is None else f'{cpu:.2f}'} | {load} |"
        )
    lines += [""] + ratio_lines(result)
    return "\n".join(lines).rstrip()


def ratio_lines(result: dict) -> list[str]:
    """One line per base: the seconds per extra view of this checkout over the base's, per round."""
    return [
        f"Seconds per extra view, {THIS} / {side}, per round: " + ", ".join(f"{x:.2f}x" for x in ratios)
        for side, ratios in result.get("time_ratio_to_base", {}).items()
    ]


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--views", default="5,11,21", help="comma-separated view counts (at least two)")
    p.add_argument(
        "--base", action="append", default=[], help="also run benchmark.py of this git revision, alternating"
    )
    p.add_argument("--rounds", type=int, default=1, help="sweeps per side (default 1)")
    p.add_argument("--table", nargs="?", const="", help="print the Markdown table (of this earlier --json)")
    p.add_argument("--json", type=Path, default=None)
    args, extra = p.parse_known_args(argv)
    if args.table:
        result = json.loads(Path(args.table).read_text())
        print(markdown_table(result))
        return result
    counts = sorted({int(v) for v in args.views.split(",")})
    if len(counts) < 2 or counts[0] < 2:
        p.error(f"--views {args.views}: need two or more view counts of at least 2")
    if args.rounds < 1:
        p.error(f"--rounds {args.rounds}: need at least 1")
    runs = []
    with tempfile.TemporaryDirectory() as tmp:
        sides = {THIS: None}
        for i, rev in enumerate(args.base):
            sides[f"base {commit_of(rev)}"] = checkout_of(rev, Path(tmp) / str(i))
        for r in range(args.rounds):
            rows = {side: [] for side in sides}
            for v in counts:
                for side, code in sides.items():  # alternating: every side at this view count, then the next
                    rows[side].append(run_benchmark(v, extra, code))
            runs += [
                {"side": side, "round": r, "rows": rows[side], "summary": summarise(rows[side])}
                for side in sides
            ]
    ours = runs[0]
    result = {"rows": ours["rows"], **ours["summary"], "runs": runs, "sides": list(sides)}
    result.update(date=datetime.date.today().isoformat(), commit=commit_of(), arguments=extra)
    per_view = {(run["round"], run["side"]): run["summary"]["seconds_per_extra_view"] for run in runs}
    result["time_ratio_to_base"] = {
        side: [per_view[r, THIS] / per_view[r, side] for r in range(args.rounds)]
        for side in sides
        if side != THIS
    }
    machine, kind = describe(ours["rows"][0])
    for run in runs:
        print(f"{run['side']}, round {run['round'] + 1}")
        print(f"{'views':>5}  {'peak GiB':>8}  {'s/view':>7}  ({kind}; {machine})")
        for r in run["rows"]:
            print(f"{r['views']:>5}  {r['peak_memory_gb']:>8.3f}  {r['seconds_per_view_median']:>7.2f}")
        s = run["summary"]
        print(
            f"per extra view: {s['peak_memory_gb_per_extra_view']:.4f} GiB, "
            f"{s['seconds_per_extra_view']:.3f} s; peak {counts[-1]} / {counts[0]} views: "
            f"{s['peak_ratio_last_to_first']:.2f}x"
        )
    for line in ratio_lines(result):
        print(line)
    if args.table is not None:
        print(markdown_table(result))
    if args.json:
        args.json.write_text(json.dumps(result, indent=2))
    return result


if __name__ == "__main__":
    main()
