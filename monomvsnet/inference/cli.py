"""The command line of inference: ``test.py`` and the console script ``monomvsnet-test``."""

from __future__ import annotations

import argparse
import logging
import os

from ..utils.errors import run_cli
from ..utils.process import setup_inference_process
from .config import load_inference_config
from .runner import run_inference


def main(argv: list[str] | None = None) -> None:
    """``test.py`` / ``monomvsnet-test``: load the config and run inference (errors are raised)."""
    parser = argparse.ArgumentParser(
        description="Depth inference on a test set: per-view depth, confidence, cams and images."
    )
    parser.add_argument(
        "--config", required=True, help="YAML file or shipped preset, e.g. dtu_test or configs/dtu_test.yaml"
    )
    parser.add_argument("overrides", nargs="*", help="dotted KEY=VALUE overrides, e.g. dataset.root=/x")
    args = parser.parse_args(argv)
    rank = int(os.environ.get("RANK", "0"))
    logging.basicConfig(
        level=logging.INFO if rank == 0 else logging.WARNING,
        format=f"%(asctime)s %(levelname)s [rank {rank}] %(name)s: %(message)s",
    )
    run_inference(load_inference_config(args.config, args.overrides))


def cli_main(argv: list[str] | None = None, prog: str = "monomvsnet-test") -> int:
    """:func:`main` under the CLI error contract (:func:`monomvsnet.utils.errors.run_cli`): the exit status.

    Fixes glibc's mmap threshold for the whole process first
    (:func:`monomvsnet.utils.malloc.fixed_mmap_threshold`) and, before the model is built, puts PyTorch's
    large tensors on transparent huge pages (:func:`monomvsnet.utils.malloc.huge_pages`).
    """
    setup_inference_process()
    return run_cli(main, argv, prog=prog)
