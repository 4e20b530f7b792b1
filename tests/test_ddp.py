"""Two-process DDP training on the CPU (gloo) through torchrun, against a single-process reference.

The test launches ``python -m torch.distributed.run --standalone --nproc_per_node=2 tests/test_ddp.py``;
run as a script, this file is the worker: it trains with the project's Trainer and writes which samples
its rank loaded and its per-step records.
"""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from helpers import cpu_run_overrides
from torch.optim.lr_scheduler import LambdaLR
from torch.utils.data import Dataset, default_collate

from monomvsnet.eval.metrics import mvs_metrics
from monomvsnet.models.checkpoint import build_model
from monomvsnet.models.weights import load_torch_file
from monomvsnet.training.config import check_run_config, load_run_config
from monomvsnet.training.losses import MonoMVSLoss
from monomvsnet.training.run import build_datasets
from monomvsnet.training.trainer import MODEL_INPUTS, Trainer, warmup_multistep
from monomvsnet.utils.distributed import STREAM_LOSS, derive_seed, init_distributed

pytestmark = pytest.mark.slow  # end to end; `pytest -m 'not slow'` skips it

REPO = Path(__file__).resolve().parents[1]
WORLD = 2
STEPS = 3  # 4 samples / 2 ranks / batch 1 = 2 steps per epoch: steps 1-2, validation, step 3 in epoch 2


def ddp_argv(scene: Path, run_dir: Path) -> list[str]:
    extra = ("log.summary_every=1", "log.image_every=0", "compute.device=cpu", "train.epochs=2")
    return cpu_run_overrides(scene, run_dir, *extra, f"train.max_steps={STEPS}")


class Recorder(Dataset):
    """A dataset that remembers which indices this process loaded."""

    def __init__(self, inner) -> None:
        self.inner, self.indices = inner, []

    def set_epoch(self, epoch: int) -> None:
        self.inner.set_epoch(epoch)

    def __len__(self) -> int:
        return len(self.inner)

    def __getitem__(self, index: int) -> dict:
        self.indices.append(int(index))
        return self.inner[index]


def worker(out_dir: str, argv: list[str]) -> None:
    """One torchrun process: the wiring of ``trainer.build_trainer`` around a recording train set."""
    cfg = load_run_config(None, argv)
    check_run_config(cfg)
    dist = init_distributed(cfg.compute.device)
    train_set, val_set = build_datasets(cfg)
    seen = Recorder(train_set)
    loss = MonoMVSLoss(cfg.loss, generator=torch.Generator())
    trainer = Trainer(
        cfg,
        build_model(cfg.model, cfg.weights, seed=cfg.train.seed),
        loss,
        seen,
        val_set,
        mvs_metrics,
        None,
        MODEL_INPUTS,
        dist,
    )
    trainer.fit()
    trainer.close()
    record = {"indices": seen.indices, "history": trainer.history, "world": dist.world_size}
    Path(out_dir, f"rank{dist.rank}.json").write_text(json.dumps(record))
    torch.distributed.destroy_process_group()


