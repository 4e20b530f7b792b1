"""Every tensor of a GPU run follows its input's device: checked on the CPU with a stand-in accelerator.

tests/device_probe.py provides the stand-in: tensors on the probe device report ``device=meta`` and hold
real CPU values, and any op that mixes them with a CPU tensor of one or more dimensions raises
``DeviceMismatch`` (what CUDA refuses); ``test_probe_refuses_what_cuda_refuses`` checks the probe itself.
The probe device is not the CPU, so the model takes the paths a GPU takes (no oneDNN fast kernels, the
generic warping path), and values are there for every value-dependent step (``.item()``, boolean masks,
the monocular least-squares alignment, ``nonzero`` in fusion). Covered, each path with a planted CPU tensor
that must make it fail (``test_planted_cpu_tensor_fails``, ``test_planted_cpu_generator_fails``,
``test_planted_numpy_round_trip_fails``):

- the model forward in eval and train mode (train mode also backward), for the default configuration,
  each ablation switch of the paper (RMF, CA, CVPE, MDDS, EM) off, and the preset variants
  (``input_norm=none`` with ``ndepths=[16, 8, 4, 4]``, ``mono_feature_views=all``,
  ``cvpe_camera=legacy``, ``train_bn_per_view=false``), with batches of 1 source view and of several
  (the variants other than the default, and training with 5 views, are slow-marked);
- the loss (cross-entropy and the relative-consistency term, its pair sampling with a CPU generator and
  with none) and its backward;
- two optimiser steps of ``Trainer.train_step`` (the gradients are packed after the first and zeroed in
  place for the second) with a GradScaler that scales, unscales and steps;
- the inference runner's batch loop (``runner._run`` and its ``loop.infer_views``: the DataLoader,
  ``non_blocking`` copies to the device, the forward, ``.cpu()`` readback, the written views);
- the torch fusion kernel (``fuse_view``) with sources on the host and on the device.

Not covered here (and why); scripts/gpu_check.sh runs each of them on a GPU:

- pinned host buffers (``DataLoader(pin_memory=True)``): pinning needs a CUDA runtime; on this build
  ``Tensor.pin_memory()`` raises "Cannot access accelerator device when none is available". The loops
  run with ``pin_memory=False`` (their choice for a non-CUDA device).
- ``torch.autocast("cuda")``, GradScaler's fp16 overflow handling with real fp16 gradients, the CUDA
  allocator peak and ``torch.cuda.synchronize``: CUDA-only (``torch.autocast`` has no ``meta`` device
  type, so the trainer's autocast context is replaced by a null one here).
- a ``torch.Generator`` on the device (train.py's RC pair sampling): no generator exists for the probe
  device (``torch.Generator(device="meta")`` raises), so the loss runs with a CPU generator and with none.
- DDP/NCCL (``torchrun``): needs CUDA.
- PyTorch's FakeTensorMode with fake ``cuda`` tensors: on this CPU-only build the backward of such a tensor
  aborts the process ("PyTorch is not linked with support for cuda devices"), and fake tensors carry no
  values for the value-dependent steps above.
"""

from __future__ import annotations

import contextlib
import dataclasses
from pathlib import Path

import pytest
import torch
from device_probe import PROBE, DeviceMismatch, ProbeDevice, on_probe, to_probe
from helpers import cpu_run_overrides, make_inputs, random_views

import monomvsnet.fusion.kernel as fusion_kernel
import monomvsnet.inference.loop as inference_loop
import monomvsnet.inference.runner as runner
import monomvsnet.models.monomvsnet as network
import monomvsnet.models.stage as stage
import monomvsnet.sampling as sampling
import monomvsnet.training.losses as losses
import monomvsnet.training.trainer as trainer_module
from monomvsnet import ModelConfig, MonoMVSNet
from monomvsnet.eval.metrics import mvs_metrics
from monomvsnet.fusion.config import FusionConfig, rule_for_scan
from monomvsnet.inference.config import load_inference_config
from monomvsnet.models.checkpoint import build_model
from monomvsnet.training.config import load_run_config
from monomvsnet.training.losses import MonoMVSLoss
from monomvsnet.training.run import build_datasets
from monomvsnet.training.trainer import Trainer
from monomvsnet.utils.distributed import DistInfo

REPO = Path(__file__).resolve().parents[1]
SIZE = 64

