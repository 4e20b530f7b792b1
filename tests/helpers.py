"""Plain helpers shared by several test modules: hand-made inputs, cameras and file layouts.

Test modules import them with ``from helpers import ...`` (pytest puts tests/ on ``sys.path``); no test
module imports another. Fixtures live in conftest.py; the Tanks and Temples GT scene, which needs open3d, in
tanks_helpers.py; the stand-in device in device_probe.py.
"""

from __future__ import annotations

import math
import shutil
from collections.abc import Iterable
from pathlib import Path

import numpy as np
import pytest
import scipy.io
import torch

from monomvsnet.data.io import read_image, read_pfm, write_image
from monomvsnet.data.outputs import ScanOutputs, write_maps
from monomvsnet.data.ply import write_ply
from monomvsnet.geometry import projection_matrix
from monomvsnet.utils import malloc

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


def record_mallopt(mp: pytest.MonkeyPatch) -> list[tuple[int, int]]:
    """Replace glibc's mallopt (:mod:`monomvsnet.utils.malloc`) by a recorder: the (param, value) of each
    call."""
    calls: list[tuple[int, int]] = []
    mp.setattr(malloc, "_mallopt", lambda param, value: calls.append((param, value)) or True)
    return calls


def make_cameras(B: int, V: int, H: int, W: int, baseline: float = 40.0):
    """Fronto-parallel cameras on a line along x, full-resolution K."""
    K = torch.tensor([[0.9 * W, 0, (W - 1) / 2], [0, 0.9 * W, (H - 1) / 2], [0, 0, 1.0]])
    K = K.expand(B, V, 3, 3).clone()
    E = torch.eye(4).expand(B, V, 4, 4).clone()
    E[:, :, 0, 3] = -baseline * torch.arange(V, dtype=torch.float32)
    depth_range = torch.tensor([425.0, 933.8]).expand(B, 2).clone()
    return K, E, depth_range


def make_inputs(B=1, V=3, H=64, W=64, seed=0):
    """The network's inputs: random images [B, V, 3, H, W] (seeded) and :func:`make_cameras`."""
    g = torch.Generator().manual_seed(seed)
    images = torch.rand(B, V, 3, H, W, generator=g)
    return (images, *make_cameras(B, V, H, W))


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


def write_inputs(
    scene: Path, out: Path, scan: str = "scan1", sigma: float = 0.0, views: Iterable[int] = range(16)
) -> Path:
    """The test.py output layout from the renderer's generic GT: depth (+ N(0, sigma) mm), confidence 1.

    ``scene`` is a folder :func:`monomvsnet.synthetic.render_scene` wrote (with the generic layout); the
    default views are those of test_fusion's 16-view scene."""
    rng = np.random.default_rng(0)
    layout = ScanOutputs(out / scan)
    layout.make_dirs()
    for v in views:
        depth = read_pfm(scene / "generic" / "depths" / f"{v:08d}.pfm")
        noisy = np.where(depth > 0, depth + sigma * rng.standard_normal(depth.shape), 0).astype(np.float32)
        write_maps(layout, v, noisy, np.ones_like(depth))
        shutil.copy(scene / "generic" / "cams" / f"{v:08d}_cam.txt", layout.cam(v))
        write_image(layout.image(v), read_image(scene / "generic" / "images" / f"{v:08d}.png"))
    shutil.copy(scene / "generic" / "pair.txt", layout.pair)
    return layout.root


def make_gt(tmp_path, scan: int = 1):
    """A hand-made SampleSet layout: 4 STL points above the plane z = 0.5, one below, one far away."""
    root = tmp_path / "gt"
    (root / "Points" / "stl").mkdir(parents=True)
    (root / "ObsMask").mkdir()
    stl = np.array(
        [
            [0.0, 0, 10],  # A
            [5.0, 0, 10],  # B
            [10.0, 0, 10],  # C
            [0.0, 0, 0.2],  # D: under the plane (completeness ignores it)
            [90.0, 0, 10],  # E: 50 mm from every data point (beyond 20 mm: not counted)
        ]
    )
    write_ply(root / "Points" / "stl" / f"stl{scan:03d}_total.ply", stl)
    bb = np.array([[-5.0, -5, -5], [95, 5, 15]])
    mask = np.ones((101, 11, 21), bool)  # Res 1: index round(x + 5), 0-based
    mask[17:40] = False  # x in [12, 34] is not observed
    scipy.io.savemat(
        root / "ObsMask" / f"ObsMask{scan}_10.mat", {"ObsMask": mask, "BB": bb, "Res": np.array([[1.0]])}
    )
    scipy.io.savemat(root / "ObsMask" / f"Plane{scan}.mat", {"P": np.array([[0.0], [0], [1], [-0.5]])})
    return root
