"""Train MonoMVSNet: ``python train.py --config configs/dtu.yaml [KEY=VALUE ...]``.

Multi-GPU: ``torchrun --nproc_per_node=4 train.py --config configs/dtu.yaml ...``; continue a run
exactly: ``python train.py --resume RUN_DIR [KEY=VALUE ...]``. See the README's Training section.
The same as the console script ``monomvsnet-train`` (monomvsnet.training.run.cli_main) of an installed
package.
"""

import sys

from monomvsnet.training.run import cli_main

if __name__ == "__main__":
    sys.exit(cli_main(prog="train.py"))
