"""Time the dynamic (or normal) fusion per reference view on synthetic depth maps; with ``--views``, the
peak memory and time of fusing whole synthetic scans of that many views.

    python scripts/benchmark_fusion.py [--height 832 --width 1152 --sources 10 --runs 5]
        [--method dynamic] [--device auto] [--threads N] [--photo-fraction 0.45] [--json out.json]
    python scripts/benchmark_fusion.py --views 50,150,300 --height 1024 --width 1920 --sources 10
        [--base REV] [--config fusion_tnt] [--photo-fraction 0.15] [--work DIR] [--json out.json]

The printed ratio is against the authors' fusion (NumPy + cv2, one process, test_dtu_dypcd.py of
JianfeiJ/MonoMVSNet) at 1152x832 with 10 sources, timed on the 2-core development machine. Timed:
:func:`monomvsnet.fusion.kernel.fuse_view` plus lifting the surviving pixels to world points, with the inputs
already on the device. The scene is a slanted, gently curved surface 500-800 mm from cameras on an arc,
with 1 mm depth noise so that the masks are mixed; ``--photo-fraction`` is the share of pixels above the
confidence threshold (only those are checked; 1.0 = the worst case). Like fusion.py, it sets
OMP_WAIT_POLICY=PASSIVE unless set, and keeps freed memory for reuse (monomvsnet.utils.malloc).

``--views``: one synthetic inference output folder (the layout of :mod:`monomvsnet.data.outputs`) of
the largest count is written under ``--work`` (default: a temporary folder, removed afterwards): cameras
10 mm apart on a line, 650 mm in front of a slanted, curved surface, each view's depth exact plus 0.5 mm
noise, confidence above the threshold on ``--photo-fraction`` of the pixels; view v's sources are the
``--sources`` views nearest in number. For each count a pair file of its first views is written, and
``fusion.py --config CONFIG`` of this checkout fuses them in a child process, on the CPU; ``--base REV``
also runs fusion.py of that git revision (``git archive``), alternating which side goes first, and
compares the PLYs byte for byte. Each row: the child's peak RSS (``ru_maxrss``), its wall time, the points;
then per side the rise of the peak per extra view between the smallest and the largest count, and a
Markdown table of the rows.
"""

from __future__ import annotations

import argparse
import filecmp
import json
import math
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # as fusion.py does (before torch loads)
import torch  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
import numpy as np  # noqa: E402

from monomvsnet.data.outputs import ScanOutputs, write_view  # noqa: E402
from monomvsnet.data.pairs import write_pair_file  # noqa: E402
from monomvsnet.fusion.config import FusionConfig, rule_for_scan  # noqa: E402
from monomvsnet.fusion.kernel import fuse_view  # noqa: E402
from monomvsnet.fusion.scan import resolve_device  # noqa: E402
from monomvsnet.geometry import backproject, pixel_grid, projection_matrix  # noqa: E402
from monomvsnet.utils.process import setup_fusion_process  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
from benchmark_views import checkout_of  # noqa: E402  (a revision's files, for --base)

# The authors' fusion of one such view (10 sources, 1152x832) on the 2-core development machine.
REFERENCE_SECONDS = 2.4


def synthetic_views(height: int, width: int, num_views: int, seed: int = 0):
    """K [3, 3], E [V, 4, 4] (float64) and noisy depth maps [V, H, W] (float32) of a curved surface."""
    f = 1.2 * width
    K = torch.tensor([[f, 0, (width - 1) / 2], [0, f, (height - 1) / 2], [0, 0, 1.0]], dtype=torch.float64)
    E = torch.eye(4, dtype=torch.float64).repeat(num_views, 1, 1)
    for v in range(num_views):
        a = 0.05 * (v - (num_views - 1) / 2)
        E[v, :3, :3] = torch.tensor(
            [[math.cos(a), 0, -math.sin(a)], [0, 1, 0], [math.sin(a), 0, math.cos(a)]], dtype=torch.float64
        )
        E[v, :3, 3] = torch.tensor([0.0, 0.0, 650.0], dtype=torch.float64)
    R, t = E[:, :3, :3], E[:, :3, 3:]
    rays = R.transpose(1, 2) @ (torch.inverse(K) @ pixel_grid(height, width, dtype=torch.float64))  # V,3,HW
    centre = -(R.transpose(1, 2) @ t)  # V,3,1
    # Surface z = 0.15 x + 2e-4 (x^2 + y^2); rays have camera z = 1, so the ray parameter is the depth.
    a2 = 2e-4
    (x0, y0, z0), (dx, dy, dz) = centre.unbind(1), rays.unbind(1)
    qa = a2 * (dx * dx + dy * dy)
    qb = 0.15 * dx + 2 * a2 * (x0 * dx + y0 * dy) - dz
    qc = 0.15 * x0 + a2 * (x0 * x0 + y0 * y0) - z0
    depth = 2 * qc / (-qb + (qb * qb - 4 * qa * qc).clamp_min(0).sqrt())  # the near root, stably
    g = torch.Generator().manual_seed(seed)
    depth = depth.view(num_views, height, width) + torch.randn(
        num_views, height, width, generator=g, dtype=torch.float64
    )
    return K, E, depth.float()


