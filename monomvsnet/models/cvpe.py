"""Cross-view position encoding (CVPE) and the linear-attention source-feature enhancer.

At stage 1 every source feature attends to itself and to the reference feature (4 x (self,
cross) linear-attention layers). Before the first layer both token sets receive a sinusoidal
2-D position encoding and a CVPE: the *other* view's feature warped onto this view over a few
inverse-depth planes, compressed by a camera-conditioned conv/SE block. The enhanced stage-1
source feature is then pushed down to the finer stages by a reduce/upsample/add/smooth pathway.
Reference features are never modified.

The attention and the pathway process all sources as one batch of ``B * (V - 1)`` pairs. The camera
encoder holds the only BatchNorms here. In train mode it is called as in the authors' per-source loop:
for each source view, first on the reference warped onto that source (with the source's camera), then
on the source warped onto the reference (with the reference's camera), batch B each, so that its batch
and running statistics are the authors'. ``bn_per_view=False``, and batch 1 (BatchNorm1d cannot
normalise a single camera; the authors' code fails there), use one call over both directions of all
sources instead. In eval mode BatchNorm uses its running statistics and the encoder runs once over all
``2 B (V - 1)`` volumes, which are warped one source at a time straight into its input.
"""

from __future__ import annotations

import logging
import math

import torch
import torch.nn as nn
import torch.nn.functional as F

from ..geometry import projection_matrix, relative_projection
from ..sampling import inverse_hypotheses
from .execution import PLAIN, ExecutionPolicy

logger = logging.getLogger(__name__)


