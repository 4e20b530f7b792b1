"""YAML + dotted overrides onto typed dataclass configs."""

from dataclasses import dataclass, field

import pytest

from monomvsnet.config.io import ConfigError, check_required, load_config, merge, parse_overrides, to_dict
from monomvsnet.config.model import ModelConfig


@dataclass
class _Train:
    lr: float = 1e-3
    epochs: int = 15
    milestones: tuple[int, ...] = (10, 12, 14)
    amp: bool = False
    resume: str | None = None


@dataclass
class _Run:
    model: ModelConfig = field(default_factory=ModelConfig)
    train: _Train = field(default_factory=_Train)
    data: dict = field(default_factory=dict)
    root: str = "???"


def test_yaml_then_overrides_in_that_order(tmp_path):
    """File values replace defaults, dotted overrides replace file values; untouched fields keep defaults."""
    path = tmp_path / "c.yaml"
    path.write_text("train:\n  lr: 0.01\n  epochs: 3\nmodel:\n  ndepths: [16, 8, 4, 4]\n")
    cfg = load_config(_Run, path, ["train.lr=5e-4", "model.use_cvpe=false", "train.amp=true"])
    assert cfg.train.lr == 5e-4 and cfg.train.epochs == 3 and cfg.train.amp is True
    assert cfg.model.ndepths == (16, 8, 4, 4) and cfg.model.use_cvpe is False
    assert cfg.train.milestones == (10, 12, 14) and cfg.model.attn_temp == 2.0


def test_booleans_switch_both_ways():
    """A boolean defaulting to True can be set false and back from the command line."""
    off = load_config(_Run, None, ["model.mono_sampling=false"])
    assert off.model.mono_sampling is False
    on = merge(off, parse_overrides(["model.mono_sampling=true"]))
    assert on.model.mono_sampling is True


def test_unknown_key_names_full_dotted_key(tmp_path):
    """An unknown key anywhere fails naming the dotted key and, for a file, the file."""
    with pytest.raises(ConfigError, match=r"train\.lrr"):
        load_config(_Run, None, ["train.lrr=1"])
    path = tmp_path / "bad.yaml"
    path.write_text("model:\n  n_depths: [8]\n")
    with pytest.raises(ConfigError, match=r"bad\.yaml.*model\.n_depths"):
        load_config(_Run, path)


@pytest.mark.parametrize(
    "override,key",
    [
        ("train.epochs=1.5", "train.epochs"),
        ("train.amp=yes please", "train.amp"),
        ("train.lr=fast", "train.lr"),
        ("train.milestones=3", "train.milestones"),
        ("model=3", "model"),
    ],
)
def test_wrong_types_name_the_key(override, key):
    """A value of the wrong type is an error naming the key."""
    with pytest.raises(ConfigError, match=key.replace(".", r"\.")):
        load_config(_Run, None, [override])


def test_dataclass_validation_errors_are_reported():
    """ModelConfig's own checks run on merged values."""
    with pytest.raises(ConfigError, match="mono_encoder"):
        load_config(_Run, None, ["model.mono_encoder=vitx"])


def test_optional_and_required_fields():
    """`X | None` accepts null and a value; '???' fields are listed by check_required until set."""
    cfg = load_config(_Run, None, ["train.resume=null"])
    assert cfg.train.resume is None
    assert load_config(_Run, None, ["train.resume=runs/a"]).train.resume == "runs/a"
    with pytest.raises(ConfigError, match=r"\['root'\]"):
        check_required(cfg)
    check_required(load_config(_Run, None, ["root=/data"]))


def test_to_dict_round_trips_through_merge():
    """to_dict of a config merged onto defaults gives the same config back."""
    cfg = load_config(_Run, None, ["train.lr=0.5", "data.name=dtu_train", "model.ndepths=[16,8,4,4]"])
    again = merge(_Run(), to_dict(cfg))
    assert again == cfg and again.data == {"name": "dtu_train"}


@dataclass
class _Pair:
    betas: tuple[float, float] = (0.9, 0.999)


def test_dotted_override_of_a_dict_field_keeps_the_other_yaml_keys(tmp_path):
    """`data.root=X` sets one key of a free-form dict and keeps every other key the YAML gave it."""
    path = tmp_path / "c.yaml"
    path.write_text("data:\n  root: ???\n  scans: [scan1]\n  num_views: 3\n  opts: {a: 1, b: 2}\n")
    cfg = load_config(_Run, path, ["data.root=/somewhere", "data.opts.b=5"])
    assert cfg.data == {"root": "/somewhere", "scans": ["scan1"], "num_views": 3, "opts": {"a": 1, "b": 5}}


def test_explicit_mapping_value_replaces_a_dict_field(tmp_path):
    """`data={...}` replaces the YAML's dict as a whole; later dotted keys then add to that mapping."""
    path = tmp_path / "c.yaml"
    path.write_text("data:\n  root: r\n  scans: [scan1]\n  num_views: 3\n")
    cfg = load_config(_Run, path, ["data={root: x}"])
    assert cfg.data == {"root": "x"} and type(cfg.data) is dict
    cfg = load_config(_Run, path, ["data={root: x}", "data.num_views=4"])
    assert cfg.data == {"root": "x", "num_views": 4}
    cfg = load_config(_Run, path, ["data.num_views=4", "data={root: x}"])
    assert cfg.data == {"root": "x"}


def test_fixed_length_tuples_are_checked_for_their_length():
    """A `tuple[float, float]` field takes exactly two numbers; `tuple[int, ...]` any number."""
    assert merge(_Pair(), {"betas": [0.5, 0.6]}).betas == (0.5, 0.6)
    for bad in ([1, 2, 3], [1]):
        with pytest.raises(ConfigError, match=r"betas: expected a list of 2 values"):
            merge(_Pair(), {"betas": bad})
    assert load_config(_Run, None, ["train.milestones=[1,2,3,4]"]).train.milestones == (1, 2, 3, 4)


def test_empty_part_of_a_dotted_key_is_an_error():
    """`train..lr=1` names the malformed key instead of creating a section called ''."""
    with pytest.raises(ConfigError, match="empty name"):
        parse_overrides(["train..lr=1"])
