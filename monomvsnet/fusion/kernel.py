"""The per-view consistency check of fusion (see :mod:`monomvsnet.fusion`): one reference view against its
sources, batched in torch.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
import torch.nn.functional as F

from ..geometry import pixel_grid, plane_sweep_grid, relative_projection
from .config import ConsistencyRule


def reproject_sources(
    ref_depth: torch.Tensor,
    src_depths: torch.Tensor,
    src_P_ref: torch.Tensor,
    ref_P_src: torch.Tensor,
    pixels: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Reference depth checked against S source depth maps (the module docstring's consistency check).

    Args:
        ref_depth: [H, W] reference depth.
        src_depths: [S, Hs, Ws] source depths.
        src_P_ref: [S, 4, 4] ``P_src @ P_ref^-1`` (same dtype as the depths).
        ref_P_src: [S, 4, 4] ``P_ref @ P_src^-1``.
        pixels: [K] row-major indices of the reference pixels to check; None = all H*W.

    Returns:
        ``depth`` [S, K]: reprojected depth d' (z in the reference camera of the lifted source sample);
        ``dist`` [S, K]: pixel distance between the reprojected and the start pixel (inf or NaN where
        d' = 0; both fail every threshold downstream).
    """
    S, Hs, Ws = src_depths.shape
    H, W = ref_depth.shape
    # grid_sample's coordinates n = 2 u / (Ws - 1) - 1 are an affine map N of the pixel (u, v): folded
    # into the projection (N @ src_P_ref gives n directly) and undone on the way back (ref_P_src @ N^-1).
    norm = torch.eye(4, dtype=torch.float64, device=src_P_ref.device)
    norm[0, 0], norm[1, 1], norm[0, 2], norm[1, 2] = 2 / (Ws - 1), 2 / (Hs - 1), -1.0, -1.0
    to_src = (norm @ src_P_ref.double()).to(src_P_ref.dtype)
    to_ref = (ref_P_src.double() @ torch.inverse(norm)).to(ref_P_src.dtype)
    nuv = plane_sweep_grid(to_src, ref_depth.expand(S, 1, H, W))  # S,1,H,W,2
    # plane_sweep_grid's result is a channel-last view of a channel-first tensor: this is free.
    nuv = nuv.permute(0, 4, 1, 2, 3).reshape(S, 2, H * W)
    grid = pixel_grid(H, W, ref_depth.device, ref_depth.dtype)[:2]  # 2,HW
    if pixels is not None and len(pixels) == H * W:
        pixels = None  # every pixel is checked: the selection would only copy
    if pixels is not None:
        # A 2-D index_select is about 3x faster than one along the last dim of a 3-D tensor.
        nuv = nuv.reshape(S * 2, H * W).index_select(1, pixels).view(S, 2, -1)
        grid = grid.index_select(1, pixels)
    K = nuv.shape[2]
    # Bilinear, zeros outside, pixel centres at the integer coordinates (geometry.sample_at_pixels). The
    # channel-first grid passed as a transposed view is read in place, faster than a channel-last copy.
    sampled = F.grid_sample(
        src_depths.unsqueeze(1), nuv.transpose(1, 2)[:, None], "bilinear", "zeros", align_corners=True
    )  # S,1,1,K
    R, t = to_ref[:, :3, :3], to_ref[:, :3, 3:]
    # (n_u d, n_v d, d) of each source sample, mapped into the reference: R (n_u, n_v, 1) d + t.
    pts = torch.bmm(R[:, :, :2], nuv).add_(R[:, :, 2:])  # S,3,K (baddbmm would first copy the bias)
    pts = torch.addcmul(t.expand_as(pts), pts, sampled.view(S, 1, K), out=pts)
    z = pts[:, 2]
    # Per coordinate: [S, K] rows with a contiguous inner dim stay on the vectorised path.
    dx, dy = pts[:, 0].div_(z).sub_(grid[0]), pts[:, 1].div_(z).sub_(grid[1])
    return z, torch.hypot(dx, dy)