# Each variant is a set of ModelConfig fields: the paper's ablation switches one at a time, and the
# presets' settings (configs/*.yaml: ndepths, input_norm; cvpe_camera=legacy for the released weights).
VARIANTS = {
    "default": {},
    "no_rmf": {"use_mono_feature": False},
    "no_ca": {"use_attention": False, "use_cvpe": False},
    "no_cvpe": {"use_cvpe": False},
    "no_mdds": {"mono_sampling": False},
    "no_em": {"edge_guide": False},
    "tnt_advanced": {"input_norm": "none", "ndepths": (16, 8, 4, 4)},
    "mono_feature_all_views": {"mono_feature_views": "all"},
    "legacy_cvpe_camera": {"cvpe_camera": "legacy"},
    "bn_all_views": {"train_bn_per_view": False},
}


pytestmark = pytest.mark.usefixtures("one_torch_thread")  # see conftest.one_torch_thread


# ------------------------------------------------------------------------------------------ the probe


def test_probe_refuses_what_cuda_refuses():
    """On the probe device: a factory call and a non-blocking copy land there with their values; an op with
    a host tensor of one or more dimensions (made without ``device=``, or a NumPy round trip) raises, a 0-dim
    host tensor is allowed (as CUDA allows it), and so are copies back to the host."""
    with ProbeDevice():
        x = torch.arange(3, device=PROBE, dtype=torch.float32)
        y = torch.tensor([1.0, 2.0, 4.0], device=PROBE) + torch.ones(3).to(PROBE, non_blocking=True)
        assert on_probe([x, y, x * y]) and x.device == PROBE
        assert (x * y).cpu().tolist() == [0.0, 3.0, 10.0]
        assert (x + torch.tensor(2.0)).cpu().tolist() == [2.0, 3.0, 4.0]
        with pytest.raises(DeviceMismatch, match="a cpu tensor of shape \\(3,\\)"):
            x + torch.ones(3)
        with pytest.raises(DeviceMismatch, match="a cpu tensor of shape \\(3,\\)"):
            torch.where(x > 0, x, torch.zeros(3))
        with pytest.raises(DeviceMismatch):
            x + torch.from_numpy(x.cpu().numpy())
        with pytest.raises(DeviceMismatch, match="generator"):
            torch.rand(3, device=PROBE, generator=torch.Generator())
    assert not on_probe(torch.ones(3) + 1)


def _model(variant: str) -> MonoMVSNet:
    torch.manual_seed(0)
    return MonoMVSNet(ModelConfig(**VARIANTS[variant]))


def forward_on_probe(variant: str, train: bool, batch: int, views: int) -> dict:
    """The model's forward on the probe device (train mode: with autograd and the backward)."""
    model, inputs = _model(variant).train(train), make_inputs(batch, views, SIZE, SIZE, seed=1)
    with ProbeDevice(), torch.set_grad_enabled(train):
        model = to_probe(model)
        out = model(*to_probe(inputs))
        assert on_probe(out)
        if train:
            (out["depth_expectation"].mean() + sum(s["prob_volume"].mean() for s in out["stages"])).backward()
            grads = [p.grad for p in model.trainable_parameters()]
            assert grads and all(g is not None for g in grads) and on_probe(grads)
    return out


@pytest.mark.parametrize(
    "variant", [v if v == "default" else pytest.param(v, marks=pytest.mark.slow) for v in VARIANTS]
)
@pytest.mark.parametrize("train", [False, True], ids=["eval", "train"])
def test_forward_stays_on_the_device(variant, train):
    """Every output of the forward (and, in train mode, every gradient) lies on the input's device, and no
    op on the way saw a CPU tensor, for each ablation switch and preset variant (2 samples x 3 views; the
    variants other than the default are slow-marked: about 2 s each on the 2-core CI machine)."""
    forward_on_probe(variant, train, 2, 3)


@pytest.mark.parametrize(
    "train, batch, views",
    [(False, 1, 2), (True, 1, 2), (False, 2, 5), pytest.param(True, 2, 5, marks=pytest.mark.slow)],
    ids=["eval-1-2", "train-1-2", "eval-2-5", "train-2-5"],
)
def test_forward_batches_of_one_and_several_sources(batch, views, train):
    """One source view (B=1, V=2) and several (B=2, V=5): the forward and backward stay on the device
    (train mode with 5 views is slow-marked, about 4 s; the default variant's test trains with 3)."""
    forward_on_probe("default", train, batch, views)


