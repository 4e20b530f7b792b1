"""COLMAP sparse model -> generic MVSNet scene folder; see monomvsnet/sfm/colmap.py (monomvsnet-colmap2mvs).

python scripts/colmap_to_mvs.py MODEL_DIR OUT_DIR [--images IMAGE_DIR]
"""

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from monomvsnet.sfm.colmap import main  # noqa: E402

if __name__ == "__main__":
    sys.exit(main())
