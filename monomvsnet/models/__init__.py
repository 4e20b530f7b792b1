"""Network blocks of MonoMVSNet."""
