"""The one GPU run (scripts/gpu_check.sh calls this): every GPU measurement and check in one process tree,
one JSON, one table.

    python scripts/gpu_check.py --out OUT_DIR [--device cuda] [--tiny] [--only inference,training,...]

Items (each a key of OUT_DIR/gpu_check.json; a failing item records its error and the others still run):

- ``inference``: 1152x832, 5 views, fp32 / bf16 / fp16 autocast: seconds per view (synchronised; median
  of the timed runs), peak allocated memory per view (CUDA allocator, reset before each dtype), and the
  largest stage probability and median depth difference to the fp32 run on the same inputs.
- ``training``: 640x512 training images, 5 views, batch 4, fp32 / bf16 autocast / fp16 with GradScaler,
  20 ``Trainer.train_step`` calls on one fixed batch of the synthetic scene: median seconds per step
  (after the first), peak memory, the loss at the first and the last steps, whether it fell and stayed finite.
- ``ddp``: ``torchrun --nproc_per_node=1 train.py`` for 2 steps (NCCL on CUDA, gloo on the CPU).
- ``test_and_fusion``: test.py with ``compute.device=DEVICE compute.autocast=bf16`` on the synthetic scene,
  then fusion.py on its outputs on DEVICE and on the CPU; the points must agree (docs/gpu.md, tolerance).
- ``tnt``: the Tanks-and-Temples setting, 1920x1024, 21 views, bf16, with the model of each preset
  (configs/tnt_intermediate.yaml, configs/tnt_advanced.yaml): seconds and peak memory per view.
- ``tests``: ``pytest tests/test_gpu.py`` (its tests skip without CUDA; on CUDA a skip fails the item).

A "view" is one reference view: one forward over it and its source views gives its depth map.

``--tiny`` (what ``DEVICE=cpu bash scripts/gpu_check.sh`` uses, and tests/test_gpu_check.py runs) shrinks
every size so the logic runs on a CPU in one to two minutes; on the CPU autocast runs as CPU autocast
for inference and the trainer falls back to float32 (as train.py does), so only the plumbing is checked.
Random weights throughout (the cost does not depend on them).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time
import traceback
from contextlib import nullcontext
from pathlib import Path

import torch

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "scripts"))
from benchmark import dtu_like_inputs  # noqa: E402

from monomvsnet import ModelConfig, MonoMVSNet  # noqa: E402
from monomvsnet.utils.atomic import atomic_write_json  # noqa: E402
from monomvsnet.utils.malloc import peak_memory_gb  # noqa: E402

ITEMS = ("inference", "training", "ddp", "test_and_fusion", "tnt", "tests")
DTYPES = {"fp32": None, "bf16": torch.bfloat16, "fp16": torch.float16}
# Full sizes (the issue's) and the dry run's.
SIZES = {
    "full": {
        "infer": (1152, 832, 5, 5),  # W, H, views, timed runs
        "train": (640, 512, 5, 4, 20),  # W, H, views, batch, steps
        "scene": (320, 256, 8),  # test.py/fusion scene: W, H, views
        "tnt": (1920, 1024, 21, 3),
        "warmup": 1,  # untimed forwards before the timed ones (cuDNN autotuning, allocator growth)
        "tiny": False,
    },
    "tiny": {
        "infer": (64, 64, 2, 1),
        "train": (64, 64, 2, 1, 2),
        "scene": (64, 64, 3),
        "tnt": (64, 64, 3, 1),
        "warmup": 0,
        "tiny": True,
    },
}
# Fused points of DEVICE and the CPU (docs/gpu.md): counts within 0.1 % + 3 points per view (a threshold met
# at float rounding flips a pixel), and every DEVICE point within 1e-4 of the scene extent of a CPU point.
FUSION_COUNT_RTOL, FUSION_COUNT_PER_VIEW, FUSION_DIST_RTOL = 1e-3, 3, 1e-4
# The targets (docs/gpu.md): 1152x832, 5 views, bf16 per view (the paper's Table 7: 0.25 s, 2.01 GB
# on its GPU), and the Tanks-and-Temples setting within 8 GB. Reported, not judged: a miss does not fail.
TARGET_BF16_SECONDS, TARGET_BF16_GB, TARGET_TNT_GB = 0.12, 1.0, 8.0
# Random weights give depth maps that the DTU thresholds reject entirely (no PLY); this relaxed fixed-
# threshold rule still checks geometric consistency: the device's reprojection decides what survives.
FUSION_RULE = ["scenes={}", "method=normal", "normal.conf=0", "normal.min_views=1", "normal.dist=2"]
FUSION_RULE += ["normal.rel=0.02"]


def sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def reset_peak(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.empty_cache()
        torch.cuda.reset_peak_memory_stats(device)


def autocast(device: torch.device, dtype: torch.dtype | None):
    return torch.autocast(device.type, dtype=dtype) if dtype is not None else nullcontext()


def run(cmd: list[str], log: Path, env: dict | None = None) -> tuple[int, float]:
    """Run a child process from the repository root, output to ``log``; its exit status and seconds."""
    start = time.perf_counter()
    with open(log, "w") as f:
        rc = subprocess.run(cmd, cwd=REPO, stdout=f, stderr=subprocess.STDOUT, env=env).returncode
    return rc, round(time.perf_counter() - start, 2)


def tail(log: Path, lines: int = 15) -> str:
    return "\n".join(log.read_text(errors="replace").splitlines()[-lines:])


# ------------------------------------------------------------------------------------------ inference


def time_inference(
    model: MonoMVSNet, inputs, device: torch.device, dtype, runs: int, warmup: int
) -> tuple[dict, dict]:
    """Seconds per view (synchronised) and the peak memory of ``runs`` forwards; the last output."""
    reset_peak(device)
    times = []
    with torch.inference_mode(), autocast(device, dtype):
        for i in range(warmup + runs):
            sync(device)
            start = time.perf_counter()
            out = model(*inputs)
            sync(device)
            if i >= warmup:
                times.append(time.perf_counter() - start)
    peak, kind = peak_memory_gb(device)
    return {
        "seconds_per_view": round(statistics.median(times), 4),
        "seconds_per_view_min": round(min(times), 4),
        "runs": runs,
        "peak_memory_gb": round(peak, 3),
        "peak_memory_kind": kind,
    }, out


def check_inference(device: torch.device, sizes: dict, out_dir: Path) -> dict:
    W, H, V, runs = sizes["infer"]
    torch.manual_seed(0)
    model = MonoMVSNet().eval().to(device)
    inputs = dtu_like_inputs(1, V, H, W, device)
    result, outputs = {"size": f"{W}x{H}", "views": V}, {}
    for name, dtype in DTYPES.items():
        result[name], outputs[name] = time_inference(model, inputs, device, dtype, runs, sizes["warmup"])
    ref = outputs["fp32"]
    span = float(inputs[3][0, 1] - inputs[3][0, 0])
    for name in ("bf16", "fp16"):
        out = outputs[name]
        prob = [
            float((a["prob_volume"].float() - b["prob_volume"]).abs().max())
            for a, b in zip(out["stages"], ref["stages"])
        ]
        depth = (out["depth"].float() - ref["depth"]).abs()
        result[name].update(
            finite=bool(torch.isfinite(out["depth"].float()).all()),
            prob_diff_vs_fp32_max_per_stage=[round(p, 6) for p in prob],
            depth_diff_vs_fp32_median=round(float(depth.median()), 4),
            depth_diff_vs_fp32_over_1pct_of_range=round(float((depth > 0.01 * span).float().mean()), 4),
        )
    if device.type == "cuda" and not sizes["tiny"]:
        bf16 = result["bf16"]
        bf16["meets_target"] = bf16["seconds_per_view"] <= TARGET_BF16_SECONDS and (
            bf16["peak_memory_gb"] <= TARGET_BF16_GB
        )
    return result


def preset_model(name: str) -> ModelConfig:
    """The ModelConfig of a shipped test preset (``configs/NAME.yaml``'s ``model`` section)."""
    import yaml

    model = yaml.safe_load((REPO / "configs" / f"{name}.yaml").read_text()).get("model") or {}
    return ModelConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in model.items()})


