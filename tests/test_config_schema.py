"""The config schema shared by training and inference: dataset, weights and compute sections, the old
keys that still load (with a warning), errors that name their key, and the one model builder."""

import dataclasses
import logging
import pickle
import typing
from pathlib import Path

import pytest
import torch
import yaml

from monomvsnet import ModelConfig, MonoMVSNet
from monomvsnet.config.io import ConfigError, load_config, merge_dicts, parse_overrides, save_yaml, to_dict
from monomvsnet.config.sections import ComputeSection, DatasetSection, WeightsSection
from monomvsnet.data.io import MVSFormatError
from monomvsnet.inference import config as inference_config
from monomvsnet.inference import runtime as inference_runtime
from monomvsnet.inference.config import InferenceConfig, load_inference_config
from monomvsnet.models import checkpoint
from monomvsnet.training import run
from monomvsnet.training.config import RunConfig, check_run_config, load_run_config

REPO = Path(__file__).resolve().parents[1]
PACKAGE = REPO / "monomvsnet"
INFER = ["dataset.root=/x", "output_dir=/y"]


def deprecations(caplog) -> list[str]:
    return [r.getMessage() for r in caplog.records if "is deprecated" in r.getMessage()]


# ------------------------------------------------------------------------------ same names in both


def test_training_and_inference_share_the_sections_under_the_same_names():
    """weights, compute and the dataset sections are the same classes in both configs; none of the old
    per-config names is a field any more."""
    run, test = typing.get_type_hints(RunConfig), typing.get_type_hints(InferenceConfig)
    assert run["weights"] is test["weights"] is WeightsSection
    assert run["compute"] is test["compute"] is ComputeSection
    data = typing.get_type_hints(type(RunConfig().data))
    assert data["train"] is test["dataset"] is DatasetSection
    assert [f.name for f in dataclasses.fields(WeightsSection)] == ["checkpoint", "mono", "edge", "random"]
    assert [f.name for f in dataclasses.fields(ComputeSection)] == [
        "device",
        "autocast",
        "threads",
        "fast_kernels",
        "fpn_decode_chunk",
        "stream_sources",
    ]
    old_train = {"amp", "init_from", "mono_weights", "edge_weights", "random_backbones", "device"}
    assert not old_train & {f.name for f in dataclasses.fields(type(RunConfig().train))}
    old_test = {
        "checkpoint",
        "random_weights",
        "mono_weights",
        "edge_weights",
        "device",
        "autocast",
        "num_threads",
    }
    assert not old_test & {f.name for f in dataclasses.fields(InferenceConfig)}
    assert test["runtime"] is str  # "torch" or "onnxruntime" (the export's backend), not a compute field


def test_the_same_keys_set_the_same_values_in_training_and_inference():
    """weights.* and compute.* read alike; dataset fields sit flat beside the loader name in both."""
    shared = ["weights.mono=/m.pth", "weights.edge=/e.pth", "compute.device=cpu", "compute.threads=3"]
    run = load_run_config(
        None, [*shared, "data.train.name=generic", "data.train.root=/r", "weights.random=false"]
    )
    test = load_inference_config(
        None, [*shared, *INFER, "dataset.name=generic", "weights.checkpoint=/c.ckpt", "compute.autocast=bf16"]
    )
    assert (
        run.weights.mono == test.weights.mono == "/m.pth" and run.compute.threads == test.compute.threads == 3
    )
    assert run.data.train.fields["root"] == "/r" and test.dataset.fields["root"] == "/x"
    saved = to_dict(test)["dataset"]
    assert saved == {"name": "generic", "root": "/x"}  # flat, as the YAML writes it


# ------------------------------------------------------------------------------ old keys


