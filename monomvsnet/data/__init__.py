"""File formats (PFM and images, cams, pairs, PLY, the per-scan inference outputs) and the dataset loaders."""