def check_tnt(device: torch.device, sizes: dict, out_dir: Path) -> dict:
    """Both Tanks-and-Temples presets (intermediate 8-8-4-4, advanced 16-8-4-4 hypotheses) in bf16."""
    W, H, V, runs = sizes["tnt"]
    inputs = dtu_like_inputs(1, V, H, W, device)
    result: dict = {"size": f"{W}x{H}", "views": V, "dtype": "bf16"}
    for preset in ("tnt_intermediate", "tnt_advanced"):
        torch.manual_seed(0)
        model = MonoMVSNet(preset_model(preset)).eval().to(device)
        timing, out = time_inference(model, inputs, device, torch.bfloat16, runs, sizes["warmup"])
        result[preset] = {**timing, "finite": bool(torch.isfinite(out["depth"].float()).all())}
        if device.type == "cuda" and not sizes["tiny"]:
            result[preset]["fits_target"] = timing["peak_memory_gb"] <= TARGET_TNT_GB
        del model, out
    return result


# ------------------------------------------------------------------------------------------ training


def render(out: Path, W: int, H: int, views: int, layouts: str, lights: int | None = None) -> Path:
    cmd = [sys.executable, "-m", "monomvsnet.synthetic", "--out", str(out), "--seed", "0"]
    cmd += ["--views", str(views), "--size", f"{W}x{H}", "--layouts", layouts]
    if lights is not None:
        cmd += ["--lights", str(lights)]
    rc, _ = run(cmd, out.parent / f"{out.name}.log")
    if rc:
        raise RuntimeError(f"rendering the synthetic scene failed:\n{tail(out.parent / f'{out.name}.log')}")
    return out


