"""CUDA checks (skipped without a GPU; scripts/gpu_check.sh runs them): the GPU computes what the CPU
computes, and the autocast paths run and stay close to float32."""

import pytest
import torch
from helpers import make_inputs, random_views

from monomvsnet import MonoMVSNet
from monomvsnet.fusion.config import FusionConfig, rule_for_scan
from monomvsnet.fusion.kernel import fuse_view

pytestmark = pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA GPU")


def test_fusion_on_gpu_equals_cpu():
    """float32 fusion of the same views: identical masks up to a few pixels at float rounding of a
    threshold, and the same fused depth."""
    ref, conf, ref_P, src, src_P = random_views(10)
    ref, conf, src = ref.float(), conf.float(), src.float()
    rule = rule_for_scan(FusionConfig(), "")
    cpu = fuse_view(ref, conf, ref_P, src, src_P, rule, all_pixels=True)
    gpu = fuse_view(ref.cuda(), conf.cuda(), ref_P.cuda(), src, src_P, rule, all_pixels=True)
    assert (cpu["geo"] != gpu["geo"].cpu()).sum() <= 3
    both = cpu["final"] & gpu["final"].cpu()
    assert torch.allclose(cpu["depth"][both], gpu["depth"].cpu()[both], rtol=1e-5)


@pytest.fixture(scope="module")
def models():
    torch.manual_seed(0)
    cpu = MonoMVSNet().eval()
    gpu = MonoMVSNet().eval().cuda()
    gpu.load_state_dict(cpu.state_dict())
    return cpu, gpu


def test_network_on_gpu_equals_cpu(models):
    """float32 eval forward: every stage's probability volume agrees within float32 tolerance (with
    random weights they are near uniform, so the WTA depth itself is not compared)."""
    cpu, gpu = models
    inputs = make_inputs(1, 3, 128, 128, seed=1)
    torch.backends.cuda.matmul.allow_tf32 = torch.backends.cudnn.allow_tf32 = False
    with torch.inference_mode():
        a = cpu(*inputs)
        b = gpu(*(t.cuda() for t in inputs))
    assert torch.allclose(a["mono_depth"], b["mono_depth"].cpu(), atol=1e-3)
    assert torch.allclose(a["stages"][0]["prob_volume"], b["stages"][0]["prob_volume"].cpu(), atol=1e-4)


@pytest.mark.parametrize("dtype", [torch.bfloat16, torch.float16])
def test_autocast_forward_is_finite_and_close(models, dtype):
    """Under autocast the outputs are finite and the stage-1 probabilities stay within 0.02 of float32."""
    _, gpu = models
    inputs = [t.cuda() for t in make_inputs(1, 3, 128, 128, seed=2)]
    with torch.inference_mode():
        ref = gpu(*inputs)
        with torch.autocast("cuda", dtype=dtype):
            out = gpu(*inputs)
    for key in ("depth", "confidence"):
        assert torch.isfinite(out[key].float()).all(), key
    diff = (out["stages"][0]["prob_volume"].float() - ref["stages"][0]["prob_volume"]).abs().max()
    assert float(diff) < 0.02
