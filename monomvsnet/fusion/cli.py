"""Console script ``monomvsnet-fuse`` (and ``fusion.py``): fusion's command line, started so that OpenMP
threads wait passively.

``OMP_WAIT_POLICY`` is read once, when torch loads its OpenMP runtime, so it is set at the top of this
module, before its imports load torch. ``import monomvsnet`` and ``import monomvsnet.fusion`` do not
import torch by themselves (see monomvsnet/__init__.py and monomvsnet/fusion/__init__.py).
"""

from __future__ import annotations

import os

# Read once, when torch loads its OpenMP runtime, so set before anything below imports torch: spinning
# worker threads made fusion many times slower on busy cores.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import argparse
import logging
import os
import sys

from ..utils.errors import run_cli
from ..utils.process import setup_fusion_process
from .config import load_fusion_config
from .scan import run_fusion


def main(argv: list[str] | None = None) -> int:
    """``fusion.py`` / ``monomvsnet-fuse``: fuse, print one line per scan (errors are raised)."""
    parser = argparse.ArgumentParser(
        description="Fuse the depth maps written by test.py into one point cloud per scan."
    )
    parser.add_argument(
        "--config", help="YAML file or shipped preset, e.g. fusion_dtu or configs/fusion_dtu.yaml"
    )
    parser.add_argument("--input", help="the inference output folder (sets input=...)")
    parser.add_argument("overrides", nargs="*", help="KEY=VALUE config overrides")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    results = run_fusion(load_fusion_config(args.config, args.overrides, args.input))
    for r in results:
        where = r.ply if r.ply is not None else "no PLY (no point survived)"
        sys.stdout.write(
            f"{r.scan}: {r.num_points} points, {r.num_views} views, {r.seconds:.1f} s -> {where}\n"
        )
    return 0


def cli_main(argv: list[str] | None = None, prog: str = "monomvsnet-fuse") -> int:
    """:func:`main` under the CLI error contract (:func:`monomvsnet.utils.errors.run_cli`): the exit status.

    Start it from :mod:`monomvsnet.fusion.cli` (the console script) or ``fusion.py``, which set
    ``OMP_WAIT_POLICY=PASSIVE`` before torch is imported. It sets glibc's malloc policy for fusion for
    the whole process first (:func:`monomvsnet.utils.malloc.keep_freed_memory`).
    """
    setup_fusion_process()
    return run_cli(main, argv, prog=prog)
