"""Results to look at: per-view panel rows and a self-contained HTML report of a test.py output folder or
the demo's folder (``python -m monomvsnet.report OUT_DIR``, :mod:`monomvsnet.report.cli`)."""
