"""Time and peak memory of the ETH3D evaluation (``python -m monomvsnet.eval.eth3d``) on synthetic clouds
of a chosen size.

    python scripts/benchmark_eth3d.py --gt-points 10000000 --points 5000000 [--workers 1] [--json out.json] \
        [--markdown table.md]

The ground truth is a 10 x 8 x 3 m room scanned from two positions (each scan a regular grid of beam
directions over 120 x 60 degrees, half of ``--gt-points`` each, written in its scanner's frame with the
alignment in a MeshLab project); the reconstruction samples the scanned walls uniformly with 5 mm
Gaussian noise, plus 5 % outliers spread through the room. The evaluation runs as a separate process, so
its peak RSS (``ru_maxrss`` of the child) and its CPU time (user + system) are the evaluation's alone; the
load average before and after tells whether other work shared the cores. The clouds are written once into
``--work-dir`` (default: a temporary folder, removed afterwards). ``--markdown`` writes the result as a
table headed by the machine, the date and the commit (the table of ``datasets/eth3d/README.md``).
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from monomvsnet.data.ply import write_ply
from monomvsnet.eval.eth3d import write_mlp

ROOM = np.array([[-5.0, -4.0, -1.0], [5.0, 4.0, 2.0]])  # min, max corner (m)
SCANNERS = [np.array([-2.0, -1.0, 0.0]), np.array([2.5, 1.5, 0.2])]


def room_hits(origin: np.ndarray, directions: np.ndarray) -> np.ndarray:
    """Where rays from ``origin`` (inside the room) leave it: [N, 3] global points."""
    with np.errstate(divide="ignore"):
        t = np.where(directions > 0, (ROOM[1] - origin) / directions, (ROOM[0] - origin) / directions)
    return origin + directions * t.min(axis=1, keepdims=True)


def scan_directions(count: int, yaw: float) -> np.ndarray:
    """About ``count`` unit directions on a regular azimuth x elevation grid (120 x 60 degrees)."""
    az_span, el_span = np.radians(120.0), np.radians(60.0)
    step = np.sqrt(az_span * el_span / count)
    az = yaw + np.arange(-az_span / 2, az_span / 2, step)
    el = np.arange(-el_span / 2, el_span / 2, step)
    a, e = np.meshgrid(az, el)
    d = np.stack([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)], -1).reshape(-1, 3)
    return d[:count]


def make_clouds(folder: Path, gt_points: int, points: int, seed: int) -> Path:
    rng = np.random.default_rng(seed)
    names, walls = [], []
    for k, (origin, yaw) in enumerate(zip(SCANNERS, (0.3, np.pi + 0.3))):
        hits = room_hits(origin, scan_directions(gt_points // len(SCANNERS), yaw))
        names.append((f"scan{k + 1}.ply", np.block([[np.eye(3), origin[:, None]], [np.zeros((1, 3)), 1.0]])))
        write_ply(folder / names[-1][0], hits - origin)  # scanner frame: axes of the room, scanner at 0
        walls.append(hits)
    mlp = folder / "scan_alignment.mlp"
    write_mlp(mlp, names)
    walls = np.concatenate(walls)
    num_out = points // 20
    good = walls[rng.integers(0, len(walls), points - num_out)]
    good += rng.normal(scale=0.005, size=good.shape)
    out = rng.uniform(ROOM[0], ROOM[1], size=(num_out, 3))
    write_ply(folder / "reconstruction.ply", np.concatenate([good, out]))
    return mlp


def cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def commit() -> str:
    """The checkout's short commit hash, with "+changes" when tracked files differ from it."""
    repo = Path(__file__).resolve().parents[1]
    try:
        head = subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"], cwd=repo, capture_output=True, text=True, check=True
        ).stdout.strip()
        dirty = subprocess.run(["git", "diff", "--quiet", "HEAD"], cwd=repo).returncode != 0
    except (OSError, subprocess.CalledProcessError):
        return "unknown"
    return head + ("+changes" if dirty else "")


