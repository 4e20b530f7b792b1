"""The whole network: state-dict contract, parameter counts, forward/backward, checkpoints, freezing."""

import pytest
import torch
from helpers import make_inputs, read_tsv

from monomvsnet import ModelConfig, MonoMVSNet
from monomvsnet.config.sections import WeightsSection
from monomvsnet.models.checkpoint import build_model, save_model_checkpoint


def _stage_loss(out):
    """A loss that touches every stage (later stages see earlier ones only through detached ranges)."""
    ce_like = sum(s["prob_volume"].clamp_min(1e-6).log().mean() for s in out["stages"])
    return ce_like + out["depth_expectation"].mean()


@pytest.fixture(scope="module")
def model():
    torch.manual_seed(0)
    return MonoMVSNet().eval()


def test_state_dict_matches_authors_checkpoint_listing(model):
    """Our state dict has exactly the authors' 772 keys, with the same shapes (identical names)."""
    ref = read_tsv("monomvsnet_state_dict.tsv")
    ours = {k: list(v.shape) for k, v in model.state_dict().items()}
    assert len(ours) == len(ref) == 772
    assert set(ours) == set(ref)
    assert {k: v for k, v in ours.items() if ref[k] != v} == {}


def test_backbones_map_onto_official_checkpoint_listings(model):
    """`mono.*` is depth_anything_v2_vits.pth and `edge.*` is TEED_model.pth, key for key."""
    for prefix, tsv in (("mono.", "depth_anything_v2_vits_state_dict.tsv"), ("edge.", "teed_state_dict.tsv")):
        ref = read_tsv(tsv)
        sub = {k[len(prefix) :]: list(v.shape) for k, v in model.state_dict().items() if k.startswith(prefix)}
        assert sub == ref


def test_parameter_counts(model):
    """27,677,943 parameters in total; 2,833,944 trainable with DA-V2 and TEED frozen."""
    assert sum(p.numel() for p in model.parameters()) == 27_677_943
    assert sum(p.numel() for p in model.trainable_parameters()) == 2_833_944
    frozen = sum(p.numel() for m in (model.mono, model.edge) for p in m.parameters())
    assert frozen == 24_785_089 + 58_910


@pytest.mark.parametrize("B,V,H,W", [(1, 2, 64, 64), (2, 3, 64, 128), (1, 4, 128, 64)])
def test_forward_backward_shapes(B, V, H, W):
    """Forward + backward run for several (B, V, H, W); outputs have the documented shapes."""
    torch.manual_seed(0)
    net = MonoMVSNet().train()
    images, K, E, rng = make_inputs(B, V, H, W)
    out = net(images, K, E, rng)
    for key in ("depth", "confidence", "depth_expectation", "mono_depth", "edge"):
        assert out[key].shape == (B, H, W), key
    assert len(out["stages"]) == 4
    for s, (stage, D) in enumerate(zip(out["stages"], (8, 8, 4, 4))):
        h, w = H // 2 ** (3 - s), W // 2 ** (3 - s)
        assert stage["hypotheses"].shape == stage["prob_volume"].shape == (B, D, h, w)
        assert stage["depth"].shape == stage["confidence"].shape == (B, h, w)
        assert torch.isfinite(stage["prob_volume"]).all()
    _stage_loss(out).backward()
    missing = [n for n, p in net.named_parameters() if p.requires_grad and p.grad is None]
    assert missing == []


def test_frozen_parts_get_no_gradient_and_stay_in_eval():
    """DA-V2 and TEED have requires_grad False, receive no .grad and stay in eval through train()."""
    torch.manual_seed(0)
    net = MonoMVSNet()
    net.train()
    assert net.training and not net.mono.training and not net.edge.training
    assert all(not m.training for m in net.mono.modules())
    images, K, E, rng = make_inputs(2, 2)
    out = net(images, K, E, rng)
    out["depth_expectation"].mean().backward()
    assert all(p.grad is None and not p.requires_grad for p in net.mono.parameters())
    assert all(p.grad is None and not p.requires_grad for p in net.edge.parameters())
    ids = {id(p) for p in net.trainable_parameters()}
    assert not ids & {id(p) for p in net.mono.parameters()}
    assert not ids & {id(p) for p in net.edge.parameters()}


def test_wta_depth_is_a_hypothesis_and_inside_stage1_range(model):
    """The WTA depth of each stage is one of its hypotheses; stage-1 hypotheses span the range."""
    images, K, E, rng = make_inputs(1, 3)
    with torch.no_grad():
        out = model(images, K, E, rng)
    for stage in out["stages"]:
        d = stage["depth"].unsqueeze(1)
        assert ((stage["hypotheses"] - d).abs().min(dim=1).values == 0).all()
    hyp = out["stages"][0]["hypotheses"]
    assert torch.allclose(hyp[:, 0].max(), torch.tensor(933.8))
    assert torch.allclose(hyp[:, -1].min(), torch.tensor(425.0))


