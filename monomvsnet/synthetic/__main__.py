"""``python -m monomvsnet.synthetic``: see :mod:`monomvsnet.synthetic`."""

import sys

from .cli import main

sys.exit(main())
