"""Process group, per-rank random streams and the resumable data order of the trainer.

Launch with torchrun: it sets ``WORLD_SIZE``, ``RANK`` and ``LOCAL_RANK``; :func:`init_distributed`
joins the group (NCCL on GPU, gloo on CPU). A plain ``python train.py`` is a world of one.

Randomness is split into independent streams, each seeded from ``(seed, rank, stream)`` by
:func:`derive_seed`, and every state is captured by :func:`capture_rng_state` so that a resumed run
continues the same streams.
"""

from __future__ import annotations

import itertools
import logging
import os
import random
from dataclasses import dataclass, field

import numpy as np
import torch
import torch.distributed as tdist
from torch.utils.data import Dataset, DistributedSampler, Sampler

STREAM_GLOBAL, STREAM_LOSS, STREAM_LOADER, STREAM_VAL = range(4)


def derive_seed(seed: int, rank: int, stream: int) -> int:
    """A 32-bit seed for random stream ``stream`` of process ``rank``, independent of the others."""
    return int(np.random.SeedSequence([seed, rank, stream]).generate_state(1)[0])


@dataclass
class DistInfo:
    """Where this process runs: rank, world size and device (a single CPU process by default)."""

    rank: int = 0
    local_rank: int = 0
    world_size: int = 1
    device: torch.device = field(default_factory=lambda: torch.device("cpu"))

    @property
    def enabled(self) -> bool:
        return self.world_size > 1

    @property
    def is_main(self) -> bool:
        return self.rank == 0


def init_distributed(device: str = "auto") -> DistInfo:
    """Join the process group that torchrun describes in the environment.

    Args:
        device: "auto" (CUDA when available), "cuda" or "cpu".

    Only rank 0 logs below ERROR afterwards (the ``monomvsnet`` loggers of other ranks are raised).
    """
    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank, local = int(os.environ.get("RANK", "0")), int(os.environ.get("LOCAL_RANK", "0"))
    cuda = device == "cuda" or (device == "auto" and torch.cuda.is_available())
    if cuda:
        torch.cuda.set_device(local)
    info = DistInfo(rank, local, world, torch.device("cuda", local) if cuda else torch.device("cpu"))
    if info.enabled and not tdist.is_initialized():
        tdist.init_process_group("nccl" if cuda else "gloo", init_method="env://")
    if not info.is_main:
        logging.getLogger("monomvsnet").setLevel(logging.ERROR)
    return info


def mean_over_ranks(values: dict[str, torch.Tensor], dist: DistInfo) -> dict[str, float]:
    """Scalar tensors averaged over the ranks (a collective call under DDP)."""
    stacked = torch.stack([v.detach().float().reshape(()) for v in values.values()])
    if dist.enabled:
        tdist.all_reduce(stacked)
        stacked = stacked / dist.world_size
    return dict(zip(values, stacked.tolist()))


def gather_objects(obj, dist: DistInfo) -> list:
    """``[obj of rank 0, obj of rank 1, ...]`` on every rank (a collective call under DDP)."""
    if not dist.enabled:
        return [obj]
    out = [None] * dist.world_size
    tdist.all_gather_object(out, obj)
    return out


class ShardSampler(Sampler[int]):
    """This rank's share of the epoch's seeded permutation (DistributedSampler's), from ``start`` on.

    The permutation depends on (seed, epoch) only, so a resumed run skips the indices already
    trained on without loading them.
    """

    def __init__(self, dataset: Dataset, world_size: int, rank: int, seed: int) -> None:
        self.inner = DistributedSampler(dataset, world_size, rank, shuffle=True, seed=seed, drop_last=False)
        self.start = 0

    def set_epoch(self, epoch: int, start: int = 0) -> None:
        self.inner.set_epoch(epoch)
        self.start = start

    def __iter__(self):
        return itertools.islice(iter(self.inner), self.start, None)

    def __len__(self) -> int:
        return len(self.inner) - self.start


def seed_process(seed: int, rank: int, generators: dict[str, tuple[torch.Generator, int]]) -> None:
    """Seed the global torch/NumPy/Python RNGs and each ``{name: (generator, stream)}`` of this rank."""
    s = derive_seed(seed, rank, STREAM_GLOBAL)
    torch.manual_seed(s)
    np.random.seed(s)
    random.seed(s)
    for gen, stream in generators.values():
        gen.manual_seed(derive_seed(seed, rank, stream))


def capture_rng_state(generators: dict[str, torch.Generator], device: torch.device) -> dict:
    """Global torch (and CUDA), NumPy and Python RNG states plus the named generators', in types that
    ``torch.load(weights_only=True)`` reads back."""
    _, keys, pos, has_gauss, cached = np.random.get_state()
    state = {
        "torch": torch.get_rng_state(),
        "numpy": {"keys": torch.from_numpy(keys.astype(np.int64)), "pos": pos, "gauss": [has_gauss, cached]},
        "python": random.getstate(),
        "generators": {name: gen.get_state() for name, gen in generators.items()},
    }
    if device.type == "cuda":
        state["cuda"] = torch.cuda.get_rng_state(device)
    return state


def restore_rng_state(state: dict, generators: dict[str, torch.Generator], device: torch.device) -> None:
    """Inverse of :func:`capture_rng_state`."""
    torch.set_rng_state(state["torch"])
    n = state["numpy"]
    np.random.set_state(("MT19937", n["keys"].numpy().astype(np.uint32), n["pos"], *n["gauss"]))
    random.setstate(state["python"])
    for name, gen in generators.items():
        gen.set_state(state["generators"][name])
    if "cuda" in state and device.type == "cuda":
        torch.cuda.set_rng_state(state["cuda"], device)