def sinusoidal_position_encoding(channels: int, height: int, width: int, device=None) -> torch.Tensor:
    """LoFTR-style 2-D sine encoding ``[C, H, W]``.

    For ``k = 0 .. C/4 - 1`` and ``w_k = 10000^(-k / (C/4))``: channel ``4k`` is ``sin(w_k x)``,
    ``4k+1`` is ``cos(w_k x)``, ``4k+2`` is ``sin(w_k y)`` and ``4k+3`` is ``cos(w_k y)``, with
    ``x``, ``y`` the 1-based column and row. Computed on the fly (the reference caps it at 600x600).
    """
    quarter = channels // 4
    x = torch.arange(1, width + 1, device=device, dtype=torch.float32).view(1, 1, width)
    y = torch.arange(1, height + 1, device=device, dtype=torch.float32).view(1, height, 1)
    # Same float32 expression as the reference table: exp(2k * (-ln 10000 / (C/2))).
    k2 = torch.arange(0, channels // 2, 2, device=device, dtype=torch.float32)
    omega = torch.exp(k2 * (-math.log(10000.0) / (channels // 2))).view(quarter, 1, 1)
    pe = torch.zeros(channels, height, width, device=device)
    pe[0::4] = torch.sin(x * omega)
    pe[1::4] = torch.cos(x * omega)
    pe[2::4] = torch.sin(y * omega)
    pe[3::4] = torch.cos(y * omega)
    return pe


class _MLP(nn.Module):
    def __init__(self, cin: int, hidden: int, cout: int) -> None:
        super().__init__()
        self.fc1 = nn.Linear(cin, hidden)
        self.fc2 = nn.Linear(hidden, cout)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.fc2(F.relu(self.fc1(x)))


class _SEGate(nn.Module):
    def __init__(self, channels: int) -> None:
        super().__init__()
        self.conv_reduce = nn.Conv2d(channels, channels, 1)
        self.conv_expand = nn.Conv2d(channels, channels, 1)

    def gate(self, context: torch.Tensor) -> torch.Tensor:
        return torch.sigmoid(self.conv_expand(F.relu(self.conv_reduce(context))))

    def forward(self, x: torch.Tensor, context: torch.Tensor) -> torch.Tensor:
        return x * self.gate(context)


class CameraEncoder(nn.Module):
    """Compress a warped ``[N, C, P, H, W]`` volume to ``[N, C, H, W]``, gated by a 4x4 camera."""

    def __init__(self, channels: int = 64, planes: int = 8) -> None:
        super().__init__()
        self.reduce_conv = nn.Sequential(
            nn.Conv2d(channels * planes, channels, 3, padding=1),
            nn.BatchNorm2d(channels),
            nn.ReLU(inplace=True),
        )
        self.bn = nn.BatchNorm1d(16)
        self.context_mlp = _MLP(16, channels, channels)
        self.context_se = _SEGate(channels)
        self.context_conv = nn.Conv2d(channels, channels, 1)

    def forward(self, volume: torch.Tensor, camera: torch.Tensor) -> torch.Tensor:
        """Args: volume ``[N, C, P, H, W]``; camera ``[N, 4, 4]``. Returns ``[N, C, H, W]``."""
        return self.apply_gate(volume, self.camera_gate(camera))

    def camera_gate(self, camera: torch.Tensor) -> torch.Tensor:
        """The camera path, BN1d -> MLP -> SE gate: ``[N, 4, 4]`` -> ``[N, C, 1, 1]`` in (0, 1)."""
        N = camera.shape[0]
        context = self.context_mlp(self.bn(camera.reshape(N, 16)))
        return self.context_se.gate(context.view(N, -1, 1, 1))

    def apply_gate(self, volume: torch.Tensor, gate: torch.Tensor) -> torch.Tensor:
        """The feature path, gated: ``[N, C, P, H, W]`` and ``[N, C, 1, 1]`` -> ``[N, C, H, W]``."""
        N, C, P, H, W = volume.shape
        # Channel index c * P + p: the B,C,D,H,W memory order kept by the reshape.
        feat = self.reduce_conv(volume.reshape(N, C * P, H, W))
        return self.context_conv(feat * gate)


class LinearAttention(nn.Module):
    """Multi-head linear attention with the feature map ``elu(x) + 1``."""

    def __init__(self, d_model: int, heads: int) -> None:
        super().__init__()
        self.heads = heads
        self.query_projection = nn.Linear(d_model, d_model)
        self.key_projection = nn.Linear(d_model, d_model)
        self.value_projection = nn.Linear(d_model, d_model)
        self.out_projection = nn.Linear(d_model, d_model)

    def forward(self, x: torch.Tensor, source: torch.Tensor, exported: bool = False) -> torch.Tensor:
        """Args: x ``[N, L, C]`` queries; source ``[N, S, C]`` keys/values; ``exported``: the form for
        an exported graph (the execution policy's ``export``). Returns ``[N, L, C]``."""
        N, L, C = x.shape
        h = self.heads
        q = F.elu(self.query_projection(x).view(N, L, h, C // h)) + 1
        k = F.elu(self.key_projection(source).view(N, -1, h, C // h)) + 1
        v = self.value_projection(source).view(N, -1, h, C // h)
        if exported:
            # ONNX Runtime's Einsum is a generic kernel (0.6 s of a 1152x832 forward at 2 threads, the 24
            # einsums of the 8 layers): the same products as batched matrix products, per head.
            qh = q.transpose(1, 2)  # N, h, L, d
            kv = torch.matmul(k.permute(0, 2, 3, 1), v.transpose(1, 2))  # N, h, d, m
            z = 1.0 / (torch.matmul(qh, k.sum(dim=1).unsqueeze(-1)) + 1e-6)  # N, h, L, 1
            out = (torch.matmul(qh, kv) * z).transpose(1, 2)  # N, L, h, m
            return self.out_projection(out.reshape(N, L, C))
        kv = torch.einsum("nshd,nshm->nhmd", k, v)
        z = 1.0 / (torch.einsum("nlhd,nhd->nlh", q, k.sum(dim=1)) + 1e-6)
        out = torch.einsum("nlhd,nhmd,nlh->nlhm", q, kv, z)
        return self.out_projection(out.reshape(N, L, C))


class AttentionLayer(nn.Module):
    """Post-norm encoder layer: ``x = LN1(x + attn(x, s)); x = LN2(x + FFN(x))``."""

    def __init__(self, d_model: int, heads: int) -> None:
        super().__init__()
        self.attention = LinearAttention(d_model, heads)
        self.linear1 = nn.Linear(d_model, 2 * d_model)
        self.linear2 = nn.Linear(2 * d_model, d_model)
        self.norm1 = nn.LayerNorm(d_model)
        self.norm2 = nn.LayerNorm(d_model)

    def forward(self, x: torch.Tensor, source: torch.Tensor, exported: bool = False) -> torch.Tensor:
        x = self.norm1(x + self.attention(x, source, exported))
        return self.norm2(x + self.linear2(F.relu(self.linear1(x))))


class CVPETransformer(nn.Module):
    """The 8 alternating self/cross layers, with the camera encoder producing the CVPE."""

    def __init__(self, d_model: int = 64, heads: int = 8, pairs: int = 4, planes: int = 8, cvpe: bool = True):
        super().__init__()
        self.layer_names = ["self", "cross"] * pairs
        self.layers = nn.ModuleList(AttentionLayer(d_model, heads) for _ in self.layer_names)
        self.cam_encode = CameraEncoder(d_model, planes) if cvpe else None
        for p in self.layers.parameters():
            if p.dim() > 1:
                nn.init.xavier_uniform_(p)

    def forward(self, src: torch.Tensor, ref: torch.Tensor, policy: ExecutionPolicy = PLAIN) -> torch.Tensor:
        """Args: src, ref ``[N, L, C]`` tokens (encodings already added). Returns new src tokens.

        With ``policy.recompute`` and from ``recompute_min_token_elements`` elements of ``src``, each layer
        is recomputed in the backward instead of storing its dozen token-sized intermediates: the layers
        have LayerNorm only (no BatchNorm) and no randomness, so the outputs and gradients are the same bit
        for bit.
        """
        size, min_size = src.numel(), policy.settings.recompute_min_token_elements
        for name, layer in zip(self.layer_names, self.layers):
            source = src if name == "self" else ref
            src = policy.call(layer, src, source, policy.export, size=size, min_size=min_size)
        return src


def image_to_world(K: torch.Tensor, E: torch.Tensor, size: tuple[int, int], mode: str) -> torch.Tensor:
    """The 4x4 camera matrix given to the CVPE camera encoder.

    Args:
        K: ``[N, 3, 3]`` stage-1 intrinsics.
        E: ``[N, 4, 4]`` camera-from-world extrinsics.
        size: ``(h, w)`` of the stage-1 map (used by the legacy variant only).
        mode: "inverse" = ``E^-1 K4^-1`` (the authors' fix f8a99d6, the true image-to-world map);
            "legacy" = ``E K4'^-1`` with the rows of K scaled by ``w`` and ``h`` (pre-fix code).

    Returns:
        ``[N, 4, 4]``.
    """
    K4 = torch.eye(4, dtype=K.dtype, device=K.device).repeat(K.shape[0], 1, 1)
    if mode == "inverse":
        K4[:, :3, :3] = K
        return torch.inverse(E) @ torch.inverse(K4)
    if mode == "legacy":
        Ks = K.clone()
        Ks[:, 0] = Ks[:, 0] * size[1]
        Ks[:, 1] = Ks[:, 1] * size[0]
        K4[:, :3, :3] = Ks
        return E @ torch.inverse(K4)
    raise ValueError(f"unknown cvpe_camera mode {mode!r}; expected 'inverse' or 'legacy'")


class SourceEnhancer(nn.Module):
    """CVPE + attention at stage 1 and the pathway that carries it to stages 2-4.

    Attribute names match the released checkpoint (``FMT_with_CVPE``, ``dim_reduction_k``,
    ``smooth_k``).
    """

    def __init__(
        self,
        d_model: int = 64,
        heads: int = 8,
        pairs: int = 4,
        planes: int = 8,
        cvpe: bool = True,
        camera_mode: str = "inverse",
        bn_per_view: bool = True,
    ) -> None:
        super().__init__()
        self.planes = planes
        self.camera_mode = camera_mode
        self.bn_per_view = bn_per_view
        self._warned_batch1 = False
        self.FMT_with_CVPE = CVPETransformer(d_model, heads, pairs, planes, cvpe)
        chans = (d_model, d_model // 2, d_model // 4, d_model // 8)
        for k in (1, 2, 3):
            setattr(self, f"dim_reduction_{k}", nn.Conv2d(chans[k - 1], chans[k], 1, bias=False))
            setattr(self, f"smooth_{k}", nn.Conv2d(chans[k], chans[k], 3, padding=1, bias=False))

    def forward(
        self,
        ref: torch.Tensor,
        src: list[torch.Tensor],
        K1: torch.Tensor,
        extrinsics: torch.Tensor,
        depth_range: torch.Tensor,
        policy: ExecutionPolicy = PLAIN,
    ) -> list[torch.Tensor]:
        """Enhance the source features of all stages, run as ``policy`` says.

        Args:
            ref: ``[B, 64, h, w]`` reference stage-1 feature.
            src: source features per stage, ``[B, S, C_s, H_s, W_s]`` with ``S = V - 1``.
            K1: ``[B, V, 3, 3]`` stage-1 intrinsics.
            extrinsics: ``[B, V, 4, 4]``.
            depth_range: ``[B, 2]`` (d_min, d_max).

        Returns:
            The enhanced source features per stage, same shapes as ``src``.
        """
        B, S, C, h, w = src[0].shape
        src1 = src[0].reshape(B * S, C, h, w)
        ref_rep = ref.unsqueeze(1).expand(B, S, C, h, w).reshape(B * S, C, h, w)
        pe = sinusoidal_position_encoding(C, h, w, ref.device).to(ref.dtype)
        ref_in, src_in = ref_rep + pe, src1 + pe
        encoder = self.FMT_with_CVPE.cam_encode
        if encoder is not None:
            cvpe_ref, cvpe_src = self._cvpe(encoder, ref, src1, K1, extrinsics, depth_range, (h, w), policy)
            ref_in, src_in = ref_in + cvpe_src, src_in + cvpe_ref
        tokens = self.FMT_with_CVPE(_tokens(src_in), _tokens(ref_in), policy)
        out = [tokens.transpose(1, 2).reshape(B * S, C, h, w)]
        for k, finer in enumerate(src[1:], start=1):
            fine = finer.reshape(B * S, *finer.shape[2:])
            reduced = getattr(self, f"dim_reduction_{k}")(out[-1])
            up = F.interpolate(reduced, size=fine.shape[-2:], mode="bilinear", align_corners=False)
            out.append(getattr(self, f"smooth_{k}")(up.add_(fine)))  # in place: no extra full-size map
        return [o.reshape(B, S, *o.shape[1:]) for o in out]

    def _cvpe(
        self,
        encoder: CameraEncoder,
        ref: torch.Tensor,
        src: torch.Tensor,
        K1: torch.Tensor,
        extrinsics: torch.Tensor,
        depth_range: torch.Tensor,
        size: tuple[int, int],
        policy: ExecutionPolicy,
    ):
        """CVPE of the reference (warped onto each source) and of each source (onto the reference).

        Args:
            ref: ``[B, C, h, w]`` reference stage-1 feature.
            src: ``[B * S, C, h, w]`` source stage-1 features (index ``b * S + s``).

        Returns:
            ``(cvpe_ref, cvpe_src)``, each ``[B * S, C, h, w]``: the first lives on the source grids.
        """
        B, V = K1.shape[:2]
        S = V - 1
        P = projection_matrix(K1, extrinsics)  # B,V,4,4
        i2w = image_to_world(K1.reshape(B * V, 3, 3), extrinsics.reshape(B * V, 4, 4), size, self.camera_mode)
        i2w = i2w.view(B, V, 4, 4)
        if encoder.training and (not self.bn_per_view or B == 1):
            if self.bn_per_view and not self._warned_batch1:
                # BatchNorm1d cannot normalise one camera (the authors' code fails here); use all.
                logger.warning(
                    "train mode with batch 1: the CVPE camera encoder's BatchNorm takes one call over all "
                    "%d cameras instead of the authors' per-source calls of B cameras (use batch >= 2)",
                    2 * S,
                )
                self._warned_batch1 = True
            return self._cvpe_one_call(encoder, ref, src, P, i2w, depth_range, size, policy)
        ones = torch.ones(B, *size, device=ref.device, dtype=ref.dtype)
        planes = 1.0 / inverse_hypotheses(
            ones / depth_range[:, 1, None, None], ones / depth_range[:, 0, None, None], self.planes
        )
        src = src.view(B, S, *src.shape[1:])

        def calls():
            # Per source view: the reference seen from the source grid (with the source's camera), then
            # the source seen from the reference grid (with the reference's camera).
            for n in range(S):
                P_src = P[:, n + 1]
                yield policy.warp(ref, relative_projection(P[:, 0], P_src), planes), i2w[:, n + 1]
                yield policy.warp(src[:, n], relative_projection(P_src, P[:, 0]), planes), i2w[:, 0]

        if encoder.training or policy.export:
            # Exported: one call per warp too, so that ONNX Runtime holds one warped volume at a time
            # instead of all 2 S of them and their concatenation (the buffer writes below would be
            # scatters in the graph); the same values to float rounding.
            out = [encoder(volume, camera) for volume, camera in calls()]
            # Back to the b * S + n order of the pairs.
            return torch.stack(out[0::2], dim=1).flatten(0, 1), torch.stack(out[1::2], dim=1).flatten(0, 1)
        # Eval: BatchNorm uses its running statistics, so one call over both directions of all sources
        # is the same maths; it stays one call because small matrix products (the camera MLP, the 1x1
        # convs at low resolution) round differently for other batch sizes. The warps go straight into
        # that call's input, one source at a time (no concatenated copy of all of them).
        volumes = None
        for k, (volume, _) in enumerate(calls()):
            if volumes is None:
                volumes = volume.new_empty((2, B, S, *volume.shape[1:]))
            volumes[k % 2, :, k // 2] = volume  # direction, batch element, source
            del volume
        cameras = torch.cat(
            [i2w[:, 1:].reshape(B * S, 4, 4), i2w[:, :1].expand(B, S, 4, 4).reshape(B * S, 4, 4)]
        )
        both = encoder(volumes.flatten(0, 2), cameras)
        return both[: B * S], both[B * S :]

    def _cvpe_one_call(self, encoder, ref, src, P, i2w, depth_range, size, policy):
        """``bn_per_view=False`` in train mode: one encoder call over both directions of all sources."""
        B, V = P.shape[:2]
        S = V - 1
        ref = ref.unsqueeze(1).expand(B, S, *ref.shape[1:]).reshape(B * S, *ref.shape[1:])
        P_ref = P[:, :1].expand(B, S, 4, 4).reshape(B * S, 4, 4)
        P_src = P[:, 1:].reshape(B * S, 4, 4)
        i2w_ref = i2w[:, :1].expand(B, S, 4, 4).reshape(B * S, 4, 4)
        i2w_src = i2w[:, 1:].reshape(B * S, 4, 4)
        rng = depth_range.repeat_interleave(S, dim=0)
        ones = torch.ones(B * S, *size, device=ref.device, dtype=ref.dtype)
        planes = 1.0 / inverse_hypotheses(
            ones / rng[:, 1, None, None], ones / rng[:, 0, None, None], self.planes
        )
        ref_on_src = policy.warp(ref, relative_projection(P_ref, P_src), planes)
        src_on_ref = policy.warp(src, relative_projection(P_src, P_ref), planes)
        both = encoder(torch.cat([ref_on_src, src_on_ref]), torch.cat([i2w_src, i2w_ref]))
        return both[: B * S], both[B * S :]


def _tokens(x: torch.Tensor) -> torch.Tensor:
    """``[N, C, H, W]`` -> ``[N, H*W, C]`` (token index y * W + x)."""
    return x.flatten(2).transpose(1, 2)