TRAIN_OLD = {
    "train.amp=bf16": ("compute.autocast", lambda c: c.compute.autocast == "bf16"),
    "train.device=cpu": ("compute.device", lambda c: c.compute.device == "cpu"),
    "train.init_from=/a.ckpt": ("weights.checkpoint", lambda c: c.weights.checkpoint == "/a.ckpt"),
    "train.mono_weights=/m.pth": ("weights.mono", lambda c: c.weights.mono == "/m.pth"),
    "train.edge_weights=/e.pth": ("weights.edge", lambda c: c.weights.edge == "/e.pth"),
    "train.random_backbones=true": ("weights.random", lambda c: c.weights.random is True),
    "data.train.fields.root=/r": ("data.train.root", lambda c: c.data.train.fields["root"] == "/r"),
    "data.val.fields.mode=val": ("data.val.mode", lambda c: c.data.val.fields["mode"] == "val"),
    "model.fast_kernels=false": ("compute.fast_kernels", lambda c: c.compute.fast_kernels is False),
    "model.fpn_decode_chunk=2": ("compute.fpn_decode_chunk", lambda c: c.compute.fpn_decode_chunk == 2),
}
TEST_OLD = {
    "checkpoint=/a.ckpt": ("weights.checkpoint", lambda c: c.weights.checkpoint == "/a.ckpt"),
    "random_weights=false": ("weights.random", lambda c: c.weights.random is False),
    "mono_weights=/m.pth": ("weights.mono", lambda c: c.weights.mono == "/m.pth"),
    "edge_weights=/e.pth": ("weights.edge", lambda c: c.weights.edge == "/e.pth"),
    "device=cpu": ("compute.device", lambda c: c.compute.device == "cpu"),
    "autocast=fp16": ("compute.autocast", lambda c: c.compute.autocast == "fp16"),
    "num_threads=2": ("compute.threads", lambda c: c.compute.threads == 2),
    "dataset.options.pad_sources=false": (
        "dataset.pad_sources",
        lambda c: c.dataset.fields["pad_sources"] is False,
    ),
    "model.fast_kernels=false": ("compute.fast_kernels", lambda c: c.compute.fast_kernels is False),
    "model.fpn_decode_chunk=2": ("compute.fpn_decode_chunk", lambda c: c.compute.fpn_decode_chunk == 2),
}


@pytest.mark.parametrize("old", sorted(TRAIN_OLD))
def test_old_training_keys_map_to_the_new_ones_with_one_warning(old, caplog):
    """Each old training key sets its new key and logs exactly one line naming both."""
    new, check = TRAIN_OLD[old]
    with caplog.at_level(logging.WARNING):
        cfg = load_run_config(None, ["data.train.name=dtu_train", old])
    assert check(cfg)
    lines = deprecations(caplog)
    assert len(lines) == 1 and old.split("=")[0] in lines[0] and f"use {new}" in lines[0]


@pytest.mark.parametrize("old", sorted(TEST_OLD))
def test_old_inference_keys_map_to_the_new_ones_with_one_warning(old, caplog):
    """Each old inference key sets its new key and logs exactly one line naming both."""
    new, check = TEST_OLD[old]
    with caplog.at_level(logging.WARNING):
        cfg = load_config(InferenceConfig, REPO / "configs" / "tnt_intermediate.yaml", [*INFER, old])
    assert check(cfg)
    lines = deprecations(caplog)
    assert len(lines) == 1 and old.split("=")[0] in lines[0] and f"use {new}" in lines[0]


@pytest.mark.parametrize(
    "cls, old, new",
    [
        (RunConfig, "train.amp=bf16", "compute.autocast=fp16"),
        (RunConfig, "train.init_from=/a", "weights.checkpoint=/b"),
        (RunConfig, "data.train.fields.root=/a", "data.train.root=/b"),
        (InferenceConfig, "random_weights=true", "weights.random=true"),
        (InferenceConfig, "num_threads=1", "compute.threads=1"),
        (InferenceConfig, "dataset.options.max_w=64", "dataset.max_w=64"),
    ],
)
def test_an_old_key_and_its_new_key_together_are_an_error(cls, old, new, tmp_path):
    """Both spellings of one key in one source: an error naming both, on the command line and in a YAML."""
    old_key, new_key = old.split("=")[0], new.split("=")[0]
    with pytest.raises(ConfigError, match=rf"{old_key} and {new_key} are both given") as err:
        load_config(cls, None, [old, new])
    assert err.value.key == new_key
    path = tmp_path / "both.yaml"
    path.write_text(yaml.safe_dump(merge_dicts(parse_overrides([old]), parse_overrides([new]))))
    with pytest.raises(ConfigError, match=rf"both.yaml.*{old_key} and {new_key} are both given"):
        load_config(cls, path)


