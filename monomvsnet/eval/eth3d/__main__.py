"""``python -m monomvsnet.eval.eth3d``: see :mod:`monomvsnet.eval.eth3d`."""

import sys

from .cli import main

sys.exit(main())