def reference(cfg, train_set, indices: list[list[int]], steps_per_epoch: int, world: int = WORLD):
    """One process, one thread, reproducing DDP: per step each rank's batch is forwarded on its own (so
    BatchNorm sees the same per-rank batch statistics), the gradients of loss / world are summed (DDP's
    average), and the BN running statistics kept are rank 0's (DDP broadcasts rank 0's buffers)."""
    t = cfg.train
    model = build_model(cfg.model, cfg.weights, seed=cfg.train.seed).train()
    params = model.trainable_parameters()
    opt = torch.optim.Adam(params, t.lr, betas=t.betas, weight_decay=t.weight_decay)
    factor = warmup_multistep(steps_per_epoch, t.milestones, t.lr_gamma, t.warmup_iters, t.warmup_factor)
    sched = LambdaLR(opt, factor)
    gens = [torch.Generator().manual_seed(derive_seed(t.seed, r, STREAM_LOSS)) for r in range(world)]
    losses = [MonoMVSLoss(cfg.loss, g) for g in gens]
    totals = []
    for step in range(STEPS):
        train_set.set_epoch(step // steps_per_epoch)
        opt.zero_grad(set_to_none=True)
        kept = {n: b.clone() for n, b in model.named_buffers()}
        for rank in reversed(range(world)):  # rank 0 last: its BN statistics stay
            batch = default_collate([train_set[i] for i in indices[rank][step : step + 1]])
            pred = model(**{k: batch[k] for k in MODEL_INPUTS})
            out = losses[rank](pred, batch)
            (out["total"] / world).backward()
            if rank:
                for n, b in model.named_buffers():
                    b.copy_(kept[n])
            else:
                totals.append(out["total"].item())
        opt.step()
        sched.step()
    return model, totals


@pytest.fixture(scope="module")
def scene(synthetic_scene):
    root = synthetic_scene(seed=0, num_views=4, width=64, height=64, layouts=("dtu_training",), lights=1)
    return root / "dtu_training"


def test_two_process_gloo_equals_single_process_reference(scene, tmp_path):
    """torchrun --nproc_per_node=2 (gloo) trains 3 steps: the two ranks load disjoint samples covering
    each epoch, and rank 0's losses and the saved weights equal a single process that forwards the same
    per-rank batches and averages their gradients (measured difference 0; tolerance 1e-6), but not one
    that trains on rank 0's batches alone."""
    run_dir, out = tmp_path / "run", tmp_path / "out"
    out.mkdir()
    argv = ddp_argv(scene, run_dir)
    env = {**os.environ, "PYTHONPATH": f"{REPO}{os.pathsep}{os.environ.get('PYTHONPATH', '')}"}
    env["OMP_NUM_THREADS"] = "1"
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", f"--nproc_per_node={WORLD}"]
    proc = subprocess.run(
        [*cmd, __file__, str(out), *argv], cwd=REPO, env=env, capture_output=True, text=True, timeout=300
    )
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-6000:]
    ranks = [json.loads((out / f"rank{r}.json").read_text()) for r in range(WORLD)]
    assert all(r["world"] == WORLD for r in ranks)
    indices = [r["indices"] for r in ranks]

    # Different samples: per epoch (2 steps) the ranks' indices are disjoint and cover the 4 samples.
    for epoch in range(2):
        batches = [set(ix[2 * epoch : 2 * epoch + 2]) for ix in indices]
        assert not batches[0] & batches[1]
        if epoch == 0:
            assert batches[0] | batches[1] == {0, 1, 2, 3}

    cfg = load_run_config(None, argv)
    train_set, _ = build_datasets(cfg)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # as the torchrun workers
    try:
        model, totals = reference(cfg, train_set, indices, steps_per_epoch=2)
        alone, _ = reference(cfg, train_set, indices, steps_per_epoch=2, world=1)  # control: rank 0 only
    finally:
        torch.set_num_threads(threads)
    assert [r["total"] for r in ranks[0]["history"]] == pytest.approx(totals, rel=1e-6, abs=0)

    saved = load_torch_file(run_dir / "checkpoints" / f"step_{STEPS:08d}.pt")
    assert saved["world_size"] == WORLD and len(saved["rng"]) == WORLD
    ours = model.state_dict()
    worst = max((saved["model"][k].double() - v.double()).abs().max().item() for k, v in ours.items())
    for key, value in ours.items():
        torch.testing.assert_close(saved["model"][key], value, rtol=1e-6, atol=1e-6, msg=key)
    # The comparison has teeth: without rank 1's gradients the weights are clearly different.
    control = max((saved["model"][k] - v).abs().max().item() for k, v in alone.state_dict().items())
    print(f"DDP vs reference: max |difference| {worst:.3g} over {len(ours)} tensors (control {control:.3g})")
    assert control > 1e-4


if __name__ == "__main__":
    worker(sys.argv[1], sys.argv[2:])