def train_overrides(
    scene: Path, run_dir: Path, device: torch.device, views: int, batch: int, amp: str
) -> list[str]:
    return [
        f"data.train={{name: dtu_train, root: '{scene / 'dtu_training'}', scans: [scan1], "
        f"num_views: {views}, lights: [0], mode: val}}",
        "data.val={mode: val}",
        "data.num_workers=0",
        f"log.run_dir='{run_dir}'",
        "log.progress=false",
        "log.summary_every=1000",
        "log.image_every=0",
        "weights.random=true",
        f"train.batch_size={batch}",
        "train.warmup_iters=0",
        "train.lr=3e-3",
        f"compute.device={device.type}",
        f"compute.autocast={amp}",
    ]


def check_training(device: torch.device, sizes: dict, out_dir: Path) -> dict:
    from torch.utils.data import default_collate

    from monomvsnet.models.checkpoint import build_model
    from monomvsnet.training.config import load_run_config
    from monomvsnet.training.losses import MonoMVSLoss
    from monomvsnet.training.run import build_datasets
    from monomvsnet.training.trainer import Trainer
    from monomvsnet.utils.distributed import DistInfo

    W, H, V, B, steps = sizes["train"]
    scene = render(out_dir / "train_scene", W, H, max(V + 1, B + 2), "dtu_training", lights=1)
    result: dict = {"views": V, "batch": B, "steps": steps}
    for amp in ("none", "bf16", "fp16"):
        cfg = load_run_config(None, train_overrides(scene, out_dir / f"train_{amp}", device, V, B, amp))
        train_set, _ = build_datasets(cfg)
        batch = default_collate([train_set[i] for i in range(B)])
        model = build_model(cfg.model, cfg.weights, seed=cfg.train.seed).set_runtime(cfg.compute)
        trainer = Trainer(
            cfg,
            model,
            MonoMVSLoss(cfg.loss, torch.Generator(device=device)),
            train_set,
            dist=DistInfo(device=device),
        )
        reset_peak(device)
        losses, times = [], []
        for _ in range(steps):
            sync(device)
            start = time.perf_counter()
            record = trainer.train_step(batch)
            sync(device)
            times.append(time.perf_counter() - start)
            losses.append(record["total"])
        peak, kind = peak_memory_gb(device)
        trainer.close()
        finite = all(torch.isfinite(torch.tensor(losses)).tolist())
        last = statistics.mean(losses[-3:])
        result["fp32" if amp == "none" else amp] = {
            "image_size": f"{batch['images'].shape[-1]}x{batch['images'].shape[-2]}",
            "autocast_effective": str(trainer.amp_dtype).replace("torch.", "")
            if trainer.amp_dtype
            else "none",
            "grad_scaler": trainer.scaler.is_enabled(),
            "seconds_per_step": round(statistics.median(times[1:] or times), 4),
            "peak_memory_gb": round(peak, 3),
            "peak_memory_kind": kind,
            "loss_first": round(losses[0], 4),
            "loss_last3_mean": round(last, 4),
            "loss_fell": bool(finite and last < losses[0]),
            "finite": finite,
        }
        del trainer, model
    result["_scene"] = str(scene)
    return result