class LevelIndex:
    """For nondecreasing thresholds t_0..t_{L-1}: the first level l with ``v < t_l`` (L if none; NaN -> L).

    Equal to ``searchsorted(t, v, right=True)`` for v >= 0, without its branchy binary search, as a float
    tensor of small integers. With a power-of-two bin width w, ``q = floor(v / w)`` is exact. When the
    thresholds are consecutive multiples ``(k0 + l) w`` (the distance law) the level is ``q - k0 + 1``
    clamped to [0, L]: plain arithmetic. When they are multiples of w in any other way, a table gives the
    number of thresholds <= the bin start. Otherwise w is below the smallest gap, at most one threshold
    lies in a bin, and a comparison with it (a second table) adds one.
    """

    def __init__(self, thresholds: tuple[float, ...], device: torch.device, dtype: torch.dtype) -> None:
        thr = torch.tensor(thresholds, dtype=dtype).double()
        levels = thr.tolist()
        gaps = [b - a for a, b in zip([0.0] + levels, levels) if b > a]
        self.searchsorted = len(set(levels)) != len(levels) or not gaps or levels[0] < 0
        self.thr, self.levels = thr.to(device, dtype), len(levels)
        if self.searchsorted:
            return
        powers = [2.0**e for e in range(6, -40, -1) if all((x / 2.0**e).is_integer() for x in levels)]
        exact = bool(powers) and levels[-1] / powers[0] < 4096
        width = powers[0] if exact else 2.0 ** math.floor(math.log2(min(gaps)) - 1)
        self.inv_width = 1.0 / width
        k0 = levels[0] / width
        consecutive = exact and levels == [(k0 + i) * width for i in range(len(levels))]
        self.offset = k0 - 1.0 if consecutive else None
        bins = int(levels[-1] / width) + 2
        if consecutive:
            return
        if bins > 1 << 16:
            self.searchsorted = True
            return
        starts = torch.arange(bins, dtype=torch.float64) * width
        base = torch.searchsorted(thr, starts, right=True)  # thresholds <= the bin start
        self.table = base.to(device, dtype)
        self.cap = float(bins - 1)
        self.in_bin = None
        if not exact:  # the threshold inside each bin (NaN: none; v >= NaN is False)
            self.in_bin = torch.cat([thr, thr.new_tensor([float("nan")])])[base].to(device, dtype)

    def __call__(self, v: torch.Tensor) -> torch.Tensor:
        """[...] float -> [...] float of v's dtype holding the levels (values below 0 count as 0)."""
        if self.searchsorted:
            level = torch.searchsorted(self.thr, v.nan_to_num(float("inf")), right=True, out_int32=True)
            return level.to(v.dtype)
        q = torch.mul(v, self.inv_width).floor_()  # exact: a power-of-two scale
        if self.offset is not None:
            return q.sub_(self.offset).clamp_(0.0, self.levels).nan_to_num_(self.levels)
        q = q.clamp_(0.0, self.cap).nan_to_num_(self.cap).int().view(-1)  # NaN and inf -> the last bin
        level = self.table.index_select(0, q).view(v.shape)
        if self.in_bin is not None:
            level += self.in_bin.index_select(0, q).view(v.shape).le_(v)  # float 1.0 where v >= it
        return level


class LevelCounter:
    """Counts, per pixel, the sources whose first passing level is <= l, for every level l, and tests the
    rule's ``count_l >= min_count_l`` for all l at once.

    Each source adds ``sum_{l >= first} 2^(b l)`` (a table lookup): the fields of b bits of the per-pixel
    sum are the counts. With ``2^(b-1) > S`` (S = all sources), adding ``2^(b-1) - min_count_l`` to
    field l sets its top bit exactly when ``count_l >= min_count_l`` and never carries into the next
    field. Levels are split over as many int64 words as needed (63 // b levels each).
    """

    def __init__(self, min_count: tuple[int, ...], num_sources: int, num_pixels: int, device) -> None:
        L = len(min_count)
        self.bits = max(num_sources, 1).bit_length() + 1
        self.per_word = 63 // self.bits
        half = 1 << (self.bits - 1)
        words = range(0, L, self.per_word)
        tables, adders, tops = [], [], []
        for w0 in words:
            lv = range(w0, min(w0 + self.per_word, L))
            tables.append(
                [sum(1 << (self.bits * (l - w0)) for l in lv if l >= first) for first in range(L + 1)]
            )
            # A level needing more sources than there are never passes: its field gets no adder.
            adders.append(
                sum(
                    (half - max(min_count[l], 0) if min_count[l] <= num_sources else 0)
                    << (self.bits * (l - w0))
                    for l in lv
                )
            )
            tops.append(sum(half << (self.bits * (l - w0)) for l in lv))
        self.tables = torch.tensor(tables, dtype=torch.int64, device=device)  # words, L+1
        self.adders, self.tops = adders, tops
        self.sums = torch.zeros(len(tables), num_pixels, dtype=torch.int64, device=device)
        self.last_shift = self.bits * ((L - 1) - (len(tables) - 1) * self.per_word)

    def add(self, first: torch.Tensor) -> None:
        """first: [S, K] int32 first passing level of each source (L = none)."""
        for word, table in enumerate(self.tables):
            self.sums[word] += table.index_select(0, first.view(-1)).view(first.shape).sum(0)

    def consistent(self) -> torch.Tensor:
        """[K] bool: some level l has count_l >= min_count_l."""
        out = torch.zeros(self.sums.shape[1], dtype=torch.bool, device=self.sums.device)
        for word, (adder, top) in enumerate(zip(self.adders, self.tops)):
            out |= torch.add(self.sums[word], adder).bitwise_and_(top) != 0
        return out

    def last_count(self) -> torch.Tensor:
        """[K] int64: sources passing the last level."""
        return (self.sums[-1] >> self.last_shift) & ((1 << self.bits) - 1)


