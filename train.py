"""Train MonoMVSNet: ``python train.py --config configs/dtu.yaml [KEY=VALUE ...]``.

Multi-GPU: ``torchrun --nproc_per_node=4 train.py --config configs/dtu.yaml ...``; continue a run
exactly: ``python train.py --resume RUN_DIR [KEY=VALUE ...]``. See the README's Training section.
"""

import logging
import sys

from monomvsnet.config_io import ConfigError
from monomvsnet.trainer import main

if __name__ == "__main__":
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    try:
        main(sys.argv[1:])
    except ConfigError as exc:
        sys.exit(f"configuration error: {exc}")