def test_device_path_computes_the_cpu_values():
    """The probe device runs the non-CPU code paths (generic warping, no oneDNN kernels): its monocular
    depth and stage-1 probabilities equal the CPU forward's within float32 tolerance."""
    model, inputs = _model("default").eval(), make_inputs(1, 3, SIZE, SIZE, seed=2)
    with torch.no_grad():
        cpu = model(*inputs)
    with ProbeDevice(), torch.no_grad():
        probe = to_probe(model)(*to_probe(inputs))
        mono, prob = probe["mono_depth"].cpu(), probe["stages"][0]["prob_volume"].cpu()
    assert torch.allclose(cpu["mono_depth"], mono, atol=1e-4)
    assert torch.allclose(cpu["stages"][0]["prob_volume"], prob, atol=1e-5)


# ------------------------------------------------------------------------------------------ loss


def _loss_batch(B: int, out: dict, generator_seed: int = 0) -> dict:
    """Per-stage GT depths inside each stage's hypothesis range and masks with some invalid pixels."""
    g = torch.Generator().manual_seed(generator_seed)
    gt, mask = [], []
    for s in out["stages"]:
        hyp = s["hypotheses"].detach().cpu()
        lo, hi = hyp.amin(1), hyp.amax(1)
        gt.append(lo + (hi - lo) * torch.rand(lo.shape, generator=g))
        mask.append((torch.rand(lo.shape, generator=g) > 0.2).float())
    return {"depth_gt": gt, "mask": mask}


def loss_on_probe(generator: str = "cpu") -> dict:
    """The forward, MonoMVSLoss (CE + RC) and its backward on the probe device."""
    model, inputs = _model("default").train(), make_inputs(2, 2, SIZE, SIZE, seed=3)
    gen = torch.Generator().manual_seed(0) if generator == "cpu" else None
    with ProbeDevice():
        model = to_probe(model)
        pred = model(*to_probe(inputs))
        batch = to_probe(_loss_batch(2, pred))
        values = MonoMVSLoss(generator=gen)(pred, batch)
        assert on_probe(values) and values["rc"].item() >= 0.0
        values["total"].backward()
        assert on_probe([p.grad for p in model.trainable_parameters()])
    return values


@pytest.mark.parametrize("generator", ["cpu", "none"])
def test_loss_and_backward_stay_on_the_device(generator):
    """Every loss term and every gradient lies on the device; the RC pairs drawn with a CPU generator are
    moved to the device explicitly, and drawn on the device without one."""
    values = loss_on_probe(generator)
    assert torch.isfinite(values["total"].cpu())


# ------------------------------------------------------------------------------------------ trainer


@pytest.fixture(scope="module")
def scene(synthetic_scene):
    layouts = ("dtu_training", "generic")
    return synthetic_scene(seed=0, num_views=4, width=SIZE, height=SIZE, layouts=layouts, lights=1)


def trainer_steps(scene, run_dir) -> list[dict]:
    """Two ``Trainer.train_step`` calls on the probe device with an fp16-style GradScaler (scaling on)."""
    extra = ("log.summary_every=1", "train.batch_size=2")
    cfg = load_run_config(None, cpu_run_overrides(scene / "dtu_training", run_dir, *extra))
    train_set, _ = build_datasets(cfg)
    model = build_model(cfg.model, cfg.weights, seed=cfg.train.seed)
    batch = torch.utils.data.default_collate([train_set[0], train_set[1]])
    with ProbeDevice():
        loss = MonoMVSLoss(cfg.loss, torch.Generator())
        trainer = Trainer(cfg, model, loss, train_set, metrics_fn=mvs_metrics, dist=DistInfo(device=PROBE))
        trainer.scaler = torch.amp.GradScaler(PROBE.type, init_scale=2.0**8)
        # torch.autocast has no "meta" device type, not even disabled (autocast is run by gpu_check.sh).
        trainer._autocast = contextlib.nullcontext
        assert trainer.scaler.is_enabled()
        records = [trainer.train_step(batch) for _ in range(2)]
        assert trainer._grads_packed and on_probe([p.grad for p in trainer.params])
        assert on_probe(list(trainer.optimizer.state_dict()["state"][0].values())[1:])
        trainer.close()
    return records


def test_optimizer_steps_with_packed_gradients_and_grad_scaler(scene, tmp_path):
    """Two optimiser steps (the second with the packed, in-place zeroed gradients) with a GradScaler:
    gradients, Adam's state and the scaler's tensors stay on the device, and both steps were taken."""
    records = trainer_steps(scene, tmp_path / "run")
    assert [r["step"] for r in records] == [1, 2]
    assert all(torch.isfinite(torch.tensor(r["total"])) for r in records)


