"""Pick a loader by name: ``build_dataset("dtu_train", root=..., scans="datasets/dtu/train.txt")``."""

from __future__ import annotations

import dataclasses

from ..config_io import ConfigError
from .blendedmvs import BlendedMVSDataset
from .common import MVSDataset
from .dtu import DTUTestDataset, DTUTrainDataset
from .generic import GenericDataset
from .tanks import TanksDataset

DATASETS: dict[str, type[MVSDataset]] = {
    "dtu_train": DTUTrainDataset,
    "dtu_test": DTUTestDataset,
    "blendedmvs": BlendedMVSDataset,
    "tanks": TanksDataset,
    "generic": GenericDataset,
}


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