def test_an_old_yaml_and_an_old_run_folder_config_still_load(tmp_path, caplog):
    """A config.yaml written before the rename (every old key, null defaults included) loads to the same
    values, one warning per old key; saved again, it uses the new keys only and loads without warnings."""
    old = {
        "data": {
            "train": {"name": "dtu_train", "fields": {"root": "/r", "scans": ["scan1"], "num_views": 3}},
            "val": {"name": "", "fields": {"mode": "val"}},
            "num_workers": 0,
        },
        "train": {
            "seed": 1, "device": "cpu", "amp": "none", "init_from": None, "mono_weights": None,
            "edge_weights": None, "random_backbones": True, "betas": [0.9, 0.99],
        },
        "log": {"run_dir": str(tmp_path / "run")},
    }  # fmt: skip
    path = tmp_path / "config.yaml"
    path.write_text(yaml.safe_dump(old))
    with caplog.at_level(logging.WARNING):
        cfg = load_run_config(path)
    assert len(deprecations(caplog)) == 10
    assert cfg.data.train == DatasetSection("dtu_train", {"root": "/r", "scans": ["scan1"], "num_views": 3})
    assert cfg.data.val.fields == {"mode": "val"} and cfg.weights.random and cfg.compute.device == "cpu"
    assert cfg.train.betas == (0.9, 0.99)
    save_yaml(cfg, tmp_path / "new.yaml")
    caplog.clear()
    with caplog.at_level(logging.WARNING):
        again = load_run_config(tmp_path / "new.yaml")
    assert again == cfg and not deprecations(caplog)
    written = yaml.safe_load((tmp_path / "new.yaml").read_text())
    assert written["data"]["train"]["root"] == "/r" and "amp" not in written["train"]


def test_old_inference_yaml_with_null_loader_fields_loads(tmp_path):
    """An old inference config.yaml (max_h/max_w/split null, an options mapping) still builds its loader:
    null leaves the loader's default."""
    old = {
        "dataset": {
            "name": "tanks", "root": "/t", "scans": ["Family"], "num_views": 5, "max_h": None, "max_w": None,
            "split": None, "options": {"pad_sources": True},
        },
        "output_dir": "/o", "checkpoint": None, "random_weights": True, "device": "cpu", "num_threads": 1,
    }  # fmt: skip
    path = tmp_path / "old.yaml"
    path.write_text(yaml.safe_dump(old))
    cfg = load_inference_config(path)
    name, ds_cfg = inference_config.inference_dataset_config(cfg.dataset)
    assert name == "tanks" and ds_cfg.max_h == 896 and ds_cfg.split == "intermediate"
    assert ds_cfg.pad_sources is True and ds_cfg.mode == "test" and cfg.compute.threads == 1


# ------------------------------------------------------------------------------ dataset section


def test_unknown_loader_field_names_its_key_in_training_and_inference():
    """A field the loader does not have is an error naming the dotted key, the loader and the known fields,
    at load time, with the key as data."""
    with pytest.raises(
        ConfigError, match=r"data\.train\.scnas: unknown field of the dtu_train loader; known: "
    ) as err:
        load_run_config("synthetic", ["data.train.scnas=[scan1]"])
    assert err.value.key == "data.train.scnas" and "scans" in str(err.value)
    with pytest.raises(ConfigError, match=r"data\.val\.lite: unknown field of the dtu_train loader") as err:
        load_run_config("synthetic", ["data.val.lite=[1]"])
    with pytest.raises(ConfigError, match=r"dataset\.scnas: unknown field of the generic loader") as err:
        load_inference_config("generic_test", [*INFER, "weights.random=true", "dataset.scnas=[a]"])
    assert err.value.key == "dataset.scnas"


