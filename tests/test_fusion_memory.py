"""Fusion in memory that does not grow with the number of views (monomvsnet.fusion.stream): the depth maps
held at once, the bytes allocated at the peak, and outputs equal to fusing with every map in memory."""

import io
import tracemalloc
import weakref
from pathlib import Path

import numpy as np
import plyfile
import pytest
import torch

import monomvsnet.fusion.scan as fusion_scan
from monomvsnet.data.outputs import ScanOutputs, read_cam, read_confidence, read_depth, read_view_image
from monomvsnet.data.ply import write_ply
from monomvsnet.fusion.config import load_fusion_config, rule_for_scan
from monomvsnet.fusion.kernel import fuse_view
from monomvsnet.fusion.stream import DepthCache, KeptMaskArchive, PlyStream
from monomvsnet.geometry import backproject, projection_matrix

pytestmark = pytest.mark.usefixtures("one_torch_thread")  # see conftest.one_torch_thread

REPO = Path(__file__).resolve().parents[1]
H, W, SOURCES, CACHED = 96, 128, 4, 6


@pytest.fixture(scope="module")
def bench():
    """scripts/benchmark_fusion.py, whose synthetic scan the tests fuse."""
    with pytest.MonkeyPatch.context() as mp:
        mp.syspath_prepend(str(REPO / "scripts"))
        import benchmark_fusion

        yield benchmark_fusion


@pytest.fixture(scope="module")
def scan(bench, tmp_path_factory) -> Path:
    """A 24-view synthetic scan (the benchmark's) and pair files of its first 6 and 24 views."""
    root = tmp_path_factory.mktemp("fusion_memory")
    bench.write_synthetic_scan(root / "outputs", 24, H, W, photo_fraction=0.5)
    for n in (6, 24):
        bench.write_scan_pairs(root / f"pairs_{n}", n, SOURCES)
    return root


def fuse(scan: Path, bench, views: int, out: Path, *overrides: str):
    cfg = load_fusion_config(
        "fusion_tnt",
        [f"pair_dir={scan / f'pairs_{views}'}", f"output={out}", "device=cpu", *overrides],
        str(scan / "outputs"),
    )
    return fusion_scan.fuse_scan(cfg, bench.SCENE)


def unstreamed(scan: Path, bench, views: int, out: Path) -> tuple[Path, dict[int, np.ndarray]]:
    """The scan fused with every depth map in memory at once (one stacked tensor, as fusion read them
    before streaming), every point collected and written by write_ply at the end."""
    layout = ScanOutputs(scan / "outputs" / bench.SCENE)
    pairs = fusion_scan.read_pair_file(scan / f"pairs_{views}" / bench.SCENE / "pair.txt")
    rule = rule_for_scan(load_fusion_config("fusion_tnt", [], "unused"), bench.SCENE)
    depths = torch.from_numpy(np.stack([read_depth(layout, v) for v in range(views)]))
    cams = [read_cam(layout, v) for v in range(views)]
    K = torch.tensor(np.stack([c.intrinsic for c in cams]))
    E = torch.tensor(np.stack([c.extrinsic for c in cams]))
    P = projection_matrix(K, E)
    xyz, rgb, kept = [], [], {}
    for ref, srcs in pairs:
        conf = torch.from_numpy(read_confidence(layout, ref))
        with torch.no_grad():
            o = fuse_view(depths[ref], conf, P[ref], depths[srcs], P[srcs], rule, 10)
            pts = backproject(o["depth"][None], K[ref : ref + 1], E[ref : ref + 1])[0]
        xyz.append(pts[o["final"]].float().numpy())
        rgb.append(read_view_image(layout, ref)[o["final"].numpy()])
        kept[ref] = o["final"].numpy()
    ply = out / "unstreamed.ply"
    write_ply(ply, np.concatenate(xyz), np.concatenate(rgb))
    return ply, kept


def test_depth_maps_held_at_once_do_not_grow_with_the_views(scan, bench, tmp_path, monkeypatch):
    """With cached_depths=6, a 24-view scan holds at most 6 depth maps at once, as a 6-view scan does: the
    maps read and alive at once (each read counted until it is freed) are as many for 6 as for 24 views
    and at most 6, the cache holds 6 slots; every view's map is read, and points survive."""
    alive, most, caches = [0], {}, []

    def counted_read_depth(layout, view):
        depth = read_depth(layout, view)
        alive[0] += 1
        weakref.finalize(depth, lambda: alive.__setitem__(0, alive[0] - 1))
        most[views] = max(most.get(views, 0), alive[0])
        return depth

    class RecordedCache(DepthCache):
        def __init__(self, *args, **kwargs):
            super().__init__(*args, **kwargs)
            caches.append(self)

    monkeypatch.setattr(fusion_scan, "read_depth", counted_read_depth)
    monkeypatch.setattr(fusion_scan, "DepthCache", RecordedCache)
    for views in (6, 24):
        result = fuse(scan, bench, views, tmp_path / str(views), f"cached_depths={CACHED}")
        assert result.num_points > 0.1 * views * H * W  # the benchmark scene is consistent
    assert most[6] == most[24] <= CACHED, most
    assert [(c.max_held, c.capacity, c.loads >= v) for c, v in zip(caches, (6, 24))] == [
        (CACHED, CACHED, True)
    ] * 2


