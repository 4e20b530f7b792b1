"""Time the dynamic (or normal) fusion per reference view on synthetic depth maps.

    python scripts/benchmark_fusion.py [--height 832 --width 1152 --sources 10 --runs 5]
        [--method dynamic] [--device auto] [--threads N] [--photo-fraction 0.45] [--json out.json]

The printed ratio is against the authors' fusion (NumPy + cv2, one process, test_dtu_dypcd.py of
JianfeiJ/MonoMVSNet) at 1152x832 with 10 sources, timed on the 2-core development machine. Timed:
:func:`monomvsnet.fusion.kernel.fuse_view` plus lifting the surviving pixels to world points, with the inputs
already on the device. The scene is a slanted, gently curved surface 500-800 mm from cameras on an arc,
with 1 mm depth noise so that the masks are mixed; ``--photo-fraction`` is the share of pixels above the
confidence threshold (only those are checked; 1.0 = the worst case). Like fusion.py, it sets
OMP_WAIT_POLICY=PASSIVE unless set, and keeps freed memory for reuse (monomvsnet.utils.malloc).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import statistics
import sys
import time
from pathlib import Path

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # as fusion.py does (before torch loads)
import torch  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from monomvsnet.fusion.config import (
    FusionConfig,  # noqa: E402
    rule_for_scan,
)
from monomvsnet.fusion.kernel import fuse_view  # noqa: E402
from monomvsnet.fusion.scan import resolve_device  # noqa: E402
from monomvsnet.geometry import backproject, pixel_grid, projection_matrix  # noqa: E402
from monomvsnet.utils.process import setup_fusion_process  # noqa: E402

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


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--height", type=int, default=832)
    parser.add_argument("--width", type=int, default=1152)
    parser.add_argument("--sources", type=int, default=10)
    parser.add_argument("--runs", type=int, default=5)
    parser.add_argument("--method", default="dynamic", choices=["dynamic", "normal"])
    parser.add_argument("--device", default="auto")
    parser.add_argument("--threads", type=int, help="torch CPU threads (default: torch's choice)")
    parser.add_argument("--photo-fraction", type=float, default=0.45)
    parser.add_argument("--json", help="also write the result here")
    args = parser.parse_args()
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