def test_loader_fields_are_type_checked_against_the_loader_config():
    """A wrong type or a value the loader's own check refuses names the dotted key."""
    with pytest.raises(ConfigError, match=r"data\.train\.num_views: expected an integer") as err:
        load_run_config("synthetic", ["data.train.num_views=three"])
    assert err.value.key == "data.train.num_views"
    with pytest.raises(ConfigError, match=r"data\.train\.num_views: .*must be >= 2") as err:
        load_run_config("synthetic", ["data.train.num_views=1"])
    assert err.value.key == "data.train.num_views"
    with pytest.raises(ConfigError, match=r"dataset\.max_w: expected an integer"):
        load_inference_config(
            None, [*INFER, "weights.random=true", "dataset.name=dtu_test", "dataset.max_w=x"]
        )


def test_a_mapping_value_replaces_the_loader_fields_and_keeps_the_name():
    """data.train={...} replaces the loader fields as a whole (name kept); dotted keys merge one field."""
    cfg = load_run_config("synthetic", ["data.train={root: /r, scans: [scan2]}"])
    assert cfg.data.train == DatasetSection("dtu_train", {"root": "/r", "scans": ["scan2"]})
    cfg = load_run_config("synthetic", ["data.train.root=/r"])
    assert cfg.data.train.fields["lights"] == [0, 1, 2] and cfg.data.train.fields["root"] == "/r"


def test_loader_errors_carry_their_field_as_data(synthetic_scene):
    """Loaders raise errors whose ``key`` names the field at fault; the trainer places it under its section
    (no message matching), and the key survives a DataLoader worker's pickling."""
    exc = pickle.loads(pickle.dumps(ConfigError("x", "num_views")))
    assert exc.key == "num_views" and str(exc) == "x"
    exc = pickle.loads(pickle.dumps(MVSFormatError("/p", "too few", key="num_views")))
    assert exc.key == "num_views" and exc.path == "/p"
    scene = synthetic_scene(seed=0, num_views=4, width=64, height=64, layouts=("dtu_training",))
    cfg = load_run_config(
        "synthetic", [f"data.train.root={scene / 'dtu_training'}", "data.train.num_views=5", "data.val=null"]
    )
    with pytest.raises(ConfigError, match=r"^data\.train\.num_views \(dtu_train\): ") as err:
        run.build_datasets(cfg)
    assert err.value.key == "data.train.num_views"


# ------------------------------------------------------------------------------ one model builder


def test_every_caller_builds_the_network_with_the_one_builder():
    """trainer, inference and the benchmark script use checkpoint.build_model; the model package imports
    nothing above it and MonoMVSNet has no loader of its own."""
    assert run.build_model is checkpoint.build_model
    assert inference_runtime.build_model is checkpoint.build_model
    assert not hasattr(MonoMVSNet, "from_checkpoint")
    for path in (PACKAGE / "models").glob("*.py"):
        if path.name != "checkpoint.py":  # the builder itself, on top of the network
            text = path.read_text().replace("torch.utils.checkpoint", "")  # activation recomputation
            assert ".checkpoint" not in text and "from monomvsnet" not in text, path
    benchmark = (REPO / "scripts" / "benchmark.py").read_text()
    assert "from monomvsnet.models.checkpoint import build_model" in benchmark
    sources = [p for p in PACKAGE.rglob("*.py") if "pre-fix CVPE camera matrix" in p.read_text()]
    assert sources == [PACKAGE / "models" / "checkpoint.py"]  # the legacy-CVPE warning is written once


