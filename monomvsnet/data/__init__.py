"""Dataset IO, loaders and the synthetic scene renderer."""
