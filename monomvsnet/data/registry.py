"""Pick a loader by name: ``build_dataset("dtu_train", root=..., scans="datasets/dtu/train.txt")``, and
turn a :class:`~monomvsnet.config.sections.DatasetSection` into that loader's typed config
(:func:`dataset_config`)."""

from __future__ import annotations

import dataclasses
import typing
from typing import Any

from ..config.io import MISSING, ConfigError, check_required, merge
from ..config.sections import DatasetSection
from .blendedmvs import BlendedMVSDataset
from .common import MVSDataConfig, MVSDataset
from .dtu import DTUTestDataset, DTUTrainDataset
from .eth3d import ETH3DDataset
from .generic import GenericDataset
from .tanks import TanksDataset

DATASETS: dict[str, type[MVSDataset]] = {
    "dtu_train": DTUTrainDataset,
    "dtu_test": DTUTestDataset,
    "blendedmvs": BlendedMVSDataset,
    "tanks": TanksDataset,
    "eth3d": ETH3DDataset,
    "generic": GenericDataset,
}
# The loaders that inference runs on: each answers for the pair file of its scans (``pair_file(scan)``),
# which inference copies beside the scan's depth maps for fusion.
TEST_SETS = tuple(name for name, cls in DATASETS.items() if hasattr(cls, "pair_file"))


def build_dataset(name: str, **cfg) -> MVSDataset:
    """Build the loader ``name`` of :data:`DATASETS` from its config fields.

    Args:
        name: a key of :data:`DATASETS`.
        **cfg: fields of the loader's config dataclass (``root`` and ``scans`` at least).

    Raises:
        ConfigError: unknown name or unknown config field (both listed with the valid choices), or a
            config value the loader refuses.
    """
    if name not in DATASETS:
        raise ConfigError(f"unknown dataset {name!r}; choose one of {sorted(DATASETS)}", "name")
    cls = DATASETS[name]
    fields = {f.name for f in dataclasses.fields(cls.config_class)}
    unknown = sorted(set(cfg) - fields)
    if unknown:
        raise ConfigError(
            f"unknown {cls.config_class.__name__} field(s) {unknown}; valid: {sorted(fields)}", unknown[0]
        )
    return cls(cls.config_class(**cfg))


def _takes_none(config_class: type, name: str) -> bool:
    tp = typing.get_type_hints(config_class)[name]
    return tp is Any or type(None) in typing.get_args(tp)


def dataset_config(
    section: DatasetSection,
    prefix: str,
    base: DatasetSection | None = None,
    defaults: dict[str, Any] | None = None,
    required: bool = True,
) -> tuple[str, MVSDataConfig]:
    """The loader name and its typed config.

    Args:
        section: the section (``data.train``, ``dataset``).
        prefix: its dotted key, for errors (``data.train``).
        base: a section it inherits from (``data.val`` from ``data.train``): its name unless the
            section gives one, and its fields under the section's.
        defaults: field values used where neither the section nor ``base`` gives one (inference's
            deterministic ``mode``).
        required: check that every required loader field is set (not ``???``).

    Raises:
        ConfigError: unknown loader name, unknown or wrongly typed field, missing required field, each
            naming the dotted key (``data.train.scnas: unknown field of the dtu_train loader; ...``)
            in its message and as ``key``.
    """
    name = section.name or (base.name if base is not None else "")
    fields = {**(base.fields if base is not None else {}), **section.fields}
    if not name or name == MISSING:
        raise ConfigError(f"{prefix}.name: required (one of {sorted(DATASETS)})", f"{prefix}.name")
    if name not in DATASETS:
        raise ConfigError(
            f"{prefix}.name: unknown dataset {name!r}; choose one of {sorted(DATASETS)}", f"{prefix}.name"
        )
    config_class = DATASETS[name].config_class
    known = [f.name for f in dataclasses.fields(config_class)]
    for key in fields:
        if key not in known:
            raise ConfigError(
                f"{prefix}.{key}: unknown field of the {name} loader; known: {', '.join(sorted(known))}",
                f"{prefix}.{key}",
            )
    # null = the loader's default, for a field whose type has no null of its own.
    fields = {k: v for k, v in fields.items() if v is not None or _takes_none(config_class, k)}
    for key, value in (defaults or {}).items():
        fields.setdefault(key, value)
    placeholders = {
        f.name: MISSING
        for f in dataclasses.fields(config_class)
        if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING
    }
    ds_cfg = merge(config_class(**placeholders), fields, prefix)
    if required:
        check_required(ds_cfg, prefix)
    return name, ds_cfg


def loader_error(exc: Exception, prefix: str, name: str) -> ConfigError:
    """A loader's complaint (a UserError whose ``key`` names the field at fault, or None) as a ConfigError
    naming the dotted key: ``data.train.num_views (dtu_train): ...``."""
    key = getattr(exc, "key", None)
    dotted = f"{prefix}.{key}" if key else prefix
    return ConfigError(f"{dotted} ({name}): {exc}", dotted)