# ------------------------------------------------------------------------------------------ inference


def inference_on_probe(scene, out_dir) -> dict:
    """The inference runner's loop (``runner._run``) with the probe device as the device."""
    cfg = load_inference_config(
        REPO / "configs" / "generic_test.yaml",
        [f"dataset.root={scene / 'generic'}", f"output_dir={out_dir}", "weights.random=true"]
        + ["num_workers=0", "batch_size=2"],
    )
    staging = out_dir.parent / (out_dir.name + ".staging")
    staging.mkdir()
    with ProbeDevice():
        summary = runner._run(cfg, staging, DistInfo(device=PROBE), PROBE, out_dir)
    return summary


def test_inference_loop_stays_on_the_device(scene, tmp_path):
    """Every view of the synthetic scene is inferred on the device and written (depth read back to the
    host), with no op in the loop seeing a CPU tensor."""
    summary = inference_on_probe(scene, tmp_path / "out")
    assert summary["views"] == 4
    assert len(list((tmp_path / "out" / "generic" / "depth_est").glob("*.pfm"))) == 4


# ------------------------------------------------------------------------------------------ fusion


def fusion_on_probe(sources_on_device: bool) -> dict:
    """``fuse_view`` on the probe device, the sources on the host (as fusion.py passes them) or on it."""
    ref, conf, ref_P, src, src_P = random_views(6)
    ref, conf, src = ref.float(), conf.float(), src.float()
    rule = rule_for_scan(FusionConfig(), "")
    cpu = fusion_kernel.fuse_view(ref, conf, ref_P, src, src_P, rule, all_pixels=True)
    with ProbeDevice():
        args = to_probe((ref, conf, ref_P)) + (to_probe((src, src_P)) if sources_on_device else (src, src_P))
        out = fusion_kernel.fuse_view(*args, rule, all_pixels=True)
        assert on_probe(out)
        out = {k: v.cpu() for k, v in out.items()}
    for key in ("photo", "geo", "final"):
        assert torch.equal(cpu[key], out[key]), key
    assert torch.equal(cpu["depth"], out["depth"])
    return out


@pytest.mark.parametrize("sources_on_device", [False, True], ids=["host_sources", "device_sources"])
def test_fusion_kernel_stays_on_the_device(sources_on_device):
    """The fusion masks and fused depth are computed on the device and equal the CPU's exactly."""
    out = fusion_on_probe(sources_on_device)
    assert out["final"].any()


# ------------------------------------------------------------------------------------------ planted bugs


def _plant(monkeypatch, module, name: str, where: str = "result") -> None:
    """Wrap ``module.name`` so that a CPU tensor made without ``device=`` joins its tensor result."""
    original = getattr(module, name)

    def planted(*args, **kwargs):
        out = original(*args, **kwargs)
        if isinstance(out, dict):
            key = next(k for k, v in out.items() if isinstance(v, torch.Tensor))
            return {**out, key: out[key] + torch.zeros(1, dtype=out[key].dtype)}
        if isinstance(out, tuple):
            return (out[0] + torch.zeros(1, dtype=out[0].dtype), *out[1:])
        return out + torch.zeros(1, dtype=out.dtype)

    monkeypatch.setattr(module, name, planted)


def _eval_forward(scene, tmp):
    return forward_on_probe("default", False, 1, 2)


def _plant_host_gradient_buffer(monkeypatch) -> None:
    """``pack_gradients`` with its flat buffer made without ``device=`` (on the host)."""

    def packed_on_the_host(params):
        members = [p for p in params if p.grad is not None]
        flat = torch.empty(sum(p.numel() for p in members), dtype=members[0].grad.dtype)
        offset = 0
        for p in members:
            view = flat[offset : offset + p.numel()].view_as(p)
            view.copy_(p.grad)
            p.grad = view
            offset += p.numel()
        return bool(members)

    monkeypatch.setattr(trainer_module, "pack_gradients", packed_on_the_host)


class _HostTensorInBackward(torch.autograd.Function):
    """Identity forward; the backward adds a CPU tensor made without ``device=`` to the gradient."""

    @staticmethod
    def forward(ctx, x):
        return x.view_as(x)

    @staticmethod
    def backward(ctx, grad):
        return grad + torch.zeros(1, dtype=grad.dtype)


def _plant_in_backward(monkeypatch) -> None:
    original = stage.fused_cost_volume
    monkeypatch.setattr(
        stage, "fused_cost_volume", lambda *a, **k: _HostTensorInBackward.apply(original(*a, **k))
    )