def _stacked(depths: torch.Tensor | Sequence[torch.Tensor]) -> torch.Tensor:
    return depths if isinstance(depths, torch.Tensor) else torch.stack(list(depths))


def fuse_view(
    ref_depth: torch.Tensor,
    ref_conf: torch.Tensor,
    ref_P: torch.Tensor,
    src_depths: torch.Tensor | Sequence[torch.Tensor],
    src_P: torch.Tensor,
    rule: ConsistencyRule,
    source_chunk: int = 10,
    all_pixels: bool = False,
) -> dict[str, torch.Tensor]:
    """Consistency masks and fused depth of one reference view.

    Only pixels with depth > 0 can be consistent, and only those that also pass the photometric test
    are checked unless ``all_pixels`` (the points are the same; ``geo`` then covers every pixel).

    Args:
        ref_depth: [H, W] float32 depth.
        ref_conf: [H, W] its confidence.
        ref_P: [4, 4] float64 projection (:func:`geometry.projection_matrix`).
        src_depths: [S, Hs, Ws] float32 source depths (S may be 0), on any device; or S maps [Hs, Ws],
            stacked ``source_chunk`` at a time (the caller need not hold a stack of all S).
        src_P: [S, 4, 4] float64 source projections.
        rule: thresholds.
        source_chunk: sources per batched pass.
        all_pixels: check every pixel with depth > 0, not only the photometrically valid ones.

    Returns:
        ``depth`` [H, W] float64 fused depth (the own depth where not checked), bool [H, W] masks
        ``photo``, ``geo``, ``final``.
    """
    H, W = ref_depth.shape
    device, dtype, L = ref_depth.device, ref_depth.dtype, len(rule.dist)
    photo = ref_conf > rule.conf
    checked = (ref_depth > 0) & (photo | all_pixels)
    pixels = checked.view(-1).nonzero().squeeze(1)  # K
    ref = ref_depth.reshape(-1)[pixels]
    dist_level, rel_level = LevelIndex(rule.dist, device, dtype), LevelIndex(rule.rel, device, dtype)
    S = len(src_depths) if len(pixels) else 0
    counter = LevelCounter(rule.min_count, S, len(pixels), device)
    depth_sum = torch.zeros(len(pixels), dtype=dtype, device=device)
    for start in range(0, S, source_chunk):
        P = src_P[start : start + source_chunk].to(device)
        depth, dist = reproject_sources(
            ref_depth,
            _stacked(src_depths[start : start + source_chunk]).to(device, dtype),
            relative_projection(P, ref_P).to(dtype),
            relative_projection(ref_P.expand_as(P), P).to(dtype),
            pixels,
        )
        rel = torch.sub(depth, ref).abs_().div_(ref)
        # Both bounds are nondecreasing, so a source passes level l iff l >= its first passing level.
        first = torch.maximum(dist_level(dist), rel_level(rel))  # S,K float levels 0..L
        counter.add(first.int())
        # first - L clamped at -1 is -1 where the last level passes (first < L), else 0; d' is finite there.
        depth_sum -= depth.nan_to_num_(0.0, 0.0, 0.0).mul_(first.sub_(L).clamp_(min=-1.0)).sum(0)
    geo = torch.zeros(H * W, dtype=torch.bool, device=device)
    geo[pixels] = counter.consistent()
    fused = ref_depth.reshape(-1).to(torch.float64, copy=True)
    fused[pixels] = (depth_sum.double() + ref.double()) / (counter.last_count().double() + 1.0)
    fused = fused.view(H, W)
    if rule.conf_override is not None:
        fused = torch.where(ref_conf > rule.conf_override, ref_depth.double(), fused)
    geo = geo.view(H, W)
    return {"depth": fused, "photo": photo, "geo": geo, "final": photo & geo}