def check_ddp(device: torch.device, sizes: dict, out_dir: Path) -> dict:
    W, H, V, _, _ = sizes["train"]
    scene = out_dir / "train_scene"
    if not (scene / "dtu_training").is_dir():
        render(scene, W, H, V + 1, "dtu_training", lights=1)
    run_dir = out_dir / "ddp_run"
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node=1", "train.py"]
    cmd += train_overrides(scene, run_dir, device, V, 1, "bf16" if device.type == "cuda" else "none")
    cmd += ["train.max_steps=2"]
    env = {**os.environ, "OMP_NUM_THREADS": os.environ.get("OMP_NUM_THREADS", "1")}
    rc, seconds = run(cmd, out_dir / "ddp.log", env)
    from monomvsnet.training.checkpoints import list_checkpoints

    checkpoints = [p.name for p in list_checkpoints(run_dir)] if run_dir.is_dir() else []
    result = {
        "backend": "nccl" if device.type == "cuda" else "gloo",
        "returncode": rc,
        "seconds": seconds,
        "checkpoints": checkpoints,
    }
    if rc:
        result["log_tail"] = tail(out_dir / "ddp.log")
    result["ok"] = rc == 0 and bool(checkpoints)
    return result


# ------------------------------------------------------------------------------------------ test.py + fusion


def compare_points(a, b) -> float:
    """The largest distance from a point of ``b`` to its nearest point of ``a`` (a k-d tree on the host)."""
    from scipy.spatial import cKDTree

    return float(cKDTree(a).query(b, k=1)[0].max())


def check_test_and_fusion(device: torch.device, sizes: dict, out_dir: Path) -> dict:
    from monomvsnet.data.ply import read_ply_points

    W, H, V = sizes["scene"]
    scene = render(out_dir / "test_scene", W, H, V, "generic")
    infer_dir = out_dir / "test_out"
    cmd = [
        sys.executable,
        "test.py",
        "--config",
        "configs/generic_test.yaml",
        f"dataset.root={scene / 'generic'}",
    ]
    cmd += [f"output_dir={infer_dir}", "weights.random=true", "num_workers=0", "overwrite=true"]
    cmd += [f"compute.device={device.type}", "compute.autocast=bf16"]
    rc, seconds = run(cmd, out_dir / "test.log")
    result: dict = {"scene": f"{W}x{H}, {V} views", "test_returncode": rc, "test_seconds": seconds}
    if rc:
        result.update(ok=False, log_tail=tail(out_dir / "test.log"))
        return result
    timing = json.loads((infer_dir / "timing.json").read_text())
    spv = timing.get("seconds_per_view")
    result.update(
        test_seconds_per_view=spv if spv is None else round(spv, 4), test_autocast=timing.get("autocast")
    )
    points = {}
    for name in dict.fromkeys((device.type, "cpu")):
        fused = out_dir / f"fused_{name}"
        cmd = [sys.executable, "fusion.py", "--input", str(infer_dir), f"output={fused}", f"device={name}"]
        cmd += ["ply_name='{scan}.ply'", *FUSION_RULE]
        rc, seconds = run(cmd, out_dir / f"fusion_{name}.log")
        result[f"fusion_{name}_returncode"], result[f"fusion_{name}_seconds"] = rc, seconds
        if rc:
            result.update(ok=False, log_tail=tail(out_dir / f"fusion_{name}.log"))
            return result
        points[name] = read_ply_points(fused / "generic.ply")
    cpu, dev = points["cpu"], points[device.type]
    extent = float(abs(cpu.max(0) - cpu.min(0)).max()) if len(cpu) else 1.0
    count_ok = abs(len(cpu) - len(dev)) <= FUSION_COUNT_RTOL * len(cpu) + FUSION_COUNT_PER_VIEW * V
    dist = compare_points(cpu, dev) / extent if len(cpu) and len(dev) else 0.0
    result.update(
        points_cpu=len(cpu),
        points_device=len(dev),
        max_nn_distance_per_extent=dist,
        ok=bool(count_ok and dist <= FUSION_DIST_RTOL and len(cpu) > 0),
    )
    return result