def from_checkpoint(path, config: ModelConfig | None = None) -> MonoMVSNet:
    """build_model on a checkpoint alone: its stored model config (ours), else ``config`` or the released
    one (the authors'); a given ``config`` is built as it is."""
    weights = WeightsSection(checkpoint=str(path))
    return build_model(config, weights)


def test_checkpoint_round_trip_gives_identical_outputs(model, tmp_path):
    """save_model_checkpoint -> build_model restores the weights and the config exactly."""
    cfg = ModelConfig(ndepths=(16, 8, 4, 4))
    torch.manual_seed(1)
    net = MonoMVSNet(cfg).eval()
    path = tmp_path / "run.ckpt"
    save_model_checkpoint(net, path, epoch=3)
    loaded = from_checkpoint(path).eval()
    assert loaded.config == cfg
    images, K, E, rng = make_inputs(1, 3)
    with torch.no_grad():
        a, b = net(images, K, E, rng), loaded(images, K, E, rng)
    assert torch.equal(a["depth"], b["depth"]) and torch.equal(a["confidence"], b["confidence"])


def _authors_style_checkpoint(path, prefix="module."):
    """A file shaped like dtu_best.ckpt, built from the TSV names with random values."""
    g = torch.Generator().manual_seed(0)
    state = {}
    for key, shape in read_tsv("monomvsnet_state_dict.tsv").items():
        if key.endswith("num_batches_tracked"):
            state[prefix + key] = torch.tensor(100)
        elif key.endswith("running_var"):
            state[prefix + key] = torch.rand(shape, generator=g) + 0.5
        else:
            state[prefix + key] = torch.randn(shape, generator=g) * 0.05
    torch.save({"epoch": 14, "model": state, "optimizer": {}}, path)
    return state


def test_authors_checkpoint_format_loads(tmp_path):
    """A {'epoch','model','optimizer'} file with module.-prefixed TSV keys loads into the released config."""
    path = tmp_path / "dtu_best.ckpt"
    state = _authors_style_checkpoint(path)
    net = from_checkpoint(path)
    assert net.config == ModelConfig()
    assert torch.equal(net.state_dict()["vit_down.0.weight"], state["module.vit_down.0.weight"])


def test_bad_checkpoints_give_clear_errors(tmp_path):
    """Wrong shapes, missing keys, unexpected keys and non-checkpoint files name what is wrong."""
    path = tmp_path / "bad.ckpt"
    state = _authors_style_checkpoint(path, prefix="")
    state["feature.out1.weight"] = torch.zeros(3, 3)
    del state["reg.0.prob_conv.weight"]
    state["extra.weight"] = torch.zeros(1)
    torch.save({"model": state}, path)
    with pytest.raises(ValueError) as err:
        from_checkpoint(path)
    msg = str(err.value)
    assert "bad.ckpt" in msg and "feature.out1.weight" in msg and "reg.0.prob_conv.weight" in msg
    assert "extra.weight" in msg
    text = tmp_path / "notes.ckpt"
    text.write_text("not a checkpoint")
    with pytest.raises(ValueError, match="notes.ckpt"):
        from_checkpoint(text)
    with pytest.raises(FileNotFoundError, match="missing.ckpt"):
        from_checkpoint(tmp_path / "missing.ckpt")


def test_checkpoint_for_other_stage_configuration_is_rejected(tmp_path):
    """A checkpoint whose stage layout differs from the requested config fails naming the reg keys."""
    net = MonoMVSNet(ModelConfig(group_channels=(8, 8, 8, 8)))
    path = tmp_path / "g8.ckpt"
    save_model_checkpoint(net, path)
    with pytest.raises(ValueError, match=r"reg\.2\.conv0\.conv\.weight"):
        from_checkpoint(path, ModelConfig())


def test_input_validation_names_the_problem(model):
    """Sizes that are not multiples of 64, a single view, mismatched cameras and bad ranges are errors."""
    images, K, E, rng = make_inputs(1, 3, 64, 64)
    with pytest.raises(ValueError, match="multiples of 64"):
        model(torch.rand(1, 3, 3, 64, 96), K, E, rng)
    with pytest.raises(ValueError, match="at least one source"):
        model(images[:, :1], K[:, :1], E[:, :1], rng)
    with pytest.raises(ValueError, match="intrinsics"):
        model(images, K[:, :2], E, rng)
    with pytest.raises(ValueError, match="depth_range"):
        model(images, K, E, torch.tensor([[900.0, 400.0]]))


