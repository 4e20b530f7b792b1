"""The optimiser's helpers of the :class:`~monomvsnet.training.trainer.Trainer`: the learning-rate schedule
and the gradients packed into one buffer."""

from __future__ import annotations

import bisect
from collections.abc import Callable, Sequence

import torch


def pack_gradients(params: Sequence[torch.Tensor]) -> bool:
    """Move the parameters' gradients into one flat buffer per device and dtype, values kept.

    Autograd allocates each gradient in the backward, among that step's activations. The few hundred
    small gradients then live on through the next step and split the freed heap into pieces that its
    large activations do not fit, so the heap grows past what one step needs. In one block, and zeroed in
    place from then on (``zero_grad(set_to_none=False)``), they leave the heap whole. The steps stay the
    same bit for bit: the backward adds each gradient to a zeroed one (``0 + g == g``). A gradient of a
    layout other than the parameter's contiguous one stays where it is.

    Returns:
        Whether any gradient was moved (False before the first backward).
    """
    groups: dict[tuple, list[torch.Tensor]] = {}
    for p in params:
        if p.grad is not None and p.grad.is_contiguous() and p.is_contiguous() and not p.grad.is_sparse:
            groups.setdefault((p.grad.device, p.grad.dtype), []).append(p)
    for (device, dtype), members in groups.items():
        flat = torch.empty(sum(p.numel() for p in members), device=device, dtype=dtype)
        offset = 0
        for p in members:
            view = flat[offset : offset + p.numel()].view_as(p)
            view.copy_(p.grad)
            p.grad = view
            offset += p.numel()
    return bool(groups)


def warmup_multistep(
    steps_per_epoch: int, milestones: Sequence[int], gamma: float, warmup_iters: int, warmup_factor: float
) -> Callable[[int], float]:
    """LR factor of iteration ``it`` (the authors' WarmupMultiStepLR, stepped every iteration): linear
    warm-up from ``warmup_factor`` to 1 over ``warmup_iters`` iterations, times ``gamma`` per milestone
    epoch reached (``it >= epoch x steps``)."""
    steps = [m * steps_per_epoch for m in milestones]

    def factor(it: int) -> float:
        alpha = it / warmup_iters if it < warmup_iters else 1.0
        return (warmup_factor * (1.0 - alpha) + alpha) * gamma ** bisect.bisect_right(steps, it)

    return factor
