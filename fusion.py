"""Fuse the depth maps written by test.py into one point cloud per scan (re-runnable without inference).

    python fusion.py --config configs/fusion_dtu.yaml --input /path/to/outputs [KEY=VALUE ...]

Configs: fusion_dtu.yaml, fusion_dtu_normal.yaml, fusion_tnt.yaml; KEY=VALUE overrides any field of
monomvsnet.fusion.config.FusionConfig (dynamic.conf=0.5, save_masks=true, scans=[scan1], device=cuda, ...).
The same as the console script ``monomvsnet-fuse`` of an installed package.
"""

import sys

# First: monomvsnet.fusion.cli sets OMP_WAIT_POLICY=PASSIVE before torch is imported.
from monomvsnet.fusion.cli import cli_main

if __name__ == "__main__":
    sys.exit(cli_main(prog="fusion.py"))
