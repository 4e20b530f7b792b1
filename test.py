"""Depth inference on a test set: ``python test.py --config configs/dtu_test.yaml [KEY=VALUE ...]``.

Writes per-view depth, confidence, cams and images under ``output_dir`` (see monomvsnet/inference.py).
Under ``torchrun --nproc_per_node=N test.py ...`` the views are split across the processes.
A problem with the input ends with ``error: ...`` on one line and exit status 2 (``--debug`` shows
the traceback).
"""

import argparse
import logging
import os
import sys

from monomvsnet.errors import run_cli
from monomvsnet.inference import load_inference_config, run_inference


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--config", required=True, help="YAML preset, e.g. configs/dtu_test.yaml")
    parser.add_argument("overrides", nargs="*", help="dotted KEY=VALUE overrides, e.g. dataset.root=/x")
    args = parser.parse_args(argv)
    rank = int(os.environ.get("RANK", "0"))
    logging.basicConfig(
        level=logging.INFO if rank == 0 else logging.WARNING,
        format=f"%(asctime)s %(levelname)s [rank {rank}] %(name)s: %(message)s",
    )
    cfg, model_keys = load_inference_config(args.config, args.overrides)
    run_inference(cfg, model_keys)


if __name__ == "__main__":
    sys.exit(run_cli(main, prog="test.py"))
