"""Helpers with no MVS knowledge: atomic writes, user errors and the CLI contract, malloc policy and the
process set-up per kind of process, DDP, colour maps."""
