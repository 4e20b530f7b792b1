"""DINOv2 vision transformer (patch 14, no register tokens), the encoder of Depth Anything V2.

Behaves as the DINOv2 encoder inside the authors' released code (GitHub JianfeiJ/MonoMVSNet).
Sub-module names follow the official checkpoints (``pretrained.*`` in
``depth_anything_v2_vits.pth``), so the published weights load without remapping.

Token layout: index 0 is the class token, then the ``h_p * w_p`` patch tokens in row-major order
(token ``1 + row * w_p + col``).
"""

import math

import torch
import torch.nn.functional as F
from torch import nn

PATCH_SIZE = 14
# The position table was trained for 518 x 518 inputs, i.e. a 37 x 37 patch grid.
PRETRAIN_GRID = 37
# DINOv2 offsets the bicubic scale factor by 0.1 patch; kept because the weights were trained with it.
INTERPOLATE_OFFSET = 0.1


def interpolate_pos_embed(pos_embed: torch.Tensor, h_p: int, w_p: int) -> torch.Tensor:
    """Resize a square learned position table to an ``h_p x w_p`` patch grid, as DINOv2 does.

    The class position is kept; the ``M x M`` patch part is resized bicubically (PyTorch's
    A = -0.75 kernel, align_corners=False, no antialias) in float32 with
    ``scale_factor = ((h_p + 0.1) / M, (w_p + 0.1) / M)``. Passing a scale factor instead of a size
    makes output row ``i`` sample source row ``(i + 0.5) * M / (h_p + 0.1) - 0.5``; using
    ``size=(h_p, w_p)`` would give noticeably different embeddings than the ones the network was
    trained with. The table is returned unchanged for the native ``M x M`` grid.

    Args:
        pos_embed: Learned table, class position first, ``[1, 1 + M*M, C]``.
        h_p: Number of patch rows.
        w_p: Number of patch columns.

    Returns:
        Position embeddings ``[1, 1 + h_p*w_p, C]`` in the dtype of ``pos_embed``.
    """
    n_patch = pos_embed.shape[1] - 1
    m = int(math.isqrt(n_patch))
    if m * m != n_patch:
        raise ValueError(f"pos_embed must hold 1 + M*M vectors, got {pos_embed.shape[1]}")
    if h_p == m and w_p == m:
        return pos_embed
    dim = pos_embed.shape[-1]
    table = pos_embed.float()
    grid = table[:, 1:].reshape(1, m, m, dim).permute(0, 3, 1, 2)  # 1,C,M,M
    scale = ((h_p + INTERPOLATE_OFFSET) / m, (w_p + INTERPOLATE_OFFSET) / m)
    grid = F.interpolate(grid, scale_factor=scale, mode="bicubic", align_corners=False, antialias=False)
    if grid.shape[-2:] != (h_p, w_p):
        raise RuntimeError(f"position table resized to {tuple(grid.shape[-2:])}, expected {(h_p, w_p)}")
    grid = grid.permute(0, 2, 3, 1).reshape(1, h_p * w_p, dim)
    return torch.cat([table[:, :1], grid], dim=1).to(pos_embed.dtype)


