"""scripts/benchmark.py end to end at a tiny size: synthetic-scene inputs, the measured fields, the JSON."""

import json
from pathlib import Path

import pytest
import torch

pytestmark = pytest.mark.slow  # end to end; `pytest -m 'not slow'` skips it

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture()
def bench_script(monkeypatch):
    monkeypatch.syspath_prepend(str(REPO / "scripts"))
    import benchmark

    return benchmark


def test_synthetic_inputs_are_a_rendered_view_set(bench_script):
    """The default inputs are the synthetic scene's images, uint8 pixels as the loaders give them, with its
    cameras and depth range."""
    images, K, E, depth_range = bench_script.synthetic_inputs(3, 128, 192, torch.device("cpu"))
    assert images.shape == (1, 3, 3, 128, 192) and K.shape == (1, 3, 3, 3) and E.shape == (1, 3, 4, 4)
    assert images.dtype == torch.uint8 and float(images.float().std()) > 0.05 * 255
    assert not torch.equal(E[0, 0], E[0, 1])  # distinct cameras
    assert 0 < float(depth_range[0, 0]) < float(depth_range[0, 1])


def test_benchmark_reports_time_memory_breakdown_and_fusion(bench_script, tmp_path):
    """A warm-up and one run at 128x128 with 3 views: positive times, a peak RSS above the model's own
    size and the peak after each of the two forwards (not falling, the last one the reported peak), the
    per-module split and the fusion time, all in the JSON."""
    out = tmp_path / "bench.json"
    argv = "--height 128 --width 128 --views 3 --runs 1 --warmup 1 --breakdown".split()
    result = bench_script.main([*argv, "--fusion", "--fusion-sources", "2", "--json", str(out)])
    assert json.loads(out.read_text()) == json.loads(json.dumps(result))
    assert result["scene"] == "synthetic" and result["seconds_per_view_median"] > 0
    assert result["peak_memory_kind"] == "process_max_rss" and result["peak_memory_gb"] > 0.1
    first, last = result["peak_memory_gb_after_each_forward"]
    assert 0.1 < first <= last == result["peak_memory_gb"]
    assert {"depth_anything", "fpn_encoder", "cvpe_attention", "regularizer_stage4"} <= set(
        result["breakdown_seconds_last_run"]
    )
    assert result["fusion_seconds_per_view"] > 0
    assert isinstance(result["huge_pages"], bool)  # whether PyTorch's tensors were on huge pages
    # Machine-independent ratios: against the Depth Anything V2 forward of the same run, and memory
    # against the network's parameter bytes plus the input bytes.
    mono = result["depth_anything_seconds_median"]
    assert 0 < mono < result["seconds_per_view_median"]
    assert result["seconds_per_view_per_depth_anything"] == pytest.approx(
        result["seconds_per_view_median"] / mono
    )
    assert result["seconds_without_depth_anything_median"] == pytest.approx(
        result["seconds_per_view_median"] - mono
    )
    assert result["breakdown_per_depth_anything_last_run"]["depth_anything"] == 1.0
    assert result["params_plus_inputs_gb"] > 0.1  # 27.7 M float32 parameters alone are 0.103 GB
    assert result["peak_memory_per_params_plus_inputs"] > 1
    assert result["machine"]["cpu_cores"] >= 1 and len(result["load_average_after"]) == 3


def test_ab_alternates_a_switch_in_one_process_and_restores_it(bench_script):
    """--ab recompute --train-step: forwards and training steps timed with the switch on and off, the
    given number of pairs a side after a warm-up pair, the ratio of the medians; afterwards the switch is
    back at its default. Off means the recomputation thresholds are out of reach; on, the defaults of
    RuntimeSettings."""
    import statistics

    from monomvsnet import MonoMVSNet

    model = MonoMVSNet()
    default = model.runtime.recompute_min_elements
    argv = "--height 64 --width 64 --views 3 --runs 1 --warmup 0 --scene random --train-step".split()
    result = bench_script.main([*argv, "--ab", "recompute", "--ab-pairs", "2"])
    ab = result["ab"]
    assert ab["toggle"] == "recompute" and ab["pairs"] == 2
    for name in ("forward", "train_step"):
        on, off = ab[f"{name}_on_seconds"], ab[f"{name}_off_seconds"]
        assert len(on) == len(off) == 2 and min(on + off) > 0
        assert ab[f"{name}_ratio_on_to_off"] == pytest.approx(statistics.median(on) / statistics.median(off))
    bench_script.set_toggle(model, "recompute", False)
    assert model.runtime.recompute_min_elements > 1 << 60
    bench_script.set_toggle(model, "recompute", True)
    assert model.runtime.recompute_min_elements == default


def test_ab_fast_kernels_flips_every_module_and_restores_them(bench_script):
    """The fast-kernels switch turns the model's ``runtime.fast_kernels`` (which every block reads through the
    execution policy) off and on again."""
    from monomvsnet import MonoMVSNet

    model = MonoMVSNet()
    assert model.runtime.fast_kernels
    bench_script.set_toggle(model, "fast-kernels", False)
    assert not model.runtime.fast_kernels
    images = torch.rand(1, 2, 3, 64, 64)
    assert not model.execution_policy(images).fast_kernels
    bench_script.set_toggle(model, "fast-kernels", True)
    assert model.runtime.fast_kernels and model.execution_policy(images).fast_kernels
    with pytest.raises(ValueError, match="unknown switch 'warp'"):
        bench_script.set_toggle(model, "warp", True)