def benchmark_fusion(
    height: int = 832,
    width: int = 1152,
    num_sources: int = 10,
    runs: int = 5,
    device: str = "auto",
    method: str = "dynamic",
    photo_fraction: float = 0.45,
    seed: int = 0,
) -> dict:
    """Median seconds per reference view (after one warm-up run) and the setting.

    Measured under the process's malloc policy: :func:`main` sets fusion.py's
    (:func:`monomvsnet.utils.malloc.keep_freed_memory`).
    """
    dev = resolve_device(device)
    K, E, depth = synthetic_views(height, width, num_sources + 1, seed)
    P = projection_matrix(K.expand(len(E), 3, 3), E)
    rule = rule_for_scan(FusionConfig(method=method), "")
    g = torch.Generator().manual_seed(seed + 1)
    # Confidence above rule.conf on photo_fraction of the pixels, above conf_override on none.
    high = torch.rand(height, width, generator=g) < photo_fraction
    conf = torch.where(high, torch.tensor((rule.conf + 1.0) / 2), torch.tensor(rule.conf / 2))
    if rule.conf_override is not None:
        conf = conf.clamp_max(rule.conf_override)
    ref, src, conf = depth[0].to(dev), depth[1:].to(dev), conf.to(dev)
    times = []
    for _ in range(runs + 1):
        if dev.type == "cuda":
            torch.cuda.synchronize(dev)
        start = time.perf_counter()
        with torch.no_grad():
            out = fuse_view(ref, conf, P[0].to(dev), src, P[1:], rule, source_chunk=num_sources)
            world = backproject(out["depth"][None], K[None].to(dev), E[:1].to(dev))[0]
            points = world[out["final"]].float().cpu()
        if dev.type == "cuda":
            torch.cuda.synchronize(dev)
        times.append(time.perf_counter() - start)
    return {
        "seconds_per_view": statistics.median(times[1:]),
        "all_seconds": times[1:],
        "height": height,
        "width": width,
        "num_sources": num_sources,
        "method": method,
        "photo_fraction": photo_fraction,
        "device": str(dev),
        "threads": torch.get_num_threads(),
        "final_fraction": float(out["final"].float().mean()),
        "points": len(points),
    }


# ----------------------------------------------------------------------------------------------------
# Whole scans (--views)

SCENE = "Synthetic"  # the scan folder; not in fusion_tnt.yaml's table, so its dynamic: section applies


def scan_camera(view: int, height: int, width: int) -> tuple[np.ndarray, np.ndarray]:
    """K [3, 3] and E [4, 4] (float64) of view ``view``: 10 mm steps along x, a small yaw that varies."""
    f = 1.2 * width
    K = np.array([[f, 0, (width - 1) / 2], [0, f, (height - 1) / 2], [0, 0, 1.0]])
    a = 0.03 * math.sin(0.7 * view)
    R = np.array([[math.cos(a), 0, -math.sin(a)], [0, 1, 0], [math.sin(a), 0, math.cos(a)]])
    centre = np.array([10.0 * view, 0.0, 0.15 * 10.0 * view - 650.0])
    E = np.eye(4)
    E[:3, :3], E[:3, 3] = R, -R @ centre
    return K, E


def scan_depth(K: np.ndarray, E: np.ndarray, height: int, width: int, rng: np.random.Generator) -> np.ndarray:
    """[H, W] float32 depth of the surface z = 0.15 x + 2e-4 y^2 seen by (K, E), plus N(0, 0.5) mm."""
    R, t = torch.from_numpy(E[:3, :3]), torch.from_numpy(E[:3, 3:])
    rays = R.T @ (torch.inverse(torch.from_numpy(K)) @ pixel_grid(height, width, dtype=torch.float64))  # 3,HW
    (x0, y0, z0), (dx, dy, dz) = (-(R.T @ t)).view(3), rays.unbind(0)
    a2 = 2e-4  # rays have camera z = 1, so the ray parameter is the depth
    qa = a2 * dy * dy
    qb = 0.15 * dx + 2 * a2 * y0 * dy - dz
    qc = 0.15 * x0 + a2 * y0 * y0 - z0
    depth = 2 * qc / (-qb + (qb * qb - 4 * qa * qc).clamp_min(0).sqrt())  # the near root, stably
    noise = rng.normal(0.0, 0.5, (height, width))
    return (depth.view(height, width).numpy() + noise).astype(np.float32)


