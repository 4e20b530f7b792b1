"""Training: configs, the generic Trainer, overfitting, exact resume, TensorBoard, checkpoints, bad configs.

Runs on a 64x64 synthetic scene (4 views, DTU-training layout) with random frozen backbones, on one
torch thread: on a shared 2-core machine two OpenMP threads are many times slower than one.
"""

import logging
import math

import pytest
import torch
from helpers import cpu_run_overrides as overrides
from torch.utils.data import ConcatDataset, Subset, default_collate

from monomvsnet.config.io import ConfigError
from monomvsnet.eval.metrics import depth_error_metrics, mvs_metrics
from monomvsnet.models.checkpoint import build_model
from monomvsnet.models.weights import load_torch_file
from monomvsnet.training.checkpoints import list_checkpoints
from monomvsnet.training.config import RunConfig, check_run_config, load_run_config
from monomvsnet.training.losses import MonoMVSLoss
from monomvsnet.training.run import build_datasets, build_trainer, main, prepare
from monomvsnet.training.run import main as train_main
from monomvsnet.training.trainer import MODEL_INPUTS, Trainer, warmup_multistep

SIZE = 64


pytestmark = pytest.mark.usefixtures("one_torch_thread")  # see conftest.one_torch_thread


@pytest.fixture(scope="module")
def scene(synthetic_scene):
    root = synthetic_scene(seed=0, num_views=4, width=SIZE, height=SIZE, layouts=("dtu_training",), lights=1)
    return root / "dtu_training"


# ---------------------------------------------------------------------------- configs
def test_shipped_configs_hold_the_authors_schedule():
    """dtu.yaml / blendedmvs_ft.yaml / synthetic.yaml parse, and carry the reference schedule and sizes."""
    dtu = load_run_config("configs/dtu.yaml")
    t = dtu.train
    assert (t.lr, t.weight_decay, t.epochs, t.milestones, t.lr_gamma) == (1e-3, 1e-4, 15, (10, 12, 14), 0.5)
    assert (t.warmup_iters, t.warmup_factor, t.batch_size) == (500, pytest.approx(1 / 3), 4)
    assert dtu.data.train.fields["num_views"] == 5 and dtu.model.ndepths == (8, 8, 4, 4)
    assert dtu.model.input_norm == "imagenet" and dtu.data.train.fields["root"] == "???"
    bld = load_run_config("configs/blendedmvs_ft.yaml")
    assert bld.train.milestones == (6, 8, 10, 12) and bld.model.input_norm == "none"
    assert bld.data.train.fields["num_views"] == 9 and bld.weights.checkpoint == "???"
    syn = load_run_config("configs/synthetic.yaml")
    assert syn.weights.random and syn.data.train.name == "dtu_train"


def test_required_values_of_shipped_config_are_named():
    """The DTU config without a dataset root and weight paths fails naming every missing key."""
    with pytest.raises(ConfigError) as err:
        prepare(["--config", "configs/dtu.yaml"])
    for key in ("data.train.root", "weights.mono", "weights.edge"):
        assert key in str(err.value)


def test_booleans_switch_both_ways(scene, tmp_path):
    """Booleans that default to true or false can be set either way from the command line."""
    cfg = load_run_config(None, overrides(scene, tmp_path, "log.progress=true", "model.use_cvpe=false"))
    assert cfg.log.progress is True and cfg.model.use_cvpe is False
    assert load_run_config(None, ["model.use_cvpe=true", "weights.random=false"]).model.use_cvpe