def test_builder_warns_once_for_an_authors_checkpoint_in_training_and_inference(tmp_path, caplog):
    """An authors'-format checkpoint (no config) logs the legacy-CVPE warning once, whoever builds."""
    light = ModelConfig(use_mono_feature=False, mono_sampling=False, return_mono_depth=False)
    torch.manual_seed(0)
    path = tmp_path / "dtu_best.ckpt"
    torch.save({"model": MonoMVSNet(light).state_dict(), "epoch": 3}, path)
    for need in (False, True):
        caplog.clear()
        with caplog.at_level(logging.WARNING):
            model = checkpoint.build_model(light, WeightsSection(str(path)), need_checkpoint=need)
        assert len([r for r in caplog.records if "cvpe_camera=legacy" in r.getMessage()]) == 1
        assert model.config == light


def test_model_section_is_what_was_set_applied_over_the_stored_config(tmp_path):
    """The inference config's model section holds only the keys the YAML and the command line set; over
    our checkpoint, a set key overrides the stored value and an unset key keeps the stored value (not
    ModelConfig's default)."""
    stored = ModelConfig(
        use_mono_feature=False, mono_sampling=False, return_mono_depth=False, cvpe_camera="legacy"
    )
    torch.manual_seed(0)
    path = tmp_path / "ours.ckpt"
    checkpoint.save_model_checkpoint(MonoMVSNet(stored), path)
    preset = tmp_path / "run.yaml"
    preset.write_text("dataset:\n  name: generic\nmodel:\n  attn_temp: 1.5\n")
    overrides = [*INFER, f"weights.checkpoint={path}", "model.ndepths=[16,8,4,4]"]
    cfg = load_inference_config(preset, overrides, check=False)
    assert cfg.model == {"attn_temp": 1.5, "ndepths": (16, 8, 4, 4)}
    built = inference_runtime.build_runner(cfg).config
    assert (built.attn_temp, built.ndepths) == (1.5, (16, 8, 4, 4))  # set: over the stored values
    assert built.cvpe_camera == "legacy" != ModelConfig().cvpe_camera  # unset: the stored value
    assert built == dataclasses.replace(stored, attn_temp=1.5, ndepths=(16, 8, 4, 4))


def test_a_bad_model_key_or_value_names_model_key(tmp_path):
    """An unknown model key or a wrongly typed value, in the YAML or on the command line, is a ConfigError
    naming ``model.KEY`` (and the file, for the YAML), raised while the config is read."""
    random = [*INFER, "weights.random=true"]
    with pytest.raises(ConfigError, match=r"model\.ndepth\b") as err:
        load_inference_config("generic_test", [*random, "model.ndepth=[8,8,4,4]"])
    assert err.value.key == "model.ndepth"
    with pytest.raises(ConfigError, match=r"^model\.attn_temp: expected a number") as err:
        load_inference_config("generic_test", [*random, "model.attn_temp=warm"])
    assert err.value.key == "model.attn_temp"
    preset = tmp_path / "bad.yaml"
    preset.write_text("model:\n  use_cvpee: false\n")
    with pytest.raises(ConfigError, match=rf"^{preset}: .*model\.use_cvpee") as err:
        load_inference_config(preset, random)
    assert err.value.key == "model.use_cvpee"


def test_the_no_weights_error_is_one_check(tmp_path):
    """The "no weights" message is written in one place (WeightsSection.check_trained_network); the
    inference config, the builder and load_model raise it with the same text and key."""
    sources = [p for p in PACKAGE.rglob("*.py") if "no weights: set" in p.read_text()]
    assert sources == [PACKAGE / "config" / "sections.py"]
    errors = []
    for build in (
        lambda: load_inference_config("generic_test", INFER),
        lambda: checkpoint.build_model(weights=WeightsSection(), need_checkpoint=True),
        lambda: checkpoint.load_model(),
    ):
        with pytest.raises(ConfigError) as err:
            build()
        errors.append((str(err.value), err.value.key))
    assert len(set(errors)) == 1 and errors[0][1] == "weights.checkpoint", errors


