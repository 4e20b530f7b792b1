"""Small tensor operations with a faster CPU form than the stock one, same results."""

from __future__ import annotations

import torch

from .tracing import is_exporting


def argmin_dim1(x: torch.Tensor, keepdim: bool = False) -> torch.Tensor:
    """``x.argmin(dim=1, keepdim=keepdim)``, the same indices, including ties and NaN.

    PyTorch's CPU argmin over dim 1 of a ``[B, D, H, W]`` volume (D = 4 or 8 hypotheses, a strided
    reduction) took 9.3 ms for ``[1, 4, 192, 256]`` on 2 cores, 2 threads (slower than on 1 thread); this
    form, D - 1 elementwise passes over ``[B, H, W]`` maps, 1.0 ms. As ``argmin``: the first
    minimum wins a tie, and the first NaN wins over any number. While exporting (and off the CPU) it is
    ``argmin`` itself.
    """
    if x.device.type != "cpu" or is_exporting() or x.dim() < 2 or x.shape[1] < 2:
        return x.argmin(dim=1, keepdim=keepdim)
    best = x[:, 0]
    index = torch.zeros_like(best, dtype=torch.long)
    for d in range(1, x.shape[1]):
        cand = x[:, d]
        take = ((cand < best) | torch.isnan(cand)) & ~torch.isnan(best)  # a NaN best is never replaced
        best = torch.where(take, cand, best)
        index.masked_fill_(take, d)
    return index.unsqueeze(1) if keepdim else index