@pytest.mark.parametrize(
    "extra, key",
    [
        (["train.lr_typo=1"], "train.lr_typo"),
        (["train.batch_size=four"], "train.batch_size"),
        (["data.train.num_view=3"], "data.train.num_view"),
        (["data.train.root=/does/not/exist"], "data.train.root"),
        (["weights.random=false", "weights.mono=/nope/dav2.pth"], "weights.mono"),
        (["weights.random=false"], "weights.mono"),
        (["data.train.num_views=5"], "data.train.num_views"),  # 3 sources per view
        (["compute.autocast=fp8"], "compute.autocast"),
        (["weights.mono=/some/dav2.pth"], "weights.mono"),  # contradicts random_backbones
    ],
)
def test_bad_config_fails_before_any_work_naming_the_key(scene, tmp_path, monkeypatch, extra, key):
    """Unknown key, wrong type, missing dataset root or weight file, too many views: a ConfigError naming
    the key, raised before a model is built or the run folder is written."""

    def no_model(*args, **kwargs):
        raise AssertionError("a model was built for a bad configuration")

    monkeypatch.setattr("monomvsnet.training.run.build_model", no_model)
    run_dir = tmp_path / "run"
    with pytest.raises(ConfigError) as err:
        main(overrides(scene, run_dir, *extra))
    assert key in str(err.value)
    assert not run_dir.exists()


def test_resume_needs_a_run_folder_with_checkpoints(tmp_path):
    """--resume on a folder without config.yaml and checkpoints, or together with --config, is an error."""
    with pytest.raises(ConfigError, match="no config.yaml or no checkpoints"):
        prepare(["--resume", str(tmp_path)])
    with pytest.raises(ConfigError, match="overrides only"):
        prepare(["--resume", str(tmp_path), "--config", "configs/dtu.yaml"])


def test_missing_weights_fail_before_data_loading(scene, tmp_path, monkeypatch):
    """A missing weight file is reported before any dataset is opened (even with a broken dataset)."""
    monkeypatch.setattr("monomvsnet.training.run.build_datasets", lambda cfg: pytest.fail("data was loaded"))
    argv = overrides(scene, tmp_path, "weights.random=false", "weights.edge=/nope/teed.pth")
    with pytest.raises(ConfigError, match="weights.mono"):
        main(argv)


# ---------------------------------------------------------------------------- generic trainer (toy model)
class Toy(torch.nn.Module):
    def __init__(self, unused: bool = False) -> None:
        super().__init__()
        self.lin = torch.nn.Linear(2, 1)
        self.extra = torch.nn.Linear(2, 1) if unused else None

    def forward(self, x):
        return {"y": self.lin(x)}


def toy_cfg(tmp_path, *extra: str) -> RunConfig:
    return load_run_config(None, [f"log.run_dir='{tmp_path}'", "log.progress=false", *extra])


TOY_DATA = [{"x": torch.tensor([float(i), 1.0]), "t": torch.tensor([2.0 * i])} for i in range(8)]


def toy_loss(pred, batch):
    return {"total": ((pred["y"][:, 0] - batch["t"]) ** 2).mean()}


def test_nonfinite_steps_are_skipped_then_stop(tmp_path, caplog):
    """A NaN loss skips the step (weights unchanged, logged), a good step resets the count, and
    train.max_nonfinite_steps consecutive failures stop the run."""
    calls = []

    def loss(pred, batch):
        calls.append(1)
        out = toy_loss(pred, batch)
        return {"total": out["total"] * (math.nan if len(calls) != 2 else 1.0)}

    cfg = toy_cfg(tmp_path, "train.max_nonfinite_steps=3", "train.batch_size=2")
    model = Toy()
    before = [p.detach().clone() for p in model.parameters()]
    trainer = Trainer(cfg, model, loss, TOY_DATA, model_inputs=("x",))
    with caplog.at_level(logging.WARNING), pytest.raises(FloatingPointError, match="3 consecutive"):
        trainer.fit()
    assert len(trainer.history) == 5 and "step skipped" in caplog.text  # NaN, good, NaN, NaN, NaN -> stop
    after = list(model.parameters())
    assert not all(torch.equal(a, b) for a, b in zip(before, after))  # the good step was taken
    assert all(torch.isfinite(p).all() for p in after)