def _plant_result(module, name: str):
    return lambda monkeypatch: _plant(monkeypatch, module, name)


PLANTS = {
    # path: (how to plant the CPU tensor, how to run the path)
    "eval_forward_hypotheses": (_plant_result(network, "initial_hypotheses"), _eval_forward),
    "eval_forward_alignment": (_plant_result(sampling, "align_mono"), _eval_forward),
    "eval_forward_several_sources": (
        _plant_result(network, "refined_hypotheses"),
        lambda s, t: forward_on_probe("default", False, 2, 5),
    ),
    "train_forward_cost_volume": (
        _plant_result(stage, "fused_cost_volume"),
        lambda s, t: forward_on_probe("no_em", True, 1, 2),
    ),
    "train_backward": (_plant_in_backward, lambda s, t: forward_on_probe("default", True, 1, 2)),
    "loss_cross_entropy": (_plant_result(losses, "cross_entropy_loss"), lambda s, t: loss_on_probe("cpu")),
    "loss_rc_pairs": (_plant_result(losses, "_random_valid_pixels"), lambda s, t: loss_on_probe("none")),
    "optimizer_clip_norm": (
        _plant_result(torch.nn.utils, "clip_grad_norm_"),
        lambda s, t: trainer_steps(s, t / "run"),
    ),
    "optimizer_gradient_packing": (_plant_host_gradient_buffer, lambda s, t: trainer_steps(s, t / "run")),
    "inference_confidence": (
        _plant_result(inference_loop, "final_confidence"),
        lambda s, t: inference_on_probe(s, t / "out"),
    ),
    "fusion_host_sources": (
        _plant_result(fusion_kernel, "reproject_sources"),
        lambda s, t: fusion_on_probe(False),
    ),
    "fusion_device_sources": (
        _plant_result(fusion_kernel, "reproject_sources"),
        lambda s, t: fusion_on_probe(True),
    ),
}


@pytest.mark.parametrize("path", list(PLANTS))
def test_planted_cpu_tensor_fails(path, scene, tmp_path, monkeypatch):
    """A CPU tensor made without ``device=`` inside each covered path (a function's result, the backward,
    the packed gradient buffer) makes that path raise, so each test above fails on such a bug."""
    plant, run = PLANTS[path]
    plant(monkeypatch)
    # A host gradient buffer is refused by PyTorch itself (a parameter's grad must share its device), as on
    # CUDA; every other plant by the probe.
    error = RuntimeError if path == "optimizer_gradient_packing" else DeviceMismatch
    with pytest.raises(error, match="cpu tensor|gradient with device type 'cpu'"):
        run(scene, tmp_path)


def test_planted_cpu_generator_fails(monkeypatch):
    """A CPU generator used for a draw on the device (instead of drawing on the host and moving) raises."""

    def on_the_device(valid, count, generator):
        keys = torch.rand(valid.shape, generator=generator, device=valid.device)
        return torch.topk(torch.where(valid, keys, torch.full_like(keys, -1.0)), count, dim=1).indices

    monkeypatch.setattr(losses, "_random_valid_pixels", on_the_device)
    with pytest.raises(DeviceMismatch, match="generator"):
        loss_on_probe("cpu")


def test_planted_numpy_round_trip_fails(monkeypatch):
    """A NumPy round trip inside the forward (``torch.from_numpy(x.cpu().numpy())``) raises at its next op."""
    original = sampling.refined_hypotheses

    def via_numpy(*args, **kwargs):
        out = original(*args, **kwargs)
        return torch.from_numpy(out.cpu().numpy()) * 1.0 + out

    monkeypatch.setattr(network, "refined_hypotheses", via_numpy)
    with pytest.raises(DeviceMismatch):
        forward_on_probe("default", False, 1, 2)


def test_variants_cover_the_presets():
    """Every ModelConfig value that a shipped preset (configs/*.yaml) sets is the default or a variant's."""
    import yaml

    defaults = {f.name: f.default for f in dataclasses.fields(ModelConfig)}
    covered = {(k, v) for k, v in defaults.items()} | {
        (k, v) for var in VARIANTS.values() for k, v in var.items()
    }
    for path in sorted((REPO / "configs").glob("*.yaml")):
        model = (yaml.safe_load(path.read_text()) or {}).get("model") or {}
        for key, value in model.items():
            value = tuple(value) if isinstance(value, list) else value
            assert (key, value) in covered, (path.name, key, value)