def check_tests(device: torch.device, sizes: dict, out_dir: Path) -> dict:
    """``pytest tests/test_gpu.py``; on CUDA every test must run (a skip there means CUDA went unseen)."""
    import xml.etree.ElementTree as ET

    log, junit = out_dir / "test_gpu.log", out_dir / "test_gpu.xml"
    cmd = [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", f"--junitxml={junit}"]
    rc, seconds = run(cmd + ["tests/test_gpu.py"], log)
    result: dict = {"returncode": rc, "seconds": seconds, "summary": tail(log, 1).strip("= ")}
    if junit.is_file():
        suite = ET.parse(junit).getroot()
        suite = suite if suite.tag == "testsuite" else suite.find("testsuite")
        counts = {k: int(suite.get(k, 0)) for k in ("tests", "failures", "errors", "skipped")}
        result.update(counts)
        ran = counts["tests"] - counts["skipped"]
        result["ok"] = rc == 0 and counts["tests"] > 0 and (device.type != "cuda" or ran == counts["tests"])
    else:
        result["ok"] = False
    if not result["ok"]:
        result["log_tail"] = tail(log)
    return result


CHECKS = {
    "inference": check_inference,
    "training": check_training,
    "ddp": check_ddp,
    "test_and_fusion": check_test_and_fusion,
    "tnt": check_tnt,
    "tests": check_tests,
}


# ------------------------------------------------------------------------------------------ report


def table(result: dict) -> str:
    """One table of the headline figures (the JSON has everything)."""
    rows = [("item", "setting", "s/view or s/step", "peak GB", "check")]

    def ok(item: dict) -> str:
        return "ok" if item.get("ok") else "FAIL: " + (item.get("error") or "see JSON").splitlines()[-1][:60]

    inf = result["inference"]
    for name in DTYPES:
        row = inf.get(name) or {}
        diff = row.get("prob_diff_vs_fp32_max_per_stage")
        note = ok(inf) if diff is None else f"{ok(inf)}; prob diff {max(diff):.4f}"
        if name == "bf16" and "meets_target" in row:
            met = "met" if row["meets_target"] else "MISSED"
            note += f"; target {TARGET_BF16_SECONDS} s, {TARGET_BF16_GB} GB {met}"
        rows.append(
            (
                "inference",
                f"{inf.get('size')} x{inf.get('views')} {name}",
                row.get("seconds_per_view"),
                row.get("peak_memory_gb"),
                note,
            )
        )
    tr = result["training"]
    for name in DTYPES:
        row = tr.get(name) or {}
        note = f"{ok(tr)}; loss {row.get('loss_first')} -> {row.get('loss_last3_mean')}"
        setting = f"{row.get('image_size')} x{tr.get('views')} b{tr.get('batch')} {name}"
        rows.append(("training", setting, row.get("seconds_per_step"), row.get("peak_memory_gb"), note))
    ddp = result["ddp"]
    rows.append(("torchrun", f"1 process, {ddp.get('backend')}, 2 steps", ddp.get("seconds"), "", ok(ddp)))
    tf = result["test_and_fusion"]
    rows.append(
        (
            "test.py+fusion",
            f"{tf.get('scene')} bf16",
            tf.get("test_seconds_per_view"),
            "",
            f"{ok(tf)}; points {tf.get('points_device')} vs cpu {tf.get('points_cpu')}",
        )
    )
    tnt = result["tnt"]
    for preset in ("tnt_intermediate", "tnt_advanced"):
        row = tnt.get(preset) or {}
        setting = f"{tnt.get('size')} x{tnt.get('views')} bf16 {preset}"
        note = ok(tnt)
        if "fits_target" in row:
            note += f"; within {TARGET_TNT_GB} GB: {'yes' if row['fits_target'] else 'NO'}"
        rows.append(("TnT", setting, row.get("seconds_per_view"), row.get("peak_memory_gb"), note))
    tests = result["tests"]
    rows.append(("tests/test_gpu.py", "", tests.get("seconds"), "", f"{ok(tests)}; {tests.get('summary')}"))
    cells = [[("" if c is None else str(c)) for c in row] for row in rows]
    widths = [max(len(r[i]) for r in cells) for i in range(len(rows[0]))]
    lines = [" | ".join(c.ljust(w) for c, w in zip(r, widths)) for r in cells]
    lines.insert(1, "-+-".join("-" * w for w in widths))
    return "\n".join(lines)


def passed(name: str, item: dict) -> bool:
    """An item passes when it ran and its own checks hold (finite outputs, falling loss, agreement)."""
    if "error" in item:
        return False
    if name == "inference":
        return all(item[d].get("finite", True) for d in DTYPES)
    if name == "training":
        # The dry run's few steps are too few for the loss to fall reliably: only the full run checks it.
        fell = item["steps"] < 10 or all(item[d]["loss_fell"] for d in DTYPES)
        return all(item[d]["finite"] for d in DTYPES) and fell
    if name == "tnt":
        return all(item[p]["finite"] for p in ("tnt_intermediate", "tnt_advanced"))
    return bool(item.get("ok"))


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--device", default="cuda")
    p.add_argument("--tiny", action="store_true", help="the dry run's sizes (CPU)")
    p.add_argument("--only", default=",".join(ITEMS), help="comma-separated items")
    args = p.parse_args(argv)
    device = torch.device(args.device)
    if device.type == "cuda" and not torch.cuda.is_available():
        print("error: no CUDA device (DEVICE=cpu runs the dry run)", file=sys.stderr)
        return 2
    sizes = SIZES["tiny" if args.tiny else "full"]
    args.out.mkdir(parents=True, exist_ok=True)
    result: dict = {
        "device": torch.cuda.get_device_name(device) if device.type == "cuda" else "cpu",
        "torch": torch.__version__,
        "cuda": torch.version.cuda,
        "sizes": "tiny" if args.tiny else "full",
    }
    only = [name for name in args.only.split(",") if name]
    unknown = sorted(set(only) - set(ITEMS))
    if unknown:
        print(
            f"error: --only {args.only!r}: unknown item(s) {unknown}; the items are {list(ITEMS)}",
            file=sys.stderr,
        )
        return 2
    start_all = time.perf_counter()
    for name in ITEMS:
        if name not in only:
            continue
        start = time.perf_counter()
        try:
            item = CHECKS[name](device, sizes, args.out)
        except Exception as exc:  # one failing item must not lose the others' figures
            item = {"error": f"{type(exc).__name__}: {exc}", "traceback": traceback.format_exc()}
        item["ok"] = passed(name, item)
        item["wall_seconds"] = round(time.perf_counter() - start, 1)
        result[name] = item
        print(
            f"[gpu_check] {name}: {'ok' if item['ok'] else 'FAILED'} ({item['wall_seconds']} s)", flush=True
        )
    result["wall_seconds"] = round(time.perf_counter() - start_all, 1)
    for name in ITEMS:
        result.setdefault(name, {"ok": False, "error": "not run (--only)"})
    atomic_write_json(args.out / "gpu_check.json", result)
    where = args.out / "gpu_check.json"
    print(f"\n{result['device']}, torch {result['torch']}, {result['wall_seconds']} s -> {where}")
    print(table(result))
    return 0 if all(result[name]["ok"] for name in only) else 1


if __name__ == "__main__":
    sys.exit(main())