def test_unused_parameters_fail_loudly(tmp_path):
    """A trainable parameter that gets no gradient is an error naming it (DDP runs without
    find_unused_parameters)."""
    trainer = Trainer(toy_cfg(tmp_path), Toy(unused=True), toy_loss, TOY_DATA, model_inputs=("x",))
    with pytest.raises(RuntimeError, match="extra.weight"):
        trainer.fit()


def test_amp_on_cpu_warns_and_uses_float32(tmp_path, caplog):
    """compute.autocast=bf16/fp16 on the CPU logs a warning and trains in float32 without a GradScaler."""
    with caplog.at_level(logging.WARNING):
        trainer = Trainer(
            toy_cfg(tmp_path, "compute.autocast=fp16"), Toy(), toy_loss, TOY_DATA, model_inputs=("x",)
        )
    assert "needs CUDA" in caplog.text
    assert trainer.amp_dtype is None and not trainer.scaler.is_enabled()


def test_lr_schedule_warmup_and_milestones(tmp_path):
    """LR factor: 1/3 at iteration 0, linear to 1 at 500, halved at each milestone epoch; the trainer
    steps it every iteration."""
    f = warmup_multistep(100, (10, 12, 14), 0.5, 500, 1 / 3)
    assert f(0) == pytest.approx(1 / 3) and f(250) == pytest.approx(2 / 3) and f(500) == 1.0
    assert (f(999), f(1000), f(1199), f(1200), f(1400)) == (1.0, 0.5, 0.5, 0.25, 0.125)
    cfg = toy_cfg(tmp_path, "train.warmup_iters=4", "train.milestones=[1]", "train.epochs=2", "train.lr=0.3")
    history = Trainer(cfg, Toy(), toy_loss, TOY_DATA, model_inputs=("x",)).fit()
    g = warmup_multistep(2, (1,), 0.5, 4, 1 / 3)  # 8 samples, batch 4 -> 2 steps per epoch
    assert [r["lr"] for r in history] == pytest.approx([0.3 * g(i) for i in range(4)])


def test_adam_is_multi_tensor_with_the_per_parameter_steps(tmp_path):
    """The trainer's Adam is PyTorch's multi-tensor (foreach) form, also on the CPU where it is not
    PyTorch's default, and takes the steps of the per-parameter form bit for bit (weight decay on)."""
    runs = []
    for foreach in (True, False):
        cfg = toy_cfg(
            tmp_path / str(foreach), "train.batch_size=2", "train.epochs=3", "train.weight_decay=0.01"
        )
        torch.manual_seed(0)
        trainer = Trainer(cfg, Toy(), toy_loss, TOY_DATA, model_inputs=("x",))
        assert all(g["foreach"] for g in trainer.optimizer.param_groups)
        for group in trainer.optimizer.param_groups:
            group["foreach"] = foreach
        runs.append((trainer.fit(), [p.detach().clone() for p in trainer.model.parameters()]))
    assert len(runs[0][0]) == 12 and runs[0][0] == runs[1][0]
    assert all(torch.equal(a, b) for a, b in zip(runs[0][1], runs[1][1]))
    # A checkpoint whose optimiser groups say otherwise (older ones say None) does not turn it off.
    state = trainer.state_dict()
    for group in state["optimizer"]["param_groups"]:
        group["foreach"] = None
    resumed = Trainer(toy_cfg(tmp_path / "resumed"), Toy(), toy_loss, TOY_DATA, model_inputs=("x",))
    resumed.load_state_dict(state)
    assert all(g["foreach"] is True for g in resumed.optimizer.param_groups)


class Deep(torch.nn.Module):
    """Toy's task through a few layers (several gradients to pack)."""

    def __init__(self) -> None:
        super().__init__()
        self.layers = torch.nn.Sequential(
            torch.nn.Linear(2, 8),
            torch.nn.Tanh(),
            torch.nn.Linear(8, 8),
            torch.nn.Tanh(),
            torch.nn.Linear(8, 1),
        )

    def forward(self, x):
        return {"y": self.layers(x)}