def markdown(report: dict) -> str:
    """The report as a Markdown table with its machine, date and commit above it."""
    tolerances = ", ".join(f"{t:g}" for t in report["tolerances"])
    rows = [
        f"Machine: {report['machine']}; date: {report['date']}; commit: {report['commit']}; load average "
        f"before / after: {report['load_before']} / {report['load_after']}.",
        "",
        "| GT points | reconstruction points | wall time | CPU time (user + sys) | peak RSS | workers |",
        "|---|---|---|---|---|---|",
        f"| {report['gt_points']:,} | {report['points']:,} | {report['seconds']:.1f} s | "
        f"{report['cpu_seconds']:.1f} s | {report['peak_rss_gb']:.2f} GB | {report['workers']} |",
        "",
        f"Scores at {tolerances} m: accuracy "
        + ", ".join(f"{100 * a:.2f}" for a in report["accuracy"])
        + " %; completeness "
        + ", ".join(f"{100 * c:.2f}" for c in report["completeness"])
        + " %.",
    ]
    return "\n".join(rows) + "\n"


def memory_gib() -> int:
    """Total memory of the machine, GiB (0 where /proc/meminfo is missing)."""
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemTotal:"):
                return round(int(line.split()[1]) / 2**20)
    except OSError:
        pass
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--gt-points", type=int, default=10_000_000)
    parser.add_argument("--points", type=int, default=5_000_000)
    parser.add_argument("--workers", type=int, default=1, help="KD-tree threads of the evaluation")
    parser.add_argument("--chunk", type=int, default=None, help="points per chunk (default: the CLI's)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--work-dir", type=Path, default=None, help="keep the clouds here")
    parser.add_argument("--json", type=Path, default=None)
    parser.add_argument("--markdown", type=Path, default=None, help="write the result table here")
    args = parser.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        folder = args.work_dir or Path(tmp)
        folder.mkdir(parents=True, exist_ok=True)
        start = time.perf_counter()
        mlp = make_clouds(folder, args.gt_points, args.points, args.seed)
        made = time.perf_counter() - start
        cmd = [
            sys.executable,
            "-m",
            "monomvsnet.eval.eth3d",
            "--reconstruction",
            str(folder / "reconstruction.ply"),
            "--gt",
            str(mlp),
            "--json",
            str(folder / "result.json"),
            "--workers",
            str(args.workers),
        ]
        if args.chunk:
            cmd += ["--chunk", str(args.chunk)]
        load_before = [round(x, 2) for x in os.getloadavg()]
        start = time.perf_counter()
        subprocess.run(cmd, check=True)
        seconds = time.perf_counter() - start
        load_after = [round(x, 2) for x in os.getloadavg()]
        usage = resource.getrusage(resource.RUSAGE_CHILDREN)
        result = json.loads((folder / "result.json").read_text())
    report = {
        "gt_points": result["num_gt_points"],
        "points": result["num_points"],
        "seconds": round(seconds, 2),
        "cpu_seconds": round(usage.ru_utime + usage.ru_stime, 2),
        "peak_rss_gb": round(usage.ru_maxrss * 1024 / 1e9, 3),
        "clouds_seconds": round(made, 2),
        "workers": args.workers,
        "machine": f"{cpu_model()}, {os.cpu_count()} logical cores, {memory_gib()} GiB, {platform.system()}",
        "load_before": load_before,
        "load_after": load_after,
        "date": datetime.date.today().isoformat(),
        "commit": commit(),
        "tolerances": result["tolerances"],
        "accuracy": result["accuracy"],
        "completeness": result["completeness"],
    }
    text = json.dumps(report, indent=1)
    sys.stdout.write(text + "\n")
    if args.json:
        args.json.write_text(text + "\n")
    if args.markdown:
        args.markdown.write_text(markdown(report))
    return 0


if __name__ == "__main__":
    sys.exit(main())
