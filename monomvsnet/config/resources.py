"""The files shipped inside the package: YAML presets and dataset split lists, and how names resolve.

Layout (package data, read with :mod:`importlib.resources`, so the same in a checkout and in an
installed wheel)::

    monomvsnet/configs/NAME.yaml              presets: train.py / test.py / fusion.py --config NAME
    monomvsnet/datasets/DATASET/SPLIT.txt     split lists named in the presets (datasets/dtu/train.txt)

In a checkout, the top-level ``configs`` (a symlink to ``monomvsnet/configs``) and
``datasets/DATASET/SPLIT.txt`` (symlinks to the package's files) are the same files under the names the
README and the presets use.

Resolution, never a silent fallback:

* :func:`preset_path`: a file that exists is used as it is; otherwise a relative ``NAME``,
  ``NAME.yaml`` or ``configs/NAME[.yaml]`` is the shipped preset of that name; anything else, or a
  name that is not shipped, is a :class:`~monomvsnet.config.io.ConfigError` naming what was tried and
  listing the shipped presets.
* :func:`split_list`: a file that exists is used as it is; otherwise a relative
  ``datasets/DATASET/FILE`` is the shipped split list; else a ConfigError the same way.
"""

from __future__ import annotations

import os
from importlib import resources
from pathlib import Path, PurePath

from .io import ConfigError

PRESET_DIR = "configs"
SPLIT_DIR = "datasets"
PRESET_SUFFIX = ".yaml"


def package_dir(name: str) -> Path:
    """The folder ``monomvsnet/<name>`` of the shipped files, as a file-system path."""
    root = resources.files("monomvsnet") / name
    if not isinstance(root, Path):  # e.g. a zipped install: the files have no path of their own
        raise ConfigError(f"monomvsnet/{name}: the package's data files are not on the file system")
    return root


def presets() -> list[str]:
    """Names of the shipped presets (``dtu``, ``generic_test``, ...), sorted."""
    return sorted(p.stem for p in package_dir(PRESET_DIR).glob(f"*{PRESET_SUFFIX}"))


def split_lists() -> list[str]:
    """The shipped split lists as the presets name them (``datasets/dtu/train.txt``, ...), sorted."""
    root = package_dir(SPLIT_DIR)
    return sorted(f"{SPLIT_DIR}/{p.relative_to(root).as_posix()}" for p in root.glob("*/*.txt"))


def _relative_parts(value: str | os.PathLike) -> tuple[str, ...] | None:
    """The components of a relative path without ``.`` (None for an absolute path or one with ``..``)."""
    path = PurePath(os.fspath(value))
    if path.is_absolute():
        return None
    parts = tuple(p for p in path.parts if p != ".")
    return None if ".." in parts or not parts else parts


def preset_path(name_or_path: str | os.PathLike) -> Path:
    """The YAML file of a ``--config`` value: an existing file as it is, else the shipped preset.

    Args:
        name_or_path: a file path, or a shipped preset as ``dtu``, ``dtu.yaml`` or ``configs/dtu.yaml``.

    Raises:
        ConfigError: no such file and no shipped preset of that name (the message lists them).
    """
    given = Path(name_or_path)
    if given.is_file():
        return given
    tried = [str(given if given.is_absolute() else Path.cwd() / given)]
    parts = _relative_parts(name_or_path)
    if parts is not None and (len(parts) == 1 or (len(parts) == 2 and parts[0] == PRESET_DIR)):
        name = parts[-1]
        stem = name[: -len(PRESET_SUFFIX)] if name.endswith(PRESET_SUFFIX) else name
        if "." not in stem:
            shipped = package_dir(PRESET_DIR) / f"{stem}{PRESET_SUFFIX}"
            if shipped.is_file():
                return shipped
            tried.append(f"the shipped preset {stem!r}")
    raise ConfigError(
        f"config {os.fspath(name_or_path)!r} not found (tried {', '.join(tried)}); the shipped presets "
        f"are {', '.join(presets())} (give one by name, or the path of a YAML file)"
    )


def split_list(path: str | os.PathLike) -> Path:
    """The file of a scan list path: an existing file as it is, else the shipped ``datasets/...`` list.

    Args:
        path: a file path; a relative ``datasets/DATASET/FILE`` that does not exist from the working
            directory is the shipped split list of that name.

    Raises:
        ConfigError: no such file and no shipped split list of that name (the message lists them).
    """
    given = Path(path)
    if given.is_file():
        return given
    tried = [str(given if given.is_absolute() else Path.cwd() / given)]
    parts = _relative_parts(path)
    if parts is not None and len(parts) == 3 and parts[0] == SPLIT_DIR:
        shipped = package_dir(SPLIT_DIR) / parts[1] / parts[2]
        if shipped.is_file():
            return shipped
        tried.append(f"the shipped split list {'/'.join(parts)}")
    raise ConfigError(
        f"scan list file not found: {os.fspath(path)} (tried {', '.join(tried)}); the shipped split "
        f"lists are {', '.join(split_lists())}"
    )


def shipped_preset(name: str) -> Path:
    """The shipped ``configs/NAME.yaml`` itself (never a file of the working directory)."""
    stem = name[: -len(PRESET_SUFFIX)] if name.endswith(PRESET_SUFFIX) else name
    path = package_dir(PRESET_DIR) / f"{stem}{PRESET_SUFFIX}"
    if not path.is_file():
        raise ConfigError(f"no shipped preset {stem!r}; the shipped presets are {', '.join(presets())}")
    return path


def shipped_split_list(dataset: str, split: str) -> Path:
    """The shipped ``datasets/DATASET/SPLIT.txt`` itself (never a file of the working directory)."""
    path = package_dir(SPLIT_DIR) / dataset / f"{split}.txt"
    if not path.is_file():
        raise ConfigError(
            f"no shipped split list {SPLIT_DIR}/{dataset}/{split}.txt; the shipped split lists are "
            f"{', '.join(split_lists())}"
        )
    return path