def test_gradients_are_packed_into_one_block_with_the_same_steps(tmp_path, monkeypatch):
    """After the first step every gradient is a view of one flat buffer (zeroed in place from then on), and
    the run takes the steps of the unpacked one (fresh gradients every step) bit for bit."""
    import monomvsnet.training.trainer as trainer_module

    def run(folder):
        cfg = toy_cfg(tmp_path / folder, "train.batch_size=2", "train.epochs=3", "train.weight_decay=0.01")
        torch.manual_seed(0)
        trainer = Trainer(cfg, Deep(), toy_loss, TOY_DATA, model_inputs=("x",))
        return trainer, trainer.fit()

    packed, history = run("packed")
    storages = {p.grad.untyped_storage().data_ptr() for p in packed.params}
    assert len(packed.params) == 6 and len(storages) == 1 and packed._grads_packed
    monkeypatch.setattr(trainer_module, "pack_gradients", lambda params: False)
    plain, plain_history = run("plain")
    assert len({p.grad.untyped_storage().data_ptr() for p in plain.params}) == 6  # really unpacked
    assert len(history) == 12 and history == plain_history
    assert all(torch.equal(a, b) for a, b in zip(packed.params, plain.params))


def test_pack_gradients_keeps_values_and_skips_what_it_cannot_view():
    """pack_gradients moves each contiguous gradient into one buffer with its values; a parameter without
    a gradient, or with a gradient in another layout, keeps what it has; nothing to move returns False."""
    from monomvsnet.training.trainer import pack_gradients

    a, b, c, none = (torch.nn.Parameter(torch.zeros(s)) for s in ((2, 3), (4,), (3, 2), (5,)))
    assert not pack_gradients([a, b, c, none])
    a.grad, b.grad = torch.randn(2, 3), torch.randn(4)
    c.grad = torch.randn(2, 3).t()  # not contiguous
    want = [a.grad.clone(), b.grad.clone(), c.grad.clone()]
    c_storage = c.grad.untyped_storage().data_ptr()
    assert pack_gradients([a, b, c, none])
    assert a.grad.untyped_storage().data_ptr() == b.grad.untyped_storage().data_ptr() != c_storage
    assert c.grad.untyped_storage().data_ptr() == c_storage and none.grad is None
    assert all(torch.equal(g, w) for g, w in zip((a.grad, b.grad, c.grad), want))


# ---------------------------------------------------------------------------- MonoMVSNet on the scene
def test_optimizer_holds_exactly_the_trainable_parameters(scene, tmp_path):
    """With the released configuration the optimiser holds the 2,833,944 trainable parameters and no
    frozen (Depth Anything V2, TEED) one."""
    trainer = build_trainer(load_run_config(None, overrides(scene, tmp_path)))
    held = [p for g in trainer.optimizer.param_groups for p in g["params"]]
    assert {id(p) for p in held} == {id(p) for p in trainer.model.trainable_parameters()}
    assert sum(p.numel() for p in held) == 2_833_944
    frozen = {id(p) for m in trainer.model.frozen_modules() for p in m.parameters()}
    assert not frozen & {id(p) for p in held}
    trainer.close()


