from pathlib import Path

import pytest
import torch

REPO = Path(__file__).resolve().parents[1]
# Key names and shapes of the authors' checkpoint and the two backbone checkpoints (interfaces).
TSV_DIR = Path(__file__).resolve().parent / "data"


def read_tsv(name: str) -> dict[str, list[int]]:
    """Read a `key<TAB>[shape]` state-dict listing into {key: shape}."""
    out = {}
    for line in (TSV_DIR / name).read_text().splitlines():
        if not line.strip():
            continue
        key, shape = line.split("\t")
        shape = shape.strip().strip("[]")
        out[key] = [int(s) for s in shape.split(",")] if shape else []
    return out


@pytest.fixture(autouse=True)
def _torch_seed():
    torch.manual_seed(0)