def write_synthetic_scan(root: Path, num_views: int, height: int, width: int, photo_fraction: float) -> Path:
    """The inference outputs of a ``num_views`` scan under ``root/SCENE`` (module docstring)."""
    scan = ScanOutputs(root / SCENE)
    scan.make_dirs()
    v_grid, u_grid = np.mgrid[0:height, 0:width]
    for v in range(num_views):
        rng = np.random.default_rng(v)
        K, E = scan_camera(v, height, width)
        depth = scan_depth(K, E, height, width, rng)
        # Above any preset's threshold (at most 0.6) on photo_fraction of the pixels, below it elsewhere.
        confidence = np.where(rng.random((height, width)) < photo_fraction, 0.9, 0.1).astype(np.float32)
        image = np.stack([(u_grid + 7 * v) % 256, (v_grid * 2) % 256, (u_grid + v_grid) % 256], -1)
        write_view(scan, v, depth, confidence, image.astype(np.uint8), K, E, (400.0, 900.0), png=False)
    return scan.root


def write_scan_pairs(pair_dir: Path, num_views: int, sources: int) -> None:
    """``pair_dir/SCENE/pair.txt``: each of the first ``num_views`` views, with its ``sources`` nearest in
    number as sources."""
    pairs = []
    for ref in range(num_views):
        near = sorted((v for v in range(num_views) if v != ref), key=lambda v: (abs(v - ref), v))
        pairs.append((ref, near[:sources]))
    (pair_dir / SCENE).mkdir(parents=True, exist_ok=True)
    write_pair_file(pair_dir / SCENE / "pair.txt", pairs)


def fuse_in_child(code: Path, config: str, inputs: Path, pair_dir: Path, output: Path, threads: int) -> dict:
    """``code/fusion.py`` on the synthetic scan in a child process: its peak RSS (ru_maxrss), wall time
    and stdout."""
    cmd = [sys.executable, str(code / "fusion.py"), "--config", config, "--input", str(inputs)]
    cmd += [f"pair_dir={pair_dir}", f"output={output}", "device=cpu"]
    env = {**os.environ, "OMP_NUM_THREADS": str(threads), "PYTHONPATH": str(code)}
    start = time.perf_counter()
    child = subprocess.Popen(
        cmd, cwd=code, env=env, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True
    )
    stdout = child.stdout.read()
    _, status, usage = os.wait4(child.pid, 0)
    seconds = time.perf_counter() - start
    child.returncode = os.waitstatus_to_exitcode(status)
    if child.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} exited with {child.returncode}")
    return {"peak_rss_gb": usage.ru_maxrss * 1024 / 1e9, "seconds": seconds, "stdout": stdout.strip()}


def benchmark_scans(args: argparse.Namespace) -> dict:
    """The ``--views`` sweep (module docstring): rows per count and side, slopes per side."""
    counts = sorted({int(v) for v in args.views.split(",")})
    with tempfile.TemporaryDirectory(dir=args.work) as tmp:
        work = Path(tmp)
        inputs = work / "outputs"
        start = time.perf_counter()
        write_synthetic_scan(inputs, counts[-1], args.height, args.width, args.photo_fraction)
        written = time.perf_counter() - start
        sides = {"this checkout": REPO}
        if args.base:
            sides[f"base {args.base}"] = checkout_of(args.base, work)
        rows = []
        for i, n in enumerate(counts):
            pair_dir = work / f"pairs_{n}"
            write_scan_pairs(pair_dir, n, args.sources)
            order = list(sides) if i % 2 == 0 else list(sides)[::-1]
            plys = {}
            for side in order:
                output = work / f"fused_{len(plys)}"
                run = fuse_in_child(sides[side], args.config, inputs, pair_dir, output, args.threads)
                # fusion.py's line: "{scan}: {points} points, {views} views, {seconds} s -> {ply}"
                line = run["stdout"].splitlines()[-1]
                plys[side] = Path(line.split(" -> ", 1)[1])
                points = int(line.split(": ", 1)[1].split()[0])
                fusion_seconds = float(line.split(" views, ", 1)[1].split(" s -> ")[0])
                rows.append(
                    {"side": side, "views": n, "points": points, "fusion_seconds": fusion_seconds, **run}
                )
                print(
                    f"{side}: {n} views, {points} points, peak RSS {run['peak_rss_gb']:.3f} GB, "
                    f"{run['seconds']:.1f} s",
                    flush=True,
                )
            if len(plys) == 2:
                same = filecmp.cmp(*plys.values(), shallow=False)
                for row in rows[-2:]:
                    row["ply_equal_to_other_side"] = same
            for k in range(len(plys)):
                shutil.rmtree(work / f"fused_{k}")
    slopes = {}
    for side in sides:
        mine = [r for r in rows if r["side"] == side]
        first, last = mine[0], mine[-1]
        if last["views"] > first["views"]:
            slopes[side] = (last["peak_rss_gb"] - first["peak_rss_gb"]) / (last["views"] - first["views"])
    return {
        "rows": rows,
        "peak_rss_gb_per_extra_view": slopes,
        "setting": {
            "height": args.height, "width": args.width, "sources": args.sources, "config": args.config,
            "photo_fraction": args.photo_fraction, "threads": args.threads, "seconds_to_write_scan": written,
        },
    }  # fmt: skip


