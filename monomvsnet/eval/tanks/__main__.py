"""``python -m monomvsnet.eval.tanks``: see :mod:`monomvsnet.eval.tanks`."""

import sys

from .cli import main

sys.exit(main())