def test_allocated_peak_does_not_grow_with_the_views(scan, bench, tmp_path):
    """The peak of the bytes that Python and NumPy allocate during a 24-view fusion exceeds a 6-view
    fusion's by less than 4 kB per extra view (the record's per-view counts and its archive's directory
    entry; a depth map is 48 kB here): the points go to disk per view, the kept masks into the record's
    file, and depth maps are held cached_depths at a time."""
    peaks = {}
    for views in (6, 24):
        tracemalloc.start()
        try:
            fuse(scan, bench, views, tmp_path / str(views), f"cached_depths={CACHED}")
            peaks[views] = tracemalloc.get_traced_memory()[1]
        finally:
            tracemalloc.stop()
    assert peaks[24] - peaks[6] < (24 - 6) * 4096, peaks


@pytest.mark.parametrize("cached", [CACHED, 0])
def test_streamed_outputs_equal_the_unstreamed_fusion(scan, bench, tmp_path, cached):
    """The PLY equals, byte for byte, that of fusing with every depth map in memory and writing all
    points at the end; the record's kept masks are the same arrays. cached_depths=6 reads maps again."""
    expected_ply, expected_kept = unstreamed(scan, bench, 24, tmp_path)
    result = fuse(scan, bench, 24, tmp_path / "fused", f"cached_depths={cached}")
    assert result.ply.read_bytes() == expected_ply.read_bytes()
    with np.load(result.ply.with_name(result.ply.stem + ".kept.npz")) as kept:
        assert list(kept.keys()) == [f"v{v:08d}" for v in expected_kept] + ["shape"]
        assert tuple(kept["shape"]) == (H, W)
        for v, mask in expected_kept.items():
            assert np.array_equal(np.unpackbits(kept[f"v{v:08d}"])[: H * W].reshape(H, W), mask)


def test_depth_cache_drops_the_map_needed_last():
    """Capacity 2 over the steps [0, 1], [2], [0], [1]: step 2 drops view 1 (next needed at step 3, after
    view 0), so 4 reads in all (LRU order would read 5); never more than 2 maps held; maps in step order."""
    reads = []

    def load(view):
        reads.append(view)
        return torch.tensor(float(view))

    cache = DepthCache(load, [[0, 1], [2], [0], [1]], capacity=2)
    got = [[float(t) for t in cache.step(k)] for k in range(4)]
    assert got == [[0.0, 1.0], [2.0], [0.0], [1.0]]
    assert reads == [0, 1, 2, 1] and cache.loads == 4 and cache.max_held == 2
    assert cache.slots.shape == (2,)  # one slot per map held, allocated once
    # A step needing more maps than the capacity raises it (they must all be held together); the
    # capacity never exceeds the number of views.
    assert DepthCache(load, [[0, 1, 2]], capacity=1).capacity == 3
    assert DepthCache(load, [[0, 1], [1, 0]], capacity=32).capacity == 2


def test_ply_stream_equals_write_ply(tmp_path):
    """Vertices appended in three parts (one empty) give the bytes of write_ply of all of them."""
    rng = np.random.default_rng(0)
    xyz = rng.normal(size=(50, 3)).astype(np.float32)
    rgb = rng.integers(0, 256, (50, 3), dtype=np.uint8)
    write_ply(tmp_path / "whole.ply", xyz, rgb)
    stream = PlyStream(tmp_path / "streamed.ply")
    for part in (slice(0, 20), slice(20, 20), slice(20, 50)):
        stream.append(xyz[part], rgb[part])
    stream.commit()
    stream.close()
    assert (tmp_path / "streamed.ply").read_bytes() == (tmp_path / "whole.ply").read_bytes()
    assert len(plyfile.PlyData.read(str(tmp_path / "streamed.ply"))["vertex"]) == 50
    assert sorted(p.name for p in tmp_path.iterdir()) == ["streamed.ply", "whole.ply"]  # no temporary


def test_kept_mask_archive_equals_savez_compressed(tmp_path):
    """The archive written one view at a time holds the arrays of np.savez_compressed of all of them."""
    rng = np.random.default_rng(1)
    masks = {v: rng.random((5, 7)) < 0.5 for v in (3, 0, 12)}
    archive = KeptMaskArchive(tmp_path / "s.kept.npz")
    with archive.writing():
        for v, m in masks.items():
            archive.add(v, m)
    whole = io.BytesIO()
    np.savez_compressed(
        whole, **{f"v{v:08d}": np.packbits(m.reshape(-1)) for v, m in masks.items()}, shape=np.array((5, 7))
    )
    whole.seek(0)
    with np.load(tmp_path / "s.kept.npz") as got, np.load(whole) as want:
        assert list(got.keys()) == list(want.keys())
        assert all(np.array_equal(got[k], want[k]) and got[k].dtype == want[k].dtype for k in want)
