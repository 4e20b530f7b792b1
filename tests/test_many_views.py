"""Memory per source view at inference: the per-source path's outputs and its live tensor bytes.

Without autograd, at the sizes where the FPN decodes one image at a time (``compute.fpn_decode_chunk`` 1,
the automatic choice from 256x256 pixels), the forward keeps each view's features apart and releases each
source's FPN maps once its enhanced maps exist (the execution policy's ``per_source``,
:mod:`monomvsnet.models.per_source`). The memory claims are checked
by counting live tensor bytes (:class:`monomvsnet.utils.live_memory.LiveTensorBytes`), not by timing or RSS.
"""

from pathlib import Path

import pytest
import torch
from helpers import make_inputs

from monomvsnet import ModelConfig, MonoMVSNet
from monomvsnet.models import monomvsnet as network_module
from monomvsnet.models import per_source
from monomvsnet.models.execution import RuntimeSettings
from monomvsnet.utils.live_memory import LiveTensorBytes

H, W = 128, 192
# The streamed forward's rise of the peak per extra source, as a multiple of one view's features.
STREAMED_RISE = 0.1


def feature_bytes_per_view(cfg: ModelConfig, H: int, W: int) -> int:
    """float32 bytes of one view's features at all stages (what the cost volumes of later stages read)."""
    scales = [2 ** (cfg.num_stages - 1 - s) for s in range(cfg.num_stages)]
    return sum(4 * c * (H // k) * (W // k) for c, k in zip(cfg.stage_channels, scales))


def test_live_tensor_bytes_counts_storages_once_and_frees_them():
    """The meter's peak is the largest sum of live storages made inside it: a view or an in-place op adds
    nothing, a freed tensor's bytes are subtracted, and tensors made before the block are not counted."""
    before = torch.ones(1000)
    with LiveTensorBytes() as meter:
        a = torch.zeros(1000)  # 4000 bytes
        b = a.view(10, 100).add_(1)  # same storage
        c = before * 2  # 4000 bytes
        del a, b, c
        d = torch.zeros(1500)  # 6000 bytes: below the 8000 of a and c together
        assert meter.current == 6000
    assert meter.peak == 8000
    assert sorted(s.nbytes for s in meter.at_peak) == [4000, 4000]
    del d


@pytest.fixture(scope="module")
def models(one_torch_thread):
    """The per-source path (chunk 1) and the batched path (all images at once) with the same weights and
    non-trivial BatchNorm statistics."""
    torch.manual_seed(0)
    per_source = MonoMVSNet(ModelConfig()).eval()
    per_source.runtime = RuntimeSettings(fpn_decode_chunk=1)
    for m in per_source.modules():
        if isinstance(m, (torch.nn.BatchNorm1d, torch.nn.BatchNorm2d)):
            m.running_mean.uniform_(-0.1, 0.1)
            m.running_var.uniform_(0.5, 1.5)
    batched = MonoMVSNet(ModelConfig()).eval()
    batched.runtime = RuntimeSettings(fpn_decode_chunk=1000)
    batched.load_state_dict(per_source.state_dict())
    return per_source, batched


@pytest.fixture(scope="module")
def streamed(models):
    """The per-source path with the sources streamed (compute.stream_sources), the same weights."""
    model = MonoMVSNet(ModelConfig()).eval()
    model.load_state_dict(models[0].state_dict())
    model.runtime = RuntimeSettings(fpn_decode_chunk=1, stream_sources=True)
    return model


@pytest.mark.parametrize("B", [1, 2])
def test_per_source_path_equals_the_batched_path_bit_for_bit(models, B):
    """The per-source path (features per view, CVPE and pathway per source) gives every output of the
    batched path exactly (torch.equal), for one sample and for a batch of two."""
    per_source, batched = models
    inputs = make_inputs(B, 4, H, W, seed=4)
    with torch.no_grad():
        assert per_source.execution_policy(inputs[0]).per_source
        assert not batched.execution_policy(inputs[0]).per_source
        a, b = per_source(*inputs), batched(*inputs)
    for key in ("depth", "confidence", "depth_expectation", "mono_depth", "edge"):
        assert torch.equal(a[key], b[key]), key
    for s, (x, y) in enumerate(zip(a["stages"], b["stages"])):
        assert torch.equal(x["prob_volume"], y["prob_volume"]), s
        assert torch.equal(x["hypotheses"], y["hypotheses"]), s


def _peaks(model: MonoMVSNet, V: int, pixels: bool = False) -> dict[str, int]:
    """Peak live tensor bytes (inputs excluded) of the whole forward (``total``), inside the source
    enhancer (``enhancer``: CVPE, attention, pathway) and inside its attention layers (``attention``);
    with ``pixels``, of uint8 images."""
    inputs = make_inputs(1, V, H, W, seed=1)
    if pixels:
        inputs = ((inputs[0] * 255).round().to(torch.uint8), *inputs[1:])
    peaks = {"enhancer": 0, "attention": 0}

    def watch(method, key):
        def watched(*args):
            outer = meter.window_peak
            meter.reset_window()
            out = method(*args)
            peaks[key] = max(peaks[key], meter.window_peak)
            meter.window_peak = max(outer, meter.window_peak)  # the enclosing window goes on
            return out

        return watched

    # The batched path calls the modules' forward, the per-source path the functions of per_source.
    targets = [
        (model.transformer, "forward", "enhancer"),
        (model.transformer.FMT_with_CVPE, "forward", "attention"),
        (network_module, "enhance_per_source", "enhancer"),
        (per_source, "transformer_per_item", "attention"),
    ]
    with pytest.MonkeyPatch.context() as mp:
        for owner, name, key in targets:
            if hasattr(owner, name):
                mp.setattr(owner, name, watch(getattr(owner, name), key))
        with torch.no_grad(), LiveTensorBytes() as meter:
            model(*inputs)
    return {"total": meter.peak, **peaks}


@pytest.mark.parametrize("pixels", [False, True], ids=["float", "uint8"])
def test_each_extra_source_adds_about_its_features_to_the_peak(models, pixels):
    """Each extra source view raises the peak of live tensor bytes of the forward by at most 1.1x the
    bytes of its features at all stages (what later stages read; 3 to 12 views, where the FPN step holds
    the peak), and the peaks inside the source enhancer (CVPE, attention, pathway) and inside its
    attention layers (which hold two stage-1-sized maps per source besides the finer features: 1.08x)
    by at most 1.2x (3 to 6 views). The batched path adds 3.1x the features to the peak and 2.9x inside
    the enhancer. With uint8 images the same holds: a view's float conversion exists while its FPN runs
    (converting all views at once would add 0.2x per view, 12 of the features' 60 bytes per pixel)."""
    per_source, _ = models
    feat = feature_bytes_per_view(per_source.config, H, W)
    p3, p6, p12 = (_peaks(per_source, V, pixels) for V in (3, 6, 12))
    rise = (p12["total"] - p3["total"]) / 9 / feat
    print(f"rise per extra source: {rise:.3f}x of its features")
    assert rise <= 1.1, rise
    for key in ("enhancer", "attention"):
        assert (p6[key] - p3[key]) / 3 <= 1.2 * feat, (key, (p6[key] - p3[key]) / 3 / feat)


def test_the_edge_network_runs_before_any_view_has_features(models, streamed):
    """TEED runs on the reference while no view's features exist, on every path: its full-resolution
    temporaries then come on top of the inputs only, not on top of every view's features. At its start
    the live tensor bytes of the forward are below one view's features (the monocular prior's outputs
    are all that is live); run after the FPN, as before, they would be at least V views' features."""
    feat = feature_bytes_per_view(models[0].config, H, W)
    inputs = make_inputs(1, 6, H, W, seed=1)
    for model in (*models, streamed):
        at_edge = []
        with torch.no_grad(), LiveTensorBytes() as meter:
            hook = model.edge.register_forward_pre_hook(lambda *_, seen=at_edge: seen.append(meter.current))
            try:
                model(*inputs)
            finally:
                hook.remove()
        assert len(at_edge) == 1 and at_edge[0] < feat, (at_edge, feat)


def _phases_at_each_release(model, monkeypatch, inputs) -> list[tuple[int, int, int, int]]:
    """Run ``model`` without autograd; at each ``release_free_memory`` call, how many TEED calls, FPN
    encoder calls, source enhancements and stages had run by then."""
    done = {"edge": 0, "fpn": 0, "enhance": 0, "stage": 0}

    def count(key):
        def hook(*_):
            done[key] += 1

        return hook

    hooks = [model.edge.register_forward_hook(count("edge"))]
    hooks += [reg.register_forward_hook(count("stage")) for reg in model.reg]
    encode, enhance = model.feature.encode, per_source.enhance_per_source  # the module's, never a wrapper
    monkeypatch.setattr(model.feature, "encode", lambda *a: count("fpn")() or encode(*a))
    monkeypatch.setattr(network_module, "enhance_per_source", lambda *a: count("enhance")() or enhance(*a))
    calls = []
    monkeypatch.setattr(network_module, "release_free_memory", lambda: calls.append(tuple(done.values())))
    try:
        with torch.no_grad():
            model(*inputs)
    finally:
        for hook in hooks:
            hook.remove()
    return calls


def test_the_per_source_forward_hands_free_heap_back_after_each_stage(models, streamed, monkeypatch):
    """On the per-source path the forward hands the heap's free pages back to the system
    (``utils.malloc.release_free_memory``) once after each stage, when its features have been dropped
    (every view's FPN and the source enhancement have run by the first); streamed too. The batched path
    and a forward with autograd never do (a training step reuses its freed memory). The per-source maps
    of a stage lie below the mmap threshold; without this the next stage's large temporaries come on top
    of them as free but resident heap (docs/many-views.md)."""
    per_source, batched = models
    V = 3
    inputs = make_inputs(1, V, H, W, seed=1)
    after_stages = [(1, V, 1, s) for s in range(1, per_source.config.num_stages + 1)]
    assert _phases_at_each_release(per_source, monkeypatch, inputs) == after_stages
    stages = [c[3] for c in _phases_at_each_release(streamed, monkeypatch, inputs)]
    assert stages == list(range(1, streamed.config.num_stages + 1))
    calls = []
    monkeypatch.setattr(network_module, "release_free_memory", lambda: calls.append(len(calls)))
    with torch.no_grad():
        batched(*inputs)
    per_source(*inputs)  # autograd on
    assert calls == []


@pytest.mark.parametrize("B", [1, 2])
def test_streamed_sources_equal_the_default_paths_bit_for_bit(models, streamed, B):
    """With the sources streamed (each source's FPN and pathway made again at every stage) every output
    equals the batched path's and the per-source path's exactly (torch.equal), for one sample and two."""
    per_source, batched = models
    inputs = make_inputs(B, 4, H, W, seed=4)
    with torch.no_grad():
        assert streamed.execution_policy(inputs[0]).stream
        assert not per_source.execution_policy(inputs[0]).stream
        a, b, c = streamed(*inputs), batched(*inputs), per_source(*inputs)
    for other in (b, c):
        for key in ("depth", "confidence", "depth_expectation", "mono_depth", "edge"):
            assert torch.equal(a[key], other[key]), key
        for s, (x, y) in enumerate(zip(a["stages"], other["stages"])):
            assert torch.equal(x["prob_volume"], y["prob_volume"]), s
            assert torch.equal(x["hypotheses"], y["hypotheses"]), s
            assert torch.equal(x["depth"], y["depth"]), s


def _total_peak(model: MonoMVSNet, V: int) -> int:
    """Peak live tensor bytes (inputs and parameters excluded) of one forward without autograd."""
    inputs = make_inputs(1, V, H, W, seed=1)
    with torch.no_grad(), LiveTensorBytes() as meter:
        model(*inputs)
    return meter.peak


def test_streamed_sources_keep_the_peak_from_growing_with_the_views(models, streamed):
    """Streamed, each extra source view (3 to 12 views) raises the forward's peak of live tensor bytes by
    at most STREAMED_RISE (0.1x) of the bytes of one view's features at all stages: what stays per source
    between the stages is its enhanced stage-1 map (1/15 of them, 0.067x). The attention step holds about
    4/15 per source (layer input and output, the reference's tokens on its grid, its queries for the
    normaliser) over a smaller fixed part, below the peak at these counts. Without streaming the rise is
    one view's features (1.0x), so the bound fails there."""
    per_source, _ = models
    feat = feature_bytes_per_view(streamed.config, H, W)
    rise = (_total_peak(streamed, 12) - _total_peak(streamed, 3)) / 9 / feat
    rise_off = (_total_peak(per_source, 12) - _total_peak(per_source, 3)) / 9 / feat
    print(f"rise per extra source: streamed {rise:.3f}x, not streamed {rise_off:.3f}x of its features")
    assert rise <= STREAMED_RISE, rise
    assert rise_off > STREAMED_RISE, rise_off


def test_view_sweep_reports_the_slope_per_extra_view(monkeypatch, capsys):
    """scripts/benchmark_views.py runs benchmark.py once per view count (sorted, each once) and reports,
    between the fewest and the most views, the rise per extra view and the ratio of the peaks."""
    monkeypatch.syspath_prepend(str(Path(__file__).resolve().parents[1] / "scripts"))
    import benchmark_views

    calls = []

    def fake(views, extra, code=None):
        assert code is None  # no --base: this checkout only
        calls.append((views, extra))
        return {
            "views": views,
            "peak_memory_gb": 1.0 + 0.05 * views,
            "seconds_per_view_median": 2.0 * views,
            "peak_memory_kind": "peak RSS",
            "machine": {"cpu": "test"},
        }

    monkeypatch.setattr(benchmark_views, "run_benchmark", fake)
    out = benchmark_views.main(["--views", "21,5,11,5", "--height", "64"])
    assert calls == [(5, ["--height", "64"]), (11, ["--height", "64"]), (21, ["--height", "64"])]
    assert out["peak_memory_gb_per_extra_view"] == pytest.approx(0.05)
    assert out["seconds_per_extra_view"] == pytest.approx(2.0)
    assert out["peak_ratio_last_to_first"] == pytest.approx(2.05 / 1.25)
    assert "per extra view: 0.0500 GiB" in capsys.readouterr().out
    with pytest.raises(SystemExit):
        benchmark_views.main(["--views", "5"])


def test_view_sweep_alternates_with_a_base_and_prints_the_docs_table(monkeypatch, capsys, tmp_path):
    """With ``--base REV --rounds 2`` the sweep runs this checkout and the base's benchmark.py (the files of
    REV, extracted) view count by view count, alternating, twice; it reports each side's slopes, the ratio
    of the seconds per extra view (this checkout / base) per round, and ``--table`` prints the Markdown
    table with the machine, date and commits in its header; ``--table FILE`` prints it again from the
    JSON."""
    monkeypatch.syspath_prepend(str(Path(__file__).resolve().parents[1] / "scripts"))
    import benchmark_views

    calls = []

    def fake(views, extra, code=None):
        side = "this" if code is None else "base"
        calls.append((side, views))
        assert code is None or (code / "scripts" / "benchmark.py").is_file()
        per_view = 1.0 if code is None else 2.0
        return {
            "views": views,
            "peak_memory_gb": 1.0 + 0.05 * views,
            "seconds_per_view_median": per_view * views,
            "cpu_seconds_per_view_median": 2 * per_view * views,
            "peak_memory_kind": "process_max_rss",
            "machine": {"cpu": "test"},
            "torch": "x",
            "load_average_before": [0.5, 0.5, 0.5],
        }

    monkeypatch.setattr(benchmark_views, "run_benchmark", fake)
    out = benchmark_views.main(
        ["--views", "5,21", "--base", "HEAD", "--rounds", "2", "--table", "--json", str(tmp_path / "r.json")]
    )
    assert calls == [("this", 5), ("base", 5), ("this", 21), ("base", 21)] * 2
    (base,) = [side for side in out["sides"] if side != "this checkout"]
    assert out["time_ratio_to_base"] == {base: [pytest.approx(0.5), pytest.approx(0.5)]}
    printed = capsys.readouterr().out
    assert f"this checkout / {base}, per round: 0.50x, 0.50x" in printed
    assert (
        "| this checkout | 2 | 1.250 / 2.050 | 0.0500 | 1.64x | 5.00 / 21.00 | 1.000 | 2.00 | 0.5/0.5 |"
        in printed
    )
    assert printed.count("| base ") == 2 and "Measured " in printed and "cpu test" in printed
    benchmark_views.main(["--table", str(tmp_path / "r.json")])
    assert "| this checkout | 2 | 1.250 / 2.050 |" in capsys.readouterr().out