def test_overfit_few_samples(scene, tmp_path):
    """On two fixed (val-mode) samples, 40 steps halve the loss and cut the final-stage depth error."""
    cfg = load_run_config(
        None,
        overrides(scene, tmp_path, "data.train.mode=val", "train.lr=3e-3", "train.warmup_iters=0")
        + ["train.batch_size=2", "train.epochs=1", "log.summary_every=10", "log.image_every=0"],
    )
    train_set, _ = build_datasets(cfg)
    fixed = Subset(train_set, [0, 1])
    batch = default_collate([fixed[0], fixed[1]])
    model = build_model(cfg.model, cfg.weights, seed=cfg.train.seed)

    def depth_error() -> float:
        model.eval()
        with torch.no_grad():
            pred = model(**{k: batch[k] for k in MODEL_INPUTS})
        model.train()
        return mvs_metrics(pred, batch)["abs_depth_error"].item()

    err_before = depth_error()
    loss = MonoMVSLoss(cfg.loss, torch.Generator())
    history = Trainer(cfg, model, loss, ConcatDataset([fixed] * 40)).fit()
    err_after = depth_error()
    first, last = history[0]["total"], sum(r["total"] for r in history[-3:]) / 3
    print(f"overfit: loss {first:.3f} -> {last:.3f}, abs depth error {err_before:.1f} -> {err_after:.1f} mm")
    assert len(history) == 40
    assert last <= 0.5 * first
    assert err_after <= 0.5 * err_before


@pytest.fixture(scope="module")
def full_run(scene, tmp_path_factory):
    """An uninterrupted 6-step run: 4 steps per epoch, validation and checkpoint at step 4, stop at 6."""
    run_dir = tmp_path_factory.mktemp("full")
    argv = overrides(scene, run_dir, "train.epochs=2", "train.max_steps=6", "log.summary_every=1")
    argv.append("log.image_every=2")
    trainer = train_main(argv)
    return run_dir, argv, trainer.history


def test_resume_is_exact(full_run, tmp_path):
    """Stopping after 3 steps (mid-epoch) and resuming from the run folder in a fresh trainer gives the
    same losses at every later step and the same final weights as the uninterrupted run."""
    full_dir, argv, full_history = full_run
    run_dir = tmp_path / "interrupted"
    argv = [a.replace(str(full_dir), str(run_dir)) for a in argv]
    first = train_main([*argv, "train.max_steps=3"])
    assert [r["step"] for r in first.history] == [1, 2, 3]
    resumed = train_main(["--resume", str(run_dir), "train.max_steps=6"])
    assert [r["step"] for r in resumed.history] == [4, 5, 6]
    assert resumed.history == full_history[3:]
    assert all(g["foreach"] for g in resumed.optimizer.param_groups)
    assert first.history == full_history[:3]
    ours = load_torch_file(list_checkpoints(run_dir)[-1])
    full = load_torch_file(list_checkpoints(full_dir)[-1])
    assert (ours["epoch"], ours["step"], ours["step_in_epoch"]) == (1, 6, 2)
    for key, value in full["model"].items():
        torch.testing.assert_close(ours["model"][key], value, rtol=0, atol=0, msg=key)
    assert ours["rng"][0]["generators"]["loss"].equal(full["rng"][0]["generators"]["loss"])


def test_checkpoints_config_and_best(full_run):
    """The run folder holds config.yaml (the resolved config), the last checkpoints with every training
    state, and best.pt from the validation after epoch 1."""
    run_dir, _, _ = full_run
    assert load_run_config(run_dir / "config.yaml").train.max_steps == 6
    names = [p.name for p in list_checkpoints(run_dir)]
    assert names == ["step_00000004.pt", "step_00000006.pt"]
    ckpt = load_torch_file(run_dir / "checkpoints" / "step_00000006.pt")
    assert {"model", "optimizer", "scheduler", "scaler", "epoch", "step", "config", "rng"} <= set(ckpt)
    assert ckpt["config"]["train"]["max_steps"] == 6
    best = load_torch_file(run_dir / "checkpoints" / "best.pt")
    assert best["step"] == 4 and math.isfinite(best["best"])


def test_epoch_checkpoints_off_saves_only_at_the_stop(scene, tmp_path):
    """log.epoch_checkpoints=false (no validation): the epoch end at step 4 writes no checkpoint, the
    stop at step 6 does; the default writes both (test_checkpoints_config_and_best)."""
    argv = overrides(scene, tmp_path, "train.epochs=2", "train.max_steps=6", "log.epoch_checkpoints=false")
    train_main([*argv, "data.val=null"])
    assert [p.name for p in list_checkpoints(tmp_path)] == ["step_00000006.pt"]


