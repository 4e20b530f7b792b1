"""Structure from motion for your own photos: COLMAP to MVSNet conversion and the photos-to-cloud pipeline."""
