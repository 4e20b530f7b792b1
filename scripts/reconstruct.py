"""Folder of photos -> point cloud; see monomvsnet/sfm/reconstruct.py (monomvsnet-reconstruct).

python scripts/reconstruct.py IMAGES_DIR OUT_DIR --checkpoint CKPT [--until scene]
"""

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from monomvsnet.sfm.reconstruct import main  # noqa: E402

if __name__ == "__main__":
    sys.exit(main())
