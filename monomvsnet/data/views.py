"""Which scans and views a loader reads: scan lists (names or a list file), pair files checked against
the views on disk, the rule for references with too few sources, MVSNet's view-selection score and the
choice of a sample's views (the reference and its first or randomly drawn sources).
"""

from __future__ import annotations

import errno
import logging
import os
from collections.abc import Sequence

import numpy as np

from ..config.io import ConfigError
from ..config.resources import split_list
from .io import MVSFormatError
from .pairs import read_pair_file

logger = logging.getLogger(__name__)

PathLike = str | os.PathLike


def read_scan_list(scans: Sequence[str] | PathLike | None) -> list[str]:
    """Scan names from an explicit list or from a list file (one per line, blank lines and # comments
    ignored). A list file is found by :func:`monomvsnet.config.resources.split_list`: the path as given, else
    (``datasets/dtu/train.txt``) the split list shipped in the package.

    Raises:
        ConfigError: the list file does not exist, the list is empty or None.
    """
    if scans is None:
        raise ConfigError("no scans given: pass a list of scan names or the path of a list file", key="scans")
    if isinstance(scans, str | os.PathLike):
        path = os.fspath(split_list(scans))
        with open(path, encoding="utf-8") as f:
            names = [line.split("#")[0].strip() for line in f]
        names = [n for n in names if n]
        if not names:
            raise ConfigError(f"{path}: the scan list file is empty", key="scans")
        return names
    names = [str(s) for s in scans]
    if not names:
        raise ConfigError("empty scan list: give at least one scan name or a list file", key="scans")
    return names


def read_pairs(path: PathLike, available: set[int], where: str) -> list[tuple[int, list[int]]]:
    """Read ``pair.txt`` and check that every view it names exists.

    Args:
        path: the pair file.
        available: view ids that have the files the loader needs (e.g. a camera file).
        where: what ``available`` was taken from, for the message (e.g. the cams folder).

    Raises:
        FileNotFoundError: no pair file.
        MVSFormatError: a malformed file, or a view id that is not in ``available``.
    """
    if not os.path.isfile(path):
        raise FileNotFoundError(errno.ENOENT, "pair file not found", os.fspath(path))
    pairs = read_pair_file(path)
    for ref, srcs in pairs:
        for vid in [ref, *srcs]:
            if vid not in available:
                role = f"view {ref}" if vid == ref else f"view {vid} (a source of view {ref})"
                raise MVSFormatError(path, f"{role} does not exist in {where}")
    return pairs


def view_ids_in(folder: PathLike, suffix: str) -> set[int]:
    """Ids of the files ``{id:08d}{suffix}`` (any zero padding) in ``folder``; empty if it is missing."""
    if not os.path.isdir(folder):
        return set()
    out = set()
    for name in os.listdir(folder):
        stem = name[: -len(suffix)] if name.endswith(suffix) else ""
        if stem.isdigit():
            out.add(int(stem))
    return out


def _listed(items: Sequence[str], limit: int = 10) -> str:
    shown = ", ".join(items[:limit])
    return shown + (f" and {len(items) - limit} more" if len(items) > limit else "")


def fit_sources(
    pairs: list[tuple[int, list[int]]], num_views: int, policy: str, scan: str, pair_path: PathLike
) -> list[tuple[int, list[int]]]:
    """Apply a dataset's rule for references with fewer than ``num_views - 1`` sources.

    Nothing is dropped or repeated without a word: "pad" and "skip" log one warning per scan naming
    the views and their source counts, "error" raises.

    Args:
        policy: "pad" (repeat the first source, the DTU test rule; a reference without any source is
            left out), "skip" (leave the reference out, the BlendedMVS rule) or "error".

    Raises:
        MVSFormatError: policy "error" and a reference with too few (or no) sources, naming the pair
            file, the scan, the reference and the counts.
    """
    if policy not in ("pad", "skip", "error"):
        raise ValueError(f"policy must be 'pad', 'skip' or 'error', got {policy!r}")
    need = num_views - 1
    out, dropped, padded = [], [], []
    for ref, srcs in pairs:
        if len(srcs) >= need:
            out.append((ref, list(srcs)))
            continue
        if policy == "error":
            have = "no source views" if not srcs else f"{len(srcs)} source views"
            raise MVSFormatError(
                pair_path,
                f"scan {scan} view {ref} has {have}, num_views={num_views} needs {need}; "
                + ("lower num_views or allow padding" if srcs else "remove the view or allow padding"),
                key="num_views",
            )
        if policy == "skip" or not srcs:
            dropped.append(f"view {ref} ({len(srcs)})")
            continue
        padded.append(f"view {ref} ({len(srcs)})")
        out.append((ref, srcs + [srcs[0]] * (need - len(srcs))))
    if padded:
        logger.warning(
            "%s: scan %s: %d view(s) have fewer than the %d source views num_views=%d needs; their first "
            "source is repeated: %s",
            pair_path, scan, len(padded), need, num_views, _listed(padded),
        )  # fmt: skip
    if dropped:
        logger.warning(
            "%s: scan %s: %d view(s) with fewer than the %d source views num_views=%d needs are left out "
            "(source counts in brackets): %s",
            pair_path, scan, len(dropped), need, num_views, _listed(dropped),
        )  # fmt: skip
    return out


def view_selection_score(
    points: np.ndarray,
    centre_a: np.ndarray,
    centre_b: np.ndarray,
    theta0: float = 5.0,
    sigma1: float = 1.0,
    sigma2: float = 10.0,
) -> np.ndarray:
    """MVSNet's view-selection weight G(theta) of points seen by two cameras (Yao et al., ECCV 2018, Eq. 7).

    ``theta`` is the triangulation angle (degrees) at each point between the rays to the two camera
    centres; ``G = exp(-(theta - theta0)^2 / (2 sigma^2))`` with ``sigma = sigma1`` for ``theta <= theta0``
    and ``sigma2`` above. A pair's score is the sum of G over the points both views see.

    Args:
        points: ``[..., 3]`` world points.
        centre_a, centre_b: camera centres, broadcastable to ``points``.
        theta0, sigma1, sigma2: the score's parameters (degrees; MVSNet's values by default).

    Returns:
        ``[...]`` the weight of each point.
    """
    ray_a, ray_b = centre_a - points, centre_b - points
    cos = np.sum(ray_a * ray_b, -1) / (np.linalg.norm(ray_a, axis=-1) * np.linalg.norm(ray_b, axis=-1))
    theta = np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))
    sigma = np.where(theta <= theta0, sigma1, sigma2)
    return np.exp(-((theta - theta0) ** 2) / (2 * sigma**2))


def choose_sources(srcs: Sequence[int], count: int, rng: np.random.Generator | None) -> list[int]:
    """``count`` sources: the first ones (``rng`` None) or a random subset in drawn order."""
    if rng is None:
        return list(srcs[:count])
    picks = rng.choice(len(srcs), size=count, replace=False)
    return [int(srcs[i]) for i in picks]


def choose_views(
    ref: int,
    srcs: Sequence[int],
    num_views: int,
    scale_range: Sequence[float] = (1.0, 1.0),
    rng: np.random.Generator | None = None,
) -> tuple[list[int], float]:
    """Views of a sample and its scene scale: the reference and its first ``num_views - 1`` sources
    with scale 1 (``rng`` None: val/test), else a random subset of the sources and ``s ~ U(scale_range)``."""
    if rng is None:
        return [ref, *srcs[: num_views - 1]], 1.0
    picked = choose_sources(srcs, num_views - 1, rng)
    return [ref, *picked], float(rng.uniform(*scale_range))
