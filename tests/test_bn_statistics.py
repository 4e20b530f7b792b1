"""Train-mode BatchNorm statistics follow the authors' per-view calls (ModelConfig.train_bn_per_view).

The authors' code runs the FPN once per view (reference first, then the sources in order, batch B
each) and the CVPE camera encoder once per source view and direction (the reference warped onto the
source with the source's camera, then the source warped onto the reference with the reference's
camera). These tests write that computation out explicitly and compare features, stage outputs, the
loss and the BatchNorm running statistics after one train-mode forward.
"""

import copy
import dataclasses

import pytest
import torch
import torch.nn as nn
from helpers import make_inputs

from monomvsnet import ModelConfig, MonoMVSNet
from monomvsnet.models.execution import PLAIN, ExecutionPolicy
from monomvsnet.models.fpn import FPN4
from monomvsnet.models.mono import mono_prior
from monomvsnet.training.losses import LossConfig, MonoMVSLoss

B, V, H, W = 2, 3, 64, 64
TOL = dict(rtol=1e-4, atol=1e-5)  # float rounding (per-view calls sum the statistics in another order)


class PerViewFPN(nn.Module):
    """The authors' FPN loop written out: ``encode`` of the B*V batch runs one call per view."""

    def __init__(self, fpn: FPN4, views: int) -> None:
        super().__init__()
        self.fpn, self.views = fpn, views

    def encode(self, images: torch.Tensor, policy: ExecutionPolicy = PLAIN) -> list[torch.Tensor]:
        x = images.view(-1, self.views, *images.shape[1:])
        per_view = [self.fpn.encode(x[:, v], policy) for v in range(self.views)]  # reference first
        return [torch.stack(level, dim=1).flatten(0, 1) for level in zip(*per_view)]

    def decode(self, enc, policy: ExecutionPolicy = PLAIN):
        return self.fpn.decode(enc, policy)


class PerCallCameraEncoder(nn.Module):
    """The authors' camera-encoder calls written out, fed the one-call input ``[2 B S, ...]``.

    The first half holds the reference warped onto each source (pair index ``b * S + n``, with the
    source's camera), the second half each source warped onto the reference (reference's camera).
    """

    def __init__(self, encoder: nn.Module, sources: int) -> None:
        super().__init__()
        self.encoder, self.sources = encoder, sources
        self.calls = 0

    def forward(self, volume: torch.Tensor, camera: torch.Tensor) -> torch.Tensor:
        S, half = self.sources, volume.shape[0] // 2
        ref_on_src, src_on_ref = volume[:half], volume[half:]
        cam_src, cam_ref = camera[:half], camera[half:]
        out_a, out_b = [], []
        for n in range(S):  # per source view: first CVPE_ref, then CVPE_src, batch B each
            out_a.append(self.encoder(ref_on_src[n::S], cam_src[n::S]))
            out_b.append(self.encoder(src_on_ref[n::S], cam_ref[n::S]))
            self.calls += 2
        a = torch.stack(out_a, dim=1).flatten(0, 1)
        b = torch.stack(out_b, dim=1).flatten(0, 1)
        return torch.cat([a, b])


