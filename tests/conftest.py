import math
from pathlib import Path

import pytest
import torch

from monomvsnet.geometry import projection_matrix
from monomvsnet.utils import malloc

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


@pytest.fixture(scope="module")
def one_torch_thread():
    """torch on one thread for a module: on a shared 2-core machine two OpenMP threads are many times
    slower than one for these small runs."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def record_mallopt(mp: pytest.MonkeyPatch) -> list[tuple[int, int]]:
    """Replace glibc's mallopt (:mod:`monomvsnet.utils.malloc`) by a recorder: the (param, value) of each
    call."""
    calls: list[tuple[int, int]] = []
    mp.setattr(malloc, "_mallopt", lambda param, value: calls.append((param, value)) or True)
    return calls


@pytest.fixture(autouse=True)
def _torch_seed():
    torch.manual_seed(0)


@pytest.fixture(autouse=True)
def _no_huge_page_switch_leaks(monkeypatch):
    """Entry points called in-process (test.py's, monomvsnet-reconstruct's, benchmark.py's main) set
    PyTorch's huge-page switch in the environment (monomvsnet.utils.malloc.huge_pages); it is undone after
    each test, so that the processes later tests start (training ones included) do not inherit it."""
    monkeypatch.delenv("THP_MEM_ALLOC_ENABLE", raising=False)


def random_views(num_sources: int = 6, width: int = 48, height: int = 40, seed: int = 0):
    """Float64 views of a slanted plane with 0.5 mm noise, cameras on an arc 600 mm away."""
    g = torch.Generator().manual_seed(seed)
    f = 50.0
    K = torch.tensor([[f, 0, (width - 1) / 2], [0, f, (height - 1) / 2], [0, 0, 1]], dtype=torch.float64)
    E = torch.eye(4, dtype=torch.float64).repeat(num_sources + 1, 1, 1)
    for i in range(num_sources + 1):
        a = 0.04 * (i - num_sources / 2)
        E[i, :3, :3] = torch.tensor(
            [[math.cos(a), 0, -math.sin(a)], [0, 1, 0], [math.sin(a), 0, math.cos(a)]], dtype=torch.float64
        )
        E[i, :3, 3] = torch.tensor([0.0, 0.0, 600.0], dtype=torch.float64)
    # Plane z_world = 0.2 x; depth along the pixel rays (camera z of each ray is 1).
    v, u = torch.meshgrid(torch.arange(height), torch.arange(width), indexing="ij")
    rays = torch.stack([(u - K[0, 2]) / f, (v - K[1, 2]) / f, torch.ones_like(u, dtype=torch.float64)], 0)
    depths = []
    for i in range(num_sources + 1):
        R, t = E[i, :3, :3], E[i, :3, 3]
        c, d = -R.T @ t, torch.einsum("ij,jhw->ihw", R.T, rays)
        depth = (0.2 * c[0] - c[2]) / (d[2] - 0.2 * d[0])
        depths.append(depth + 0.5 * torch.randn(depth.shape, generator=g, dtype=torch.float64))
    depths = torch.stack(depths)
    depths[0, :3, :5] = 0.0  # a few invalid reference pixels
    P = projection_matrix(K.expand(num_sources + 1, 3, 3), E)
    conf = torch.rand(height, width, generator=g, dtype=torch.float64)
    return depths[0], conf, P[0], depths[1:], P[1:]


def cpu_run_overrides(scene, run_dir, *extra: str) -> list[str]:
    """A CPU-sized run: 3 views, lights [0] (4 samples), random backbones, no workers or progress bar."""
    return [
        f"data.train={{name: dtu_train, root: '{scene}', scans: [scan1], num_views: 3, lights: [0], "
        "mode: train}",
        "data.val={mode: val}",
        "data.num_workers=0",
        f"log.run_dir='{run_dir}'",
        "log.progress=false",
        "weights.random=true",
        "train.batch_size=1",
        "train.warmup_iters=2",
        *extra,
    ]