@pytest.mark.parametrize(
    "overrides",
    [
        dict(use_mono_feature=False),
        dict(use_cvpe=False),
        dict(use_attention=False, use_cvpe=False),
        dict(mono_sampling=False),
        dict(edge_guide=False),
        dict(mono_feature_views="all"),
        dict(cvpe_camera="legacy"),
        dict(input_norm="none", edge_input="bgr_mean"),
        dict(
            use_mono_feature=False,
            mono_sampling=False,
            return_mono_depth=False,
            use_attention=False,
            use_cvpe=False,
        ),
    ],
)
def test_ablation_switches_build_and_run(overrides):
    """Each Table 2/3 ablation switch builds only the modules it needs and runs forward + backward."""
    cfg = ModelConfig(**overrides)
    net = MonoMVSNet(cfg).train()
    assert (net.mono is None) == (not cfg.needs_mono)
    assert (net.edge is None) == (not cfg.needs_edge)
    assert (net.transformer is None) == (not cfg.use_attention)
    images, K, E, rng = make_inputs(2, 3)
    out = net(images, K, E, rng)
    _stage_loss(out).backward()
    assert all(p.grad is not None for p in net.trainable_parameters())


def test_vit_sizes_change_only_the_monocular_width():
    """ViT-B needs a 768-channel vit_down; everything after it is unchanged (paper Table 4)."""
    net = MonoMVSNet(ModelConfig(mono_encoder="vitb"))
    assert net.vit_down[0].in_channels == 768
    assert sum(p.numel() for p in net.reg.parameters()) == 778_208


def test_config_errors_name_the_field():
    """Invalid config values raise ValueError naming the field."""
    with pytest.raises(ValueError, match="mono_encoder"):
        ModelConfig(mono_encoder="vitg")
    with pytest.raises(ValueError, match="group_channels"):
        ModelConfig(group_channels=(8, 8, 3, 4))
    with pytest.raises(ValueError, match="ndepths"):
        ModelConfig(ndepths=(8, 2, 4, 4))
    with pytest.raises(ValueError, match="unknown model config"):
        ModelConfig.from_dict({"nviews": 5})


def test_batch_elements_are_independent(model):
    """Eval-mode outputs of a sample do not depend on the other samples of the batch."""
    images, K, E, rng = make_inputs(2, 3, seed=3)
    rng[1] = torch.tensor([300.0, 1200.0])
    with torch.no_grad():
        both = model(images, K, E, rng)
        one = model(images[1:], K[1:], E[1:], rng[1:])
    # The kernels split their sums differently for a batch of 2 and of 1: with random weights the
    # probabilities are near-uniform, so a rounding-level difference can flip the arg-max of a few pixels
    # to a neighbouring hypothesis (0.4 % here with one thread). Mixing the samples would change them all.
    for a, b in zip(both["stages"], one["stages"]):
        assert torch.allclose(a["prob_volume"][1], b["prob_volume"][0], atol=1e-4)
    same = torch.isclose(both["depth"][1], one["depth"][0], rtol=1e-4)
    assert same.float().mean() > 0.98
    assert torch.allclose(both["confidence"][1], one["confidence"][0], atol=1e-4)


def test_lean_inference_path_equals_autograd_path(model):
    """Without autograd the forward frees and reuses memory (reference-slice copies, in-place skip sums in
    the regulariser and the CVPE pathway, per-stage release); its outputs equal, bit for bit, the plain
    out-of-place computation that runs when gradients are enabled."""
    images, K, E, rng = make_inputs(1, 4, 128, 128, seed=5)
    with torch.inference_mode():
        lean = model(images, K, E, rng)
    with torch.enable_grad():
        plain = model(images.requires_grad_(), K, E, rng)
    assert plain["stages"][0]["prob_volume"].requires_grad  # the autograd path really ran
    for key in ("depth", "confidence", "depth_expectation", "mono_depth", "edge"):
        assert torch.equal(lean[key], plain[key]), key
    for s, (a, b) in enumerate(zip(lean["stages"], plain["stages"])):
        assert torch.equal(a["prob_volume"], b["prob_volume"]), s


def test_training_recomputation_changes_no_number(monkeypatch):
    """A train-mode step with every recomputed region forced on (the FPN's finest levels, each source's
    cost, the CVPE attention layers) and with all of them off: the same loss, the same gradient of every
    parameter and the same BatchNorm running statistics, bit for bit (no BatchNorm is inside a
    recomputed region, so none is updated twice)."""
    from monomvsnet.models.execution import RuntimeSettings

    inputs = make_inputs(B=2, V=3, H=64, W=128)

    def step(threshold):
        torch.manual_seed(0)
        net = MonoMVSNet().train()
        net.runtime = RuntimeSettings(
            recompute_min_pixels=threshold,
            recompute_min_elements=threshold,
            recompute_min_token_elements=threshold,
        )
        loss = _stage_loss(net(*inputs))
        loss.backward()
        grads = [p.grad for p in net.parameters() if p.requires_grad]
        stats = [b for name, b in net.named_buffers() if "running" in name]
        return loss.detach(), grads, stats

    recomputed, stored = step(0), step(1 << 62)
    assert torch.equal(recomputed[0], stored[0])
    assert len(recomputed[1]) > 100 and all(
        (a is None and b is None) or torch.equal(a, b) for a, b in zip(recomputed[1], stored[1])
    )
    assert all(torch.equal(a, b) for a, b in zip(recomputed[2], stored[2]))