def markdown_table(result: dict) -> str:
    """The rows as a Markdown table (what docs/many-views.md shows); the rise of the peak is from the
    same side's previous row."""
    lines = [
        "| code | views | points | peak RSS | rise per extra view | fusion time | s per view | PLY equal |",
        "|---|---|---|---|---|---|---|---|",
    ]
    previous: dict[str, dict] = {}
    for r in sorted(result["rows"], key=lambda r: (r["side"] != "this checkout", r["side"], r["views"])):
        before = previous.get(r["side"])
        previous[r["side"]] = r
        rise = (
            f"{(r['peak_rss_gb'] - before['peak_rss_gb']) / (r['views'] - before['views']) * 1000:.2f} MB"
            if before
            else ""
        )
        equal = {True: "yes", False: "NO", None: ""}[r.get("ply_equal_to_other_side")]
        lines.append(
            f"| {r['side']} | {r['views']} | {r['points'] / 1e6:.1f} M | {r['peak_rss_gb']:.2f} GB | "
            f"{rise} | {r['fusion_seconds']:.0f} s | {r['fusion_seconds'] / r['views']:.2f} | {equal} |"
        )
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--height", type=int, default=832)
    parser.add_argument("--width", type=int, default=1152)
    parser.add_argument("--sources", type=int, default=10)
    parser.add_argument("--runs", type=int, default=5)
    parser.add_argument("--method", default="dynamic", choices=["dynamic", "normal"])
    parser.add_argument("--device", default="auto")
    parser.add_argument("--threads", type=int, help="torch CPU threads (default: torch's choice)")
    parser.add_argument("--photo-fraction", type=float, default=None, help="default 0.45 (--views: 0.15)")
    parser.add_argument("--json", help="also write the result here")
    scans = parser.add_argument_group("whole scans")
    scans.add_argument("--views", help="comma-separated view counts: fuse synthetic scans of each")
    scans.add_argument("--base", help="also fuse with fusion.py of this git revision, alternating")
    scans.add_argument("--config", default="fusion_tnt", help="fusion.py's --config (default fusion_tnt)")
    scans.add_argument("--work", help="folder for the scan's files (default: the system's temporary folder)")
    scans.add_argument("--table", help="print the Markdown table of this earlier --json result and stop")
    args = parser.parse_args()
    if args.table:
        print(markdown_table(json.loads(Path(args.table).read_text())))
        return
    if args.views:
        args.photo_fraction = 0.15 if args.photo_fraction is None else args.photo_fraction
        args.threads = args.threads or torch.get_num_threads()
        result = benchmark_scans(args)
        for side, slope in result["peak_rss_gb_per_extra_view"].items():
            print(f"{side}: peak RSS {slope * 1000:+.2f} MB per extra view")
        print(markdown_table(result))
        if args.json:
            Path(args.json).write_text(json.dumps(result, indent=2))
        return
    args.photo_fraction = 0.45 if args.photo_fraction is None else args.photo_fraction
    setup_fusion_process()  # as fusion.py does
    if args.threads:
        torch.set_num_threads(args.threads)
    result = benchmark_fusion(
        args.height, args.width, args.sources, args.runs, args.device, args.method, args.photo_fraction
    )
    print(
        f"{args.method} fusion {args.width}x{args.height}, {args.sources} sources, {result['device']} "
        f"({result['threads']} threads), photo fraction {args.photo_fraction}: "
        f"{result['seconds_per_view']:.3f} s per reference view (runs: "
        + ", ".join(f"{t:.3f}" for t in result["all_seconds"])
        + f"); reference {REFERENCE_SECONDS} s -> {REFERENCE_SECONDS / result['seconds_per_view']:.1f}x"
    )
    if args.json:
        Path(args.json).write_text(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