def _batch_gt():
    gts = [torch.full((B, H // 2 ** (3 - s), W // 2 ** (3 - s)), 600.0) for s in range(4)]
    return {"depth_gt": gts, "mask": [torch.ones_like(g) for g in gts]}


def _bn_buffers(module: nn.Module) -> dict[str, torch.Tensor]:
    return {k: v for k, v in module.state_dict().items() if "running_" in k}


def _explicit_reference(initial: MonoMVSNet) -> tuple[MonoMVSNet, FPN4, nn.Module, PerCallCameraEncoder]:
    """A copy of the initial model on the one-call code path, with the FPN and the camera encoder
    replaced by the explicit per-view / per-call computations above."""
    ref = copy.deepcopy(initial)
    ref.config = dataclasses.replace(ref.config, train_bn_per_view=False)
    ref.transformer.bn_per_view = False
    fpn = ref.feature
    ref.feature = PerViewFPN(fpn, V)
    cvpe = ref.transformer.FMT_with_CVPE
    cam = cvpe.cam_encode
    cvpe.cam_encode = PerCallCameraEncoder(cam, V - 1)
    return ref.train(), fpn, cam, cvpe.cam_encode


@pytest.fixture(scope="module")
def runs():
    torch.manual_seed(0)
    initial = MonoMVSNet(ModelConfig())
    images, K, E, rng = make_inputs(B, V, H, W, seed=2)
    loss_fn = MonoMVSLoss(LossConfig(use_rc=False))
    gt = _batch_gt()

    model = copy.deepcopy(initial).train()  # the default, train_bn_per_view=True
    feats = {}
    features = model._features
    model._features = lambda *a: feats.setdefault("f", features(*a))
    out = model(images, K, E, rng)
    loss = loss_fn(out, gt)["total"]

    ref, ref_fpn, ref_cam, per_call = _explicit_reference(initial)
    ref_out = ref(images, K, E, rng)
    ref_loss = loss_fn(ref_out, gt)["total"]

    batched = MonoMVSNet(ModelConfig(train_bn_per_view=False))
    batched.load_state_dict(initial.state_dict())
    batched.train()
    batched_out = batched(images, K, E, rng)
    batched_loss = loss_fn(batched_out, gt)["total"]
    return dict(
        initial=initial,
        inputs=(images, K, E, rng),
        model=model,
        feats=feats["f"],
        out=out,
        loss=loss,
        ref=ref,
        ref_fpn=ref_fpn,
        ref_cam=ref_cam,
        per_call=per_call,
        ref_out=ref_out,
        ref_loss=ref_loss,
        batched=batched,
        batched_out=batched_out,
        batched_loss=batched_loss,
    )


def test_default_is_per_view():
    assert ModelConfig().train_bn_per_view is True


def test_fpn_features_and_running_statistics_are_per_view(runs):
    """FPN features equal one FPN call per view on a deep copy of the initial FPN (reference first, the
    mono feature on the reference's coarsest map), and so do the FPN running means and variances."""
    initial, model = runs["initial"], runs["model"]
    images = runs["inputs"][0]
    fpn = copy.deepcopy(initial.feature).train()
    vit_down = copy.deepcopy(initial.vit_down).train()
    x = (images - initial.pixel_mean) / initial.pixel_std
    _, tokens = mono_prior(initial.mono, x[:, 0])
    mono_feat = vit_down(tokens)
    views = []
    for v in range(V):
        enc = fpn.encode(x[:, v])
        if v == 0:
            enc[3] = enc[3] + mono_feat
        views.append(fpn.decode(enc))
    explicit = [torch.stack(level, dim=1) for level in zip(*views)]
    for got, want in zip(runs["feats"], explicit):
        torch.testing.assert_close(got, want, **TOL)
    got_bn, want_bn = _bn_buffers(model.feature), _bn_buffers(fpn)
    assert got_bn.keys() == want_bn.keys() and len(got_bn) == 2 * 11
    for k in want_bn:
        torch.testing.assert_close(got_bn[k], want_bn[k], **TOL, msg=k)
    assert torch.equal(model.feature.conv0[0].bn.num_batches_tracked, torch.tensor(V))  # once per view


def test_stage_outputs_loss_and_all_running_statistics_match_explicit_per_view_calls(runs):
    """Whole train-mode forward: stage outputs, the summed cross-entropy and every BatchNorm buffer
    (FPN, camera encoder, vit_down, regularisers) equal the explicit per-view/per-call computation."""
    out, ref_out = runs["out"], runs["ref_out"]
    assert runs["per_call"].calls == 2 * (V - 1)
    for s, (a, b) in enumerate(zip(out["stages"], ref_out["stages"])):
        torch.testing.assert_close(a["hypotheses"], b["hypotheses"], **TOL, msg=f"stage {s}")
        torch.testing.assert_close(a["prob_volume"], b["prob_volume"], **TOL, msg=f"stage {s}")
        torch.testing.assert_close(a["depth_expectation"], b["depth_expectation"], **TOL, msg=f"stage {s}")
    torch.testing.assert_close(runs["loss"], runs["ref_loss"], **TOL)

    model, ref = runs["model"], runs["ref"]
    got = _bn_buffers(model)
    want = {f"feature.{k}": v for k, v in _bn_buffers(runs["ref_fpn"]).items()}
    want |= {f"transformer.FMT_with_CVPE.cam_encode.{k}": v for k, v in _bn_buffers(runs["ref_cam"]).items()}
    want |= {f"{k}": v for k, v in _bn_buffers(ref).items() if k.split(".")[0] in ("vit_down", "reg")}
    assert set(got) == set(want)
    for k in want:
        torch.testing.assert_close(got[k], want[k], **TOL, msg=k)
    cam_bn = model.transformer.FMT_with_CVPE.cam_encode.bn
    assert int(cam_bn.num_batches_tracked) == 2 * (V - 1)  # once per source view and direction


def test_batched_option_gives_other_statistics(runs):
    """train_bn_per_view=False normalises over all views at once: its running statistics and loss
    differ from the per-view ones (so the tests above can fail)."""
    model, batched = runs["model"], runs["batched"]
    got, other = _bn_buffers(model.feature), _bn_buffers(batched.feature)
    worst = max(float((got[k] - other[k]).abs().max()) for k in got)
    assert worst > 1e-3
    cam, cam_b = (m.transformer.FMT_with_CVPE.cam_encode.bn for m in (model, batched))
    assert not torch.allclose(cam.running_mean, cam_b.running_mean, **TOL)
    assert int(cam_b.num_batches_tracked) == 1
    assert int(batched.feature.conv0[0].bn.num_batches_tracked) == 1
    assert not torch.allclose(runs["loss"], runs["batched_loss"], **TOL)


def test_eval_mode_is_the_same_for_both_settings(runs):
    """In eval mode the option changes nothing, bit for bit."""
    initial = runs["initial"]
    a = copy.deepcopy(initial).eval()
    b = MonoMVSNet(ModelConfig(train_bn_per_view=False))
    b.load_state_dict(initial.state_dict())
    b.eval()
    with torch.no_grad():
        oa, ob = a(*runs["inputs"]), b(*runs["inputs"])
    for s, (x, y) in enumerate(zip(oa["stages"], ob["stages"])):
        assert torch.equal(x["prob_volume"], y["prob_volume"]), s
    assert torch.equal(oa["depth"], ob["depth"])


def test_batch_one_falls_back_for_the_camera_encoder(caplog):
    """Batch 1 cannot be normalised per camera (BatchNorm1d); the encoder then takes one call, with a
    warning, and the FPN still runs per view."""
    torch.manual_seed(0)
    net = MonoMVSNet().train()
    images, K, E, rng = make_inputs(1, V, H, W)
    with caplog.at_level("WARNING", logger="monomvsnet.models.cvpe"):
        out = net(images, K, E, rng)
    assert torch.isfinite(out["depth"]).all()
    assert "batch 1" in caplog.text
    assert int(net.transformer.FMT_with_CVPE.cam_encode.bn.num_batches_tracked) == 1
    assert int(net.feature.conv0[0].bn.num_batches_tracked) == V
