"""``python -m monomvsnet.export``: the exporter's command line (:mod:`monomvsnet.export.cli`)."""

from .cli import cli_main

if __name__ == "__main__":
    raise SystemExit(cli_main())
