"""``python -m monomvsnet.report OUT_DIR``: see :mod:`monomvsnet.report.cli`."""

import sys

from .cli import main

sys.exit(main())
