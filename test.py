"""Depth inference on a test set: ``python test.py --config configs/dtu_test.yaml [KEY=VALUE ...]``.

Writes per-view depth, confidence, cams and images under ``output_dir`` (see monomvsnet/inference/).
Under ``torchrun --nproc_per_node=N test.py ...`` the views are split across the processes. The same
as the console script ``monomvsnet-test`` (monomvsnet.inference.cli.cli_main) of an installed package.
"""

import sys

from monomvsnet.inference.cli import cli_main

if __name__ == "__main__":
    sys.exit(cli_main(prog="test.py"))
