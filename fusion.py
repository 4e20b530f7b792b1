"""Fuse the depth maps written by test.py into one point cloud per scan (re-runnable without inference).

    python fusion.py --config configs/fusion_dtu.yaml --input /path/to/outputs [KEY=VALUE ...]

Configs: fusion_dtu.yaml, fusion_dtu_normal.yaml, fusion_tnt.yaml; KEY=VALUE overrides any field of
monomvsnet.fusion.FusionConfig (dynamic.conf=0.5, save_masks=true, scans=[scan1], device=cuda, ...).
"""

import argparse
import logging
import os
import sys

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # before torch; spinning: 20x slower on busy cores

from monomvsnet.errors import run_cli  # noqa: E402
from monomvsnet.fusion import load_fusion_config, run_fusion  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--config", help="YAML of overrides, e.g. configs/fusion_dtu.yaml")
    parser.add_argument("--input", help="the inference output folder (sets input=...)")
    parser.add_argument("overrides", nargs="*", help="KEY=VALUE config overrides")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    results = run_fusion(load_fusion_config(args.config, args.overrides, args.input))
    for r in results:
        where = r.ply if r.ply is not None else "no PLY (no point survived)"
        print(f"{r.scan}: {r.num_points} points, {r.num_views} views, {r.seconds:.1f} s -> {where}")
    return 0


if __name__ == "__main__":
    sys.exit(run_cli(main, prog="fusion.py"))
