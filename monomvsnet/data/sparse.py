"""Depth ranges and source views of the views of a sparse model, from the sparse points they observe (the
rules of ``monomvsnet-colmap2mvs``, :mod:`monomvsnet.sfm.colmap`, and of the ETH3D loader's official
layout, :mod:`monomvsnet.data.eth3d`).

* **Depth range** per view: ``depth_min = (1 - near_margin) * P_lo`` and ``depth_max = (1 + far_margin) *
  P_hi`` over the z of the sparse points the view observes (its track entries), with the percentiles
  ``(P_lo, P_hi) = (1, 99)``; a view that observes fewer than ``min_view_points`` points uses every point
  in front of it that projects into its image instead.
* **Source views** by the MVSNet score summed over the points both views observe
  (:func:`~monomvsnet.data.views.view_selection_score`); each view keeps its best ``num_sources`` views
  with a positive score, best first.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from ..sfm.colmap_model import ColmapError, SparseScene
from .views import view_selection_score

logger = logging.getLogger(__name__)


@dataclass
class SparseViewConfig:
    """Parameters of the depth ranges and the view selection (module docstring).

    Attributes:
        depth_percentiles: (low, high) percentiles of a view's sparse-point depths, in [0, 100].
        near_margin: depth_min = (1 - near_margin) * low percentile.
        far_margin: depth_max = (1 + far_margin) * high percentile.
        min_view_points: below this many observed points a view falls back to all points in front of it.
        num_sources: source views kept per reference.
        theta0, sigma1, sigma2: MVSNet view-selection score parameters (degrees,
            :func:`monomvsnet.data.views.view_selection_score`).
    """

    # 1/99 as colmap2mvsnet: a few mismatched points must not stretch the range.
    depth_percentiles: tuple[float, float] = (1.0, 99.0)
    # Measured on the project's synthetic scene (320x256, 16 views, ~1250 SIFT points): without margins
    # the percentile range misses 8 % of a view's GT depths on average, 13 % at worst (mostly the far
    # ground at the image borders: P_hi is up to 11 % short of the farthest surface); with 10 % / 15 %
    # every view holds 100 % of its GT depths, at 0.90-0.93 x the nearest and 1.02-1.12 x the farthest.
    near_margin: float = 0.1
    far_margin: float = 0.15
    min_view_points: int = 10
    num_sources: int = 10
    theta0: float = 5.0
    sigma1: float = 1.0
    sigma2: float = 10.0

    def __post_init__(self) -> None:
        lo, hi = self.depth_percentiles
        if not 0.0 <= lo < hi <= 100.0:
            raise ValueError(
                f"depth_percentiles must satisfy 0 <= low < high <= 100, got {self.depth_percentiles}"
            )
        if not 0.0 <= self.near_margin < 1.0 or self.far_margin < 0.0:
            raise ValueError(
                f"need 0 <= near_margin < 1 and far_margin >= 0, got {self.near_margin}, {self.far_margin}"
            )
        if self.num_sources < 1:
            raise ValueError(f"need num_sources >= 1, got {self.num_sources}")


def _camera_z(scene: SparseScene, view: int, points: np.ndarray) -> np.ndarray:
    E = scene.extrinsics[view]
    return points @ E[2, :3] + E[2, 3]


def _in_front_and_inside(scene: SparseScene, view: int) -> np.ndarray:
    """Mask [P] of the points in front of ``view`` that project into its image."""
    E, K = scene.extrinsics[view], scene.intrinsics[view]
    x = scene.points @ E[:3, :3].T + E[:3, 3]
    z = x[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = (x @ K.T)[:, :2] / z[:, None]
    w, h = scene.sizes[view]
    return (z > 0) & (uv[:, 0] >= -0.5) & (uv[:, 0] <= w - 0.5) & (uv[:, 1] >= -0.5) & (uv[:, 1] <= h - 0.5)


def depth_ranges(scene: SparseScene, cfg: SparseViewConfig) -> np.ndarray:
    """Per-view [depth_min, depth_max] from robust percentiles of the sparse depths, widened by the margins.

    Returns:
        [V, 2] float64.

    Raises:
        ColmapError: a view with no sparse point in front of it.
    """
    out = np.zeros((len(scene.names), 2))
    for v in range(len(scene.names)):
        z = _camera_z(scene, v, scene.points[scene.obs_point[scene.obs_view == v]])
        z = z[z > 0]
        if len(z) < cfg.min_view_points:
            z_all = _camera_z(scene, v, scene.points[_in_front_and_inside(scene, v)])
            logger.warning(
                "view %d (%s) observes %d sparse points; its depth range uses the %d points in view instead",
                v,
                scene.names[v],
                len(z),
                len(z_all),
            )
            z = z_all
        if len(z) == 0:
            raise ColmapError(
                f"view {v} ({scene.names[v]}) has no sparse point in front of it: no depth range"
            )
        lo, hi = np.percentile(z, cfg.depth_percentiles)
        out[v] = (1.0 - cfg.near_margin) * lo, (1.0 + cfg.far_margin) * hi
    return out


def view_selection_scores(scene: SparseScene, cfg: SparseViewConfig) -> np.ndarray:
    """Symmetric MVSNet scores [V, V] (zero diagonal) over the points that both views observe."""
    num_views = len(scene.names)
    centres = np.stack([-E[:3, :3].T @ E[:3, 3] for E in scene.extrinsics])  # V,3
    scores = np.zeros((num_views, num_views))
    order = np.lexsort((scene.obs_view, scene.obs_point))
    pts, views = scene.obs_point[order], scene.obs_view[order]
    starts = np.flatnonzero(np.r_[True, pts[1:] != pts[:-1]])
    lengths = np.diff(np.r_[starts, len(pts)])
    # Group tracks by length so that every pair of every track is scored in one vectorised step.
    for length in np.unique(lengths[lengths >= 2]):
        first = starts[lengths == length]
        track = views[first[:, None] + np.arange(length)]  # N,L view ids
        X = scene.points[pts[first]]  # N,3
        a, b = np.triu_indices(length, 1)
        va, vb = track[:, a], track[:, b]  # N,L(L-1)/2
        weight = view_selection_score(
            X[:, None], centres[va], centres[vb], cfg.theta0, cfg.sigma1, cfg.sigma2
        )  # N,L(L-1)/2
        np.add.at(scores, (va.ravel(), vb.ravel()), weight.ravel())
    scores = scores + scores.T
    np.fill_diagonal(scores, 0.0)
    return scores


def select_sources(
    scores: np.ndarray, num_sources: int
) -> tuple[list[tuple[int, list[int]]], list[list[float]]]:
    """Per reference, the ``num_sources`` views of highest positive score, best first (ties: lower id)."""
    pairs, pair_scores = [], []
    for ref in range(len(scores)):
        order = [int(j) for j in np.argsort(-scores[ref], kind="stable") if j != ref and scores[ref, j] > 0]
        order = order[:num_sources]
        pairs.append((ref, order))
        pair_scores.append([float(scores[ref, j]) for j in order])
    return pairs, pair_scores
