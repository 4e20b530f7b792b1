"""Console script ``monomvsnet-fuse`` (and ``fusion.py``): fusion's command line, started so that OpenMP
threads wait passively.

``OMP_WAIT_POLICY`` is read once, when torch loads its OpenMP runtime, so it is set here, before this
module imports :mod:`monomvsnet.fusion` (and with it torch): spinning worker threads made fusion many
times slower on busy cores. ``import monomvsnet`` itself does not import torch (see monomvsnet/__init__.py).
"""

import os

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

from .fusion import cli_main  # noqa: E402

__all__ = ["cli_main"]