def test_builder_refuses_missing_weights_naming_the_key(tmp_path):
    """Without weights where a run needs them, the error names the weights.* key to set."""
    with pytest.raises(ConfigError, match=r"weights\.checkpoint=.*weights\.random=true") as err:
        checkpoint.build_model(ModelConfig(), WeightsSection(), need_checkpoint=True)
    assert err.value.key == "weights.checkpoint"
    with pytest.raises(ConfigError, match=r"weights\.mono: required") as err:
        checkpoint.build_model(ModelConfig(), WeightsSection())
    assert err.value.key == "weights.mono"
    model = checkpoint.build_model(ModelConfig(), WeightsSection(random=True), seed=3)
    torch.manual_seed(3)
    reference = MonoMVSNet(ModelConfig())
    assert all(
        torch.equal(a, b) for a, b in zip(model.state_dict().values(), reference.state_dict().values())
    )


def test_training_check_names_the_new_weight_keys(tmp_path):
    """check_run_config's weight errors name weights.* keys."""
    cfg = load_run_config(
        "synthetic", [f"data.train.root={tmp_path}", "weights.random=false", "log.run_dir=x"]
    )
    with pytest.raises(ConfigError, match=r"weights\.mono: required") as err:
        check_run_config(cfg)
    assert err.value.key == "weights.mono"


# ------------------------------------------------------------------------------ speed switches


def test_speed_switches_are_runtime_settings_not_model_fields(tmp_path):
    """fast_kernels and fpn_decode_chunk are compute fields, not ModelConfig fields, so a saved checkpoint
    stores neither; a checkpoint written before the move (its stored model config holds both) still loads,
    with the rest of its config, and ModelConfig.from_dict drops exactly these two legacy keys."""
    fields = {f.name for f in dataclasses.fields(ModelConfig)}
    assert not {"fast_kernels", "fpn_decode_chunk"} & fields
    assert ComputeSection().fast_kernels is True and ComputeSection().fpn_decode_chunk == 0
    torch.manual_seed(0)
    cfg = ModelConfig(
        use_mono_feature=False, mono_sampling=False, return_mono_depth=False, ndepths=(8, 4, 4, 4)
    )
    model = MonoMVSNet(cfg)
    checkpoint.save_model_checkpoint(model, tmp_path / "new.ckpt")
    stored = torch.load(tmp_path / "new.ckpt", weights_only=True)["config"]["model"]
    assert not {"fast_kernels", "fpn_decode_chunk"} & set(stored)
    old = {
        "model": model.state_dict(),
        "config": {"model": {**stored, "fast_kernels": False, "fpn_decode_chunk": 2}},
    }
    torch.save(old, tmp_path / "old.ckpt")
    loaded = checkpoint.build_model(weights=WeightsSection(checkpoint=str(tmp_path / "old.ckpt")))
    assert loaded.config == cfg
    assert all(torch.equal(a, b) for a, b in zip(loaded.state_dict().values(), model.state_dict().values()))
    with pytest.raises(ValueError, match="unknown model config key"):
        ModelConfig.from_dict({**stored, "fast_kernel": True})  # only the two known keys are dropped


def test_old_speed_switch_on_an_inference_command_line_is_not_a_model_field():
    """model.fast_kernels on the test command line sets compute.fast_kernels and is not taken for a model
    field over the checkpoint's stored config."""
    cfg = load_inference_config(
        None,
        [
            *INFER,
            "dataset.name=generic",
            "weights.random=true",
            "model.fast_kernels=false",
            "model.ndepths=[8,4,4,4]",
        ],
    )
    assert cfg.compute.fast_kernels is False and set(cfg.model) == {"ndepths"}


def test_compute_fpn_decode_chunk_must_not_be_negative():
    """compute.fpn_decode_chunk=-1 is an error naming the key."""
    with pytest.raises(ConfigError, match="compute.fpn_decode_chunk=-1") as info:
        ComputeSection(fpn_decode_chunk=-1).validate()
    assert info.value.key == "compute.fpn_decode_chunk"