def test_tensorboard_scalars_images_and_warning(full_run):
    """TensorBoard holds the loss/metric scalars of train and val, the six images at the final stage's
    resolution, and the random-backbone warning as text."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    run_dir, _, _ = full_run
    events = EventAccumulator(str(run_dir / "tb"), size_guidance={"images": 0, "scalars": 0, "tensors": 0})
    events.Reload()
    tags = events.Tags()
    stats = [f"ce_stage{s}" for s in range(1, 5)] + [f"range_err_stage{s}" for s in range(1, 5)]
    stats += ["total", "rc", "abs_depth_error", "thres2mm_error", "thres4mm_error", "thres8mm_error"]
    expected = {f"train/{k}" for k in stats + ["lr", "grad_norm", "samples_per_second"]}
    expected |= {f"val/{k}" for k in stats}
    assert expected <= set(tags["scalars"]), expected - set(tags["scalars"])
    assert len(events.Scalars("train/total")) == 6 and len(events.Scalars("val/total")) == 1
    pictures = ["ref_image", "depth_pred", "depth_gt", "depth_error", "mono_depth", "edge"]
    images = {f"{split}/{name}" for split in ("train", "val") for name in pictures}
    assert images <= set(tags["images"]), images - set(tags["images"])
    for tag in images:
        event = events.Images(tag)[-1]
        assert (event.height, event.width) == (SIZE, SIZE), tag
    assert "warnings/random_backbones/text_summary" in tags["tensors"]


def test_init_from_our_and_the_authors_checkpoint(full_run, scene, tmp_path):
    """weights.checkpoint loads our checkpoint and an authors'-style one ({model: 'module.'-prefixed, epoch,
    optimizer}) into the new run's model."""
    run_dir, _, _ = full_run
    ours = run_dir / "checkpoints" / "best.pt"
    state = load_torch_file(ours)["model"]
    authors = tmp_path / "dtu_best.ckpt"
    torch.save({"epoch": 3, "model": {f"module.{k}": v for k, v in state.items()}, "optimizer": {}}, authors)
    for path in (ours, authors):
        cfg = load_run_config(None, overrides(scene, tmp_path, f"weights.checkpoint='{path}'"))
        check_run_config(cfg)
        loaded = build_model(cfg.model, cfg.weights, seed=cfg.train.seed).state_dict()
        assert all(torch.equal(loaded[k], v) for k, v in state.items())


def test_depth_error_metrics_known_answer():
    """abs error and threshold fractions per image over its mask, averaged over images with GT."""
    gt = torch.full((2, 1, 4), 100.0)
    depth = gt + torch.tensor([[[1.0, 3.0, 5.0, 9.0]], [[0.0, 0.0, 0.0, 0.0]]])
    mask = torch.tensor([[[True, True, True, True]], [[False, False, False, False]]])
    m = depth_error_metrics(depth, gt, mask)
    assert m["abs_depth_error"].item() == pytest.approx(4.5)
    assert [m[f"thres{t}mm_error"].item() for t in (2, 4, 8)] == [0.75, 0.5, 0.25]


def test_progress_bar_spans_the_whole_run(scene, tmp_path, capsys):
    """One bar over the run's steps (max_steps here; else every epoch's), so that its remaining time is
    the run's, not one epoch's; its description names the epoch."""
    argv = overrides(scene, tmp_path, "log.progress=true", "train.epochs=2", "train.max_steps=6")
    argv.append("data.val=null")
    train_main(argv)
    err = capsys.readouterr().err
    assert "6/6" in err and "epoch 2/2" in err
    assert "4/4" not in err  # not a bar per 4-step epoch
