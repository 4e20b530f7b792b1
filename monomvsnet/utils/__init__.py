"""Helpers with no MVS knowledge: atomic writes, user errors and the CLI contract, malloc policy, DDP,
colour maps."""
