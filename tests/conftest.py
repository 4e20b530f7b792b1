from pathlib import Path

import pytest
import torch

REPO = Path(__file__).resolve().parents[1]
# The reference TSVs live in ../shared beside the checkout (read-only interface files).
SHARED_REFERENCE = REPO.parent / "shared" / "reference"


def read_tsv(name: str) -> dict[str, list[int]]:
    """Read a `key<TAB>[shape]` state-dict listing into {key: shape}."""
    out = {}
    for line in (SHARED_REFERENCE / name).read_text().splitlines():
        if not line.strip():
            continue
        key, shape = line.split("\t")
        shape = shape.strip().strip("[]")
        out[key] = [int(s) for s in shape.split(",")] if shape else []
    return out


@pytest.fixture(autouse=True)
def _torch_seed():
    torch.manual_seed(0)