class PatchEmbed(nn.Module):
    """Non-overlapping 14 x 14 patches to tokens (a strided convolution with bias, no norm)."""

    def __init__(self, embed_dim: int) -> None:
        super().__init__()
        self.proj = nn.Conv2d(3, embed_dim, kernel_size=PATCH_SIZE, stride=PATCH_SIZE)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Map ``[B, 3, 14*h_p, 14*w_p]`` images to row-major patch tokens ``[B, h_p*w_p, C]``."""
        return self.proj(x).flatten(2).transpose(1, 2)


class Attention(nn.Module):
    """Multi-head self-attention with a fused ``(q|k|v) x heads x head_dim`` projection."""

    def __init__(self, dim: int, num_heads: int) -> None:
        super().__init__()
        if dim % num_heads:
            raise ValueError(f"dim {dim} is not divisible by num_heads {num_heads}")
        self.num_heads = num_heads
        self.qkv = nn.Linear(dim, 3 * dim)
        self.proj = nn.Linear(dim, dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Attend over all tokens (no mask).

        Args:
            x: Tokens ``[B, N, C]``.

        Returns:
            Attended tokens ``[B, N, C]``.
        """
        b, n, c = x.shape
        # Output feature index of qkv = which * C + head * head_dim + d.
        qkv = self.qkv(x).reshape(b, n, 3, self.num_heads, c // self.num_heads)
        q, k, v = qkv.permute(2, 0, 3, 1, 4).unbind(0)  # each B,heads,N,head_dim
        # Default scale head_dim**-0.5 equals DINOv2's explicit q * scale before q @ k^T.
        out = F.scaled_dot_product_attention(q, k, v)
        return self.proj(out.transpose(1, 2).reshape(b, n, c))


class LayerScale(nn.Module):
    """Learned per-channel residual-branch scale."""

    def __init__(self, dim: int, init_value: float = 1.0) -> None:
        super().__init__()
        self.gamma = nn.Parameter(torch.full((dim,), init_value))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Scale the last axis of ``x [..., C]``."""
        return x * self.gamma


class Mlp(nn.Module):
    """Two-layer MLP with exact (erf) GELU."""

    def __init__(self, dim: int, hidden_dim: int) -> None:
        super().__init__()
        self.fc1 = nn.Linear(dim, hidden_dim)
        self.act = nn.GELU()
        self.fc2 = nn.Linear(hidden_dim, dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Apply the MLP to tokens ``[B, N, C]``."""
        return self.fc2(self.act(self.fc1(x)))


class Block(nn.Module):
    """Pre-norm transformer block with LayerScale on both residual branches."""

    def __init__(self, dim: int, num_heads: int, mlp_ratio: float = 4.0) -> None:
        super().__init__()
        self.norm1 = nn.LayerNorm(dim, eps=1e-6)
        self.attn = Attention(dim, num_heads)
        self.ls1 = LayerScale(dim)
        self.norm2 = nn.LayerNorm(dim, eps=1e-6)
        self.mlp = Mlp(dim, int(dim * mlp_ratio))
        self.ls2 = LayerScale(dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Update tokens ``[B, N, C]``."""
        x = x + self.ls1(self.attn(self.norm1(x)))
        return x + self.ls2(self.mlp(self.norm2(x)))


class DinoVisionTransformer(nn.Module):
    """DINOv2 ViT/14 encoder returning normalised patch tokens of selected blocks.

    Args:
        embed_dim: Token width C (384 / 768 / 1024 for S / B / L).
        depth: Number of blocks.
        num_heads: Attention heads (head width is 64 for all published sizes).
        mlp_ratio: MLP hidden width relative to ``embed_dim``.
    """

    def __init__(self, embed_dim: int, depth: int, num_heads: int, mlp_ratio: float = 4.0) -> None:
        super().__init__()
        self.embed_dim = embed_dim
        self.patch_embed = PatchEmbed(embed_dim)
        self.cls_token = nn.Parameter(torch.empty(1, 1, embed_dim))
        self.pos_embed = nn.Parameter(torch.empty(1, 1 + PRETRAIN_GRID**2, embed_dim))
        # Only used for masked-token pre-training; kept so the official checkpoint loads strictly.
        self.mask_token = nn.Parameter(torch.zeros(1, embed_dim))
        self.blocks = nn.ModuleList(Block(embed_dim, num_heads, mlp_ratio) for _ in range(depth))
        self.norm = nn.LayerNorm(embed_dim, eps=1e-6)
        self.reset_parameters()

    def reset_parameters(self) -> None:
        """Random initialisation in the style of ViT training recipes (weights are usually loaded)."""
        nn.init.trunc_normal_(self.pos_embed, std=0.02)
        nn.init.trunc_normal_(self.cls_token, std=0.02)
        nn.init.zeros_(self.mask_token)
        for module in self.blocks.modules():
            if isinstance(module, nn.Linear):
                nn.init.trunc_normal_(module.weight, std=0.02)
                nn.init.zeros_(module.bias)

    def prepare_tokens(self, x: torch.Tensor) -> torch.Tensor:
        """Embed patches, prepend the class token and add position embeddings.

        Args:
            x: Images ``[B, 3, 14*h_p, 14*w_p]``.

        Returns:
            Tokens ``[B, 1 + h_p*w_p, C]``.
        """
        h, w = x.shape[-2:]
        if h % PATCH_SIZE or w % PATCH_SIZE:
            raise ValueError(f"image size {h}x{w} must be a multiple of {PATCH_SIZE}")
        tokens = self.patch_embed(x)
        tokens = torch.cat([self.cls_token.expand(x.shape[0], -1, -1), tokens], dim=1)
        return tokens + interpolate_pos_embed(self.pos_embed, h // PATCH_SIZE, w // PATCH_SIZE)

    def get_intermediate_layers(self, x: torch.Tensor, indices: list[int]) -> list[torch.Tensor]:
        """Run the blocks and return the final-norm'd patch tokens after each block in ``indices``.

        The residual stream after each selected block goes through the shared final LayerNorm
        (with the class token present, which does not matter for a per-token norm) and the class
        token is then dropped.

        Args:
            x: Images ``[B, 3, 14*h_p, 14*w_p]``.
            indices: 0-based block indices, e.g. ``[2, 5, 8, 11]``.

        Returns:
            One tensor ``[B, h_p*w_p, C]`` per index, in the order of ``indices``.
        """
        wanted = set(indices)
        if not wanted or max(wanted) >= len(self.blocks) or min(wanted) < 0:
            raise ValueError(f"block indices {indices} out of range for {len(self.blocks)} blocks")
        tokens = self.prepare_tokens(x)
        taken = {}
        for i, block in enumerate(self.blocks[: max(wanted) + 1]):
            tokens = block(tokens)
            if i in wanted:
                taken[i] = self.norm(tokens)[:, 1:]
        return [taken[i] for i in indices]
