"""Measure MonoMVSNet inference (and a training step, and fusion): time per reference view, peak memory,
per-module split.

    python scripts/benchmark.py --height 832 --width 1152 --views 5 --runs 3 --breakdown --json out.json
    python scripts/benchmark.py --device cuda --dtype bf16 ...
    python scripts/benchmark.py ... --fusion        # also time dynamic fusion per reference view
    python scripts/benchmark.py --runtime onnxruntime --onnx-model model.onnx ...  # an export (ORT, CPU)
    python scripts/benchmark.py ... --train-step --ab recompute   # a switch on and off, alternating

Random weights (the cost is independent of the weights). Inputs: by default a view set of the built-in
synthetic scene rendered at the requested size (``--scene synthetic``, a few seconds); ``--scene
random`` uses random images with DTU-like cameras instead. Peak memory is the CUDA allocator peak on GPU
and the process's peak RSS on CPU (which includes the model itself, as a user's process would); the JSON
also holds the peak after each forward (``peak_memory_gb_after_each_forward``: whether repeated forwards
in one process creep). Like test.py, the script fixes glibc's mmap threshold (``--mmap-threshold MIB``
sets another, for comparisons) and puts PyTorch's large tensors on transparent huge pages
(monomvsnet.utils.malloc; ``--no-huge-pages`` leaves them on 4 KiB pages, the JSON's ``huge_pages`` says
which); ``--fusion`` then switches to fusion.py's policy (keep freed memory) for the fusion measurement.
With ``--dtype bf16|fp16`` a float32 run on the same inputs follows the timed ones and the JSON
reports the largest probability difference per stage and the final depth difference. With random
weights the probabilities are near uniform, so the WTA depth flips on tiny differences and only the
probability difference means much; pass ``--checkpoint`` for a meaningful depth difference.
``--fusion`` runs scripts/benchmark_fusion.py's measurement afterwards (1152x832-sized depth maps of
its own surface with ``--fusion-sources`` sources), in the same process and printed table.
``--runtime onnxruntime`` times an export of ``monomvsnet-export`` (for the same views and size) in ONNX
Runtime's CPU provider instead, in a process that builds no PyTorch network, so that its peak RSS is the
session's (plus the torch import, as in the PyTorch runs); the Depth Anything yardstick, ``--breakdown``,
``--train-step`` and ``--dtype`` are PyTorch-only. Compare the runtimes by alternating runs of both.

``--train-step`` runs under those inference settings too (train.py keeps freed memory for reuse and 4 KiB
pages, which measured faster for training), so its step times are for comparisons within a run.
``--ab fast-kernels|recompute`` then times forwards (and, with ``--train-step``, training steps) with
that switch on and off, alternating in the same process, so that the machine's drift (up to 1.25x within
an hour here) falls on both sides alike; separate processes give each side's peak memory.

Ratios that survive a change of machine: the frozen Depth Anything V2 forward is the same computation in
every implementation of the method, so it is timed in every run and each figure is also reported as a
multiple of it (``*_per_depth_anything``; the per-module split with ``--breakdown``); peak memory is
also reported as a multiple of the network's parameter bytes plus the input bytes. The machine (CPU
model, cores, threads) and the load average before and after the run are part of the result.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from contextlib import nullcontext
from pathlib import Path

import torch

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
from monomvsnet import ModelConfig, MonoMVSNet  # noqa: E402
from monomvsnet.config.sections import WeightsSection  # noqa: E402
from monomvsnet.models.checkpoint import build_model  # noqa: E402
from monomvsnet.models.execution import RuntimeSettings  # noqa: E402
from monomvsnet.utils.malloc import INFERENCE_MMAP_THRESHOLD, fixed_mmap_threshold, peak_memory_gb  # noqa: E402
from monomvsnet.utils.process import setup_fusion_process, setup_inference_process  # noqa: E402

DTYPES = {"fp32": None, "bf16": torch.bfloat16, "fp16": torch.float16}


def dtu_like_inputs(B: int, V: int, H: int, W: int, device: torch.device, seed: int = 0):
    """Random uint8 images (the loaders' kind of un-augmented image); cameras on an arc 650 mm from the
    origin, looking at it; DTU depth range."""
    g = torch.Generator().manual_seed(seed)
    images = torch.randint(0, 256, (B, V, 3, H, W), generator=g, dtype=torch.uint8)
    f = 1.2 * W
    K = torch.tensor([[f, 0, (W - 1) / 2], [0, f, (H - 1) / 2], [0, 0, 1.0]]).expand(B, V, 3, 3).clone()
    E = torch.eye(4).repeat(B, V, 1, 1)
    for v in range(V):
        a = torch.tensor(0.08 * (v - (V - 1) / 2))
        R = torch.tensor([[torch.cos(a), 0, -torch.sin(a)], [0, 1, 0], [torch.sin(a), 0, torch.cos(a)]])
        E[:, v, :3, :3] = R
        E[:, v, :3, 3] = torch.tensor([0.0, 0.0, 650.0])
    depth_range = torch.tensor([[425.0, 933.8]]).expand(B, 2).clone()
    return [t.to(device) for t in (images, K, E, depth_range)]


def synthetic_inputs(V: int, H: int, W: int, device: torch.device, seed: int = 0):
    """View 0 of the synthetic scene (generic layout, rendered at W x H) and its V - 1 best sources.

    The renderer (Open3D) runs in a child process, so that its memory is not in this process's peak RSS.
    """
    from monomvsnet.data.registry import build_dataset

    with tempfile.TemporaryDirectory(prefix="monomvsnet_bench_") as tmp:
        render = [sys.executable, "-m", "monomvsnet.synthetic", "--out", tmp, "--seed", str(seed)]
        render += ["--views", str(max(V, 5)), "--size", f"{W}x{H}", "--layouts", "generic"]
        subprocess.run(render, check=True, stdout=subprocess.DEVNULL, cwd=REPO)
        sample = build_dataset("generic", root=str(Path(tmp) / "generic"), num_views=V)[0]
    keys = ("images", "intrinsics", "extrinsics", "depth_range")
    return [torch.as_tensor(sample[k])[None].to(device) for k in keys]


def sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


class ModuleTimer:
    """Wall time of chosen sub-modules' forward calls (synchronised on GPU), summed per run."""

    def __init__(self, model: MonoMVSNet, device: torch.device) -> None:
        self.device, self.times, self._start = device, {}, {}
        parts = {
            "depth_anything": model.mono,
            "fpn": model.feature,
            "edge(TEED)": model.edge,
            "vit_down": model.vit_down,
            "cvpe_attention": model.transformer,
        }
        parts.update({f"regularizer_stage{i + 1}": r for i, r in enumerate(model.reg)})
        hooked = list(parts.items())
        # The FPN runs as encode()/decode(), not forward(): time its encoder blocks instead.
        hooked += [("fpn_encoder", getattr(model.feature, f"conv{i}")) for i in range(4)]
        for name, module in hooked:
            if module is not None:
                module.register_forward_pre_hook(self._pre(name))
                module.register_forward_hook(self._post(name))

    def _pre(self, name):
        def hook(*_):
            sync(self.device)
            self._start[name] = time.perf_counter()

        return hook

    def _post(self, name):
        def hook(*_):
            sync(self.device)
            self.times[name] = self.times.get(name, 0.0) + time.perf_counter() - self._start[name]

        return hook

    @classmethod
    def only(cls, model: MonoMVSNet, device: torch.device, name: str) -> ModuleTimer:
        """A timer of one of the parts of ``__init__`` (e.g. "depth_anything") alone."""
        timer = cls.__new__(cls)
        timer.device, timer.times, timer._start = device, {}, {}
        module = {"depth_anything": model.mono}[name]
        if module is not None:
            module.register_forward_pre_hook(timer._pre(name))
            module.register_forward_hook(timer._post(name))
        return timer


def machine_description(device: torch.device) -> dict:
    """CPU model and core count (and the GPU name on CUDA), for the absolute figures."""
    cpu = platform.processor() or "cpu"
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    out = {"cpu": cpu, "cpu_cores": os.cpu_count(), "threads": torch.get_num_threads()}
    if device.type == "cuda":
        out["gpu"] = torch.cuda.get_device_name(device)
    return out


def load_average() -> list[float]:
    try:
        return [round(x, 2) for x in os.getloadavg()]
    except OSError:
        return []


def report(result: dict, json_path: Path | None) -> dict:
    """Print ``result`` as a table (and write it as JSON to ``json_path``); return it."""
    print(f"{'metric':<42}value")
    for k, v in result.items():
        print(f"{k:<42}{v:.3f}" if isinstance(v, float) else f"{k:<42}{v}")
    if json_path:
        json_path.write_text(json.dumps(result, indent=2))
    return result


def benchmark_onnxruntime(parser: argparse.ArgumentParser, args: argparse.Namespace) -> dict:
    """``--runtime onnxruntime``: seconds per view and peak RSS of an exported model (module docstring)."""
    from monomvsnet.inference.onnx_network import RUN_CONFIG, OnnxNetwork

    if args.onnx_model is None:
        parser.error("--runtime onnxruntime needs --onnx-model (export one with monomvsnet-export)")
    if (
        args.device != "cpu"
        or args.dtype != "fp32"
        or args.breakdown
        or args.train_step
        or args.fusion
        or args.ab
    ):
        parser.error(
            "--runtime onnxruntime: CPU float32 forward only (no --breakdown/--train-step/--fusion/--ab)"
        )
    on_huge_pages = setup_inference_process(huge_pages=not args.no_huge_pages)  # as for the PyTorch runs
    if args.threads:
        torch.set_num_threads(args.threads)
    device = torch.device("cpu")
    if args.scene == "synthetic":
        inputs = synthetic_inputs(args.views, args.height, args.width, device)
    else:
        inputs = dtu_like_inputs(1, args.views, args.height, args.width, device)
    load_before = load_average()
    start = time.perf_counter()
    network = OnnxNetwork(args.onnx_model, threads=args.threads)
    session_seconds = time.perf_counter() - start
    times, cpu_times = [], []
    for i in range(args.warmup + args.runs):
        t, cpu = time.perf_counter(), time.process_time()
        network(*inputs)
        if i >= args.warmup:
            times.append(time.perf_counter() - t)
            cpu_times.append(time.process_time() - cpu)
    options = network.session.get_session_options()
    result = {
        "runtime": "onnxruntime",
        "onnxruntime": __import__("onnxruntime").__version__,
        "machine": machine_description(device),
        "load_average_before": load_before,
        "threads": args.threads or "onnxruntime default",
        "size": f"{args.width}x{args.height}",
        "views": args.views,
        "scene": args.scene,
        "session_load_seconds": session_seconds,
        "huge_pages": on_huge_pages,  # PyTorch's input tensors only: ONNX Runtime has its own allocator
        "session_memory": {
            "enable_mem_pattern": options.enable_mem_pattern,
            "enable_cpu_mem_arena": options.enable_cpu_mem_arena,
            "graph_optimization_level": str(options.graph_optimization_level).rsplit(".", 1)[-1],
            "run_config": RUN_CONFIG,
        },
        "seconds_per_view_median": statistics.median(times),
        "seconds_per_view_min": min(times),
        "seconds_per_view_max": max(times),
        # CPU time of all the process's threads, as in the PyTorch runs
        "cpu_seconds_per_view_median": statistics.median(cpu_times),
        "runs": len(times),
        "peak_memory_gb": round(peak_memory_gb(device)[0], 3),
        "peak_memory_kind": peak_memory_gb(device)[1],
        "load_average_after": load_average(),
    }
    return report(result, args.json)


def train_step(model: MonoMVSNet, batch, autocast) -> None:
    """``--train-step``'s measured step: the forward, a loss over all stages' probabilities, the backward."""
    with autocast:
        out = model(*batch)
        loss = sum(s["prob_volume"].clamp_min(1e-6).log().mean() for s in out["stages"])
    loss.backward()


# --ab: switches that can be flipped inside one process, so that both sides share the machine's drift.
# "recompute" flips the training step's recomputation of its largest activations (the FPN's finest
# levels, each source's cost volume, the CVPE attention layers: the size thresholds of RuntimeSettings).
AB_TOGGLES = ("fast-kernels", "recompute")
_RECOMPUTE_THRESHOLDS = ("recompute_min_pixels", "recompute_min_elements", "recompute_min_token_elements")


def set_toggle(model: MonoMVSNet, toggle: str, on: bool) -> None:
    """Turn an ``--ab`` switch of ``model.runtime`` on (the default setting) or off."""
    if toggle == "fast-kernels":
        model.runtime = dataclasses.replace(model.runtime, fast_kernels=on)
    elif toggle == "recompute":
        defaults = RuntimeSettings()
        values = {name: getattr(defaults, name) if on else 1 << 62 for name in _RECOMPUTE_THRESHOLDS}
        model.runtime = dataclasses.replace(model.runtime, **values)
    else:
        raise ValueError(f"--ab: unknown switch {toggle!r} (one of {', '.join(AB_TOGGLES)})")


def ab_compare(model, inputs, toggle: str, pairs: int, train_batch=None, autocast=None) -> dict:
    """Forwards (and training steps: forward, loss, backward) with ``toggle`` on and off, alternating in
    this process: after one warm-up of each side, ``pairs`` pairs, the order swapped from pair to pair.
    Peak memory is the process's and cannot be split this way: compare it in separate processes."""
    autocast = autocast or nullcontext()
    device = inputs[0].device

    def forward():
        with torch.inference_mode(), autocast:
            model(*inputs)

    def one_train_step():
        train_step(model, train_batch, autocast)
        model.zero_grad(set_to_none=True)

    was_training = model.training
    result = {"toggle": toggle, "pairs": pairs}
    runs = [("forward", forward, False)] + (
        [("train_step", one_train_step, True)] if train_batch is not None else []
    )
    try:
        for name, run, training in runs:
            model.train(training)
            times = {True: [], False: []}
            for i in range(pairs + 1):
                for on in (True, False) if i % 2 == 0 else (False, True):
                    set_toggle(model, toggle, on)
                    sync(device)
                    t = time.perf_counter()
                    run()
                    sync(device)
                    if i > 0:  # pair 0 is the warm-up of both sides
                        times[on].append(time.perf_counter() - t)
            on_s, off_s = statistics.median(times[True]), statistics.median(times[False])
            result[f"{name}_on_seconds"] = times[True]
            result[f"{name}_off_seconds"] = times[False]
            result[f"{name}_ratio_on_to_off"] = on_s / off_s
    finally:
        set_toggle(model, toggle, True)
        model.train(was_training)
    return result


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--height", type=int, default=832)
    p.add_argument("--width", type=int, default=1152)
    p.add_argument("--views", type=int, default=5)
    p.add_argument("--device", default="cpu")
    p.add_argument("--dtype", choices=DTYPES, default="fp32", help="autocast dtype (GPU)")
    p.add_argument("--runs", type=int, default=3)
    p.add_argument("--warmup", type=int, default=1)
    p.add_argument("--threads", type=int, default=0, help="torch CPU threads (0 = torch default)")
    p.add_argument("--breakdown", action="store_true", help="per-module time split")
    p.add_argument("--train-step", action="store_true", help="also time forward+backward at batch 2")
    p.add_argument("--ndepths", default="8,8,4,4")
    p.add_argument("--fpn-decode-chunk", type=int, default=0, help="compute.fpn_decode_chunk")
    p.add_argument(
        "--stream-sources",
        action="store_true",
        help="compute.stream_sources=true (each source's features made again per stage; CPU inference)",
    )
    p.add_argument(
        "--plain-kernels", action="store_true", help="compute.fast_kernels=false (PyTorch's own dispatch)"
    )
    p.add_argument(
        "--no-huge-pages",
        action="store_true",
        help="leave PyTorch's tensors on 4 KiB pages (test.py puts them on transparent huge pages)",
    )
    p.add_argument(
        "--mmap-threshold",
        type=int,
        default=None,
        help="MiB: glibc's fixed mmap threshold for this run instead of test.py's (utils.malloc)",
    )
    p.add_argument(
        "--ab",
        choices=AB_TOGGLES,
        help="also time forwards (and with --train-step training steps) with this switch on and off, "
        "alternating in this process",
    )
    p.add_argument("--ab-pairs", type=int, default=0, help="--ab: on/off pairs per measurement (0: --runs)")
    p.add_argument("--checkpoint", help="trained weights (ours or the authors'); default: random weights")
    p.add_argument("--scene", choices=("synthetic", "random"), default="synthetic", help="input images")
    p.add_argument("--fusion", action="store_true", help="also time dynamic fusion per reference view")
    p.add_argument("--fusion-sources", type=int, default=10)
    p.add_argument("--photo-fraction", type=float, default=1.0, help="fusion: share of checked pixels")
    p.add_argument("--runtime", choices=("torch", "onnxruntime"), default="torch")
    p.add_argument("--onnx-model", type=Path, help="--runtime onnxruntime: the exported model.onnx")
    p.add_argument("--json", type=Path, default=None)
    args = p.parse_args(argv)
    if args.runtime == "onnxruntime":
        return benchmark_onnxruntime(p, args)
    if args.threads:
        torch.set_num_threads(args.threads)
    # As test.py does, before the model is built.
    on_huge_pages = setup_inference_process(huge_pages=not args.no_huge_pages)
    mmap_threshold = INFERENCE_MMAP_THRESHOLD if args.mmap_threshold is None else args.mmap_threshold << 20
    if args.mmap_threshold is not None:
        fixed_mmap_threshold(mmap_threshold)
    device = torch.device(args.device)
    cfg = ModelConfig(ndepths=tuple(int(d) for d in args.ndepths.split(",")))
    # A checkpoint builds the model config it stores (ours) or the released one (the authors').
    weights = WeightsSection(checkpoint=args.checkpoint) if args.checkpoint else None
    model = build_model(None if args.checkpoint else cfg, weights, seed=0)
    model = model.to(device).eval()
    model.runtime = RuntimeSettings(
        fast_kernels=not args.plain_kernels,
        fpn_decode_chunk=args.fpn_decode_chunk,
        stream_sources=args.stream_sources,
    )
    timer = ModuleTimer(model, device) if args.breakdown else None
    # The yardstick: Depth Anything V2's forward alone, timed in every run (hooks cost microseconds).
    yardstick = timer or ModuleTimer.only(model, device, "depth_anything")
    if args.scene == "synthetic":
        inputs = synthetic_inputs(args.views, args.height, args.width, device)
    else:
        inputs = dtu_like_inputs(1, args.views, args.height, args.width, device)
    dtype = DTYPES[args.dtype]
    autocast = torch.autocast(device.type, dtype=dtype) if dtype is not None else nullcontext()
    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats(device)
    times, mono_times, cpu_times, peaks = [], [], [], []
    load_before = load_average()
    with torch.inference_mode(), autocast:
        streamed = model.execution_policy(inputs[0]).stream
        for i in range(args.warmup + args.runs):
            yardstick.times.clear()
            sync(device)
            t, cpu = time.perf_counter(), time.process_time()
            out = model(*inputs)
            sync(device)
            if i >= args.warmup:
                times.append(time.perf_counter() - t)
                cpu_times.append(time.process_time() - cpu)
                mono_times.append(yardstick.times.get("depth_anything", 0.0))
            peaks.append(round(peak_memory_gb(device)[0], 3))  # the process's peak after each forward
    peak, peak_kind = peak_memory_gb(device)  # before the float32 comparison run
    if dtype is not None:
        # What autocast costs in accuracy: the final depth against a float32 run on the same inputs.
        with torch.inference_mode():
            reference = model(*inputs)
        diff = (out["depth"].float() - reference["depth"]).abs()
        span = float(inputs[3][0, 1] - inputs[3][0, 0])
        prob_diff = [
            float((a["prob_volume"].float() - b["prob_volume"]).abs().max())
            for a, b in zip(out["stages"], reference["stages"])
        ]
    mono_s = statistics.median(mono_times)
    param_bytes = sum(t.numel() * t.element_size() for t in model.state_dict().values())
    input_bytes = sum(t.numel() * t.element_size() for t in inputs)
    result = {
        "runtime": "torch",
        "device": torch.cuda.get_device_name(device)
        if device.type == "cuda"
        else platform.processor() or "cpu",
        "machine": machine_description(device),
        "load_average_before": load_before,
        "threads": torch.get_num_threads(),
        "torch": torch.__version__,
        "size": f"{args.width}x{args.height}",
        "views": args.views,
        "scene": args.scene,
        "dtype": args.dtype,
        "ndepths": ",".join(map(str, model.config.ndepths)),  # a checkpoint's own config wins
        "fpn_decode_chunk": model.runtime.fpn_decode_chunk,
        "stream_sources": model.runtime.stream_sources,
        "streamed": streamed,  # whether the forward's policy streamed them (CPU inference only)
        "seconds_per_view_median": statistics.median(times),
        "seconds_per_view_min": min(times),
        "seconds_per_view_max": max(times),
        # CPU time of all the process's threads: on a shared machine less disturbed than the wall time
        "cpu_seconds_per_view_median": statistics.median(cpu_times),
        "fast_kernels": not args.plain_kernels,
        "huge_pages": on_huge_pages,
        "mmap_threshold_mib": mmap_threshold >> 20,
        "runs": len(times),
        "peak_memory_gb": round(peak, 3),
        "peak_memory_kind": peak_kind,
        # after each forward, warm-up ones included: whether the peak creeps over a scan's forwards
        "peak_memory_gb_after_each_forward": peaks,
        "depth_anything_seconds_median": mono_s,
        "seconds_per_view_per_depth_anything": statistics.median(times) / mono_s if mono_s else None,
        "seconds_without_depth_anything_median": statistics.median(t - m for t, m in zip(times, mono_times)),
        "params_plus_inputs_gb": round((param_bytes + input_bytes) / 2**30, 4),
        "peak_memory_per_params_plus_inputs": round(peak * 2**30 / (param_bytes + input_bytes), 2),
    }
    if dtype is not None:
        result["prob_diff_vs_fp32_max_per_stage"] = [round(d, 6) for d in prob_diff]
        result["depth_diff_vs_fp32_median"] = float(diff.median())
        result["depth_diff_vs_fp32_p99"] = float(diff.flatten().quantile(0.99))
        result["depth_diff_vs_fp32_over_1pct_of_range"] = float((diff > 0.01 * span).float().mean())
    if timer:
        result["breakdown_seconds_last_run"] = {k: round(v, 3) for k, v in timer.times.items()}
        mono_last = timer.times.get("depth_anything", 0.0)
        if mono_last:
            result["breakdown_per_depth_anything_last_run"] = {
                k: round(v / mono_last, 3) for k, v in timer.times.items()
            }
    train_batch = dtu_like_inputs(2, args.views, args.height, args.width, device) if args.train_step else None
    if args.train_step:
        model.train()
        step_times = []
        for _ in range(2):
            sync(device)
            t = time.perf_counter()
            train_step(model, train_batch, autocast)
            sync(device)
            step_times.append(time.perf_counter() - t)
        result["train_iterations_per_second_batch2"] = 1.0 / min(step_times)
        if mono_s:
            result["train_step_batch2_per_depth_anything"] = min(step_times) / mono_s
    if args.ab:
        result["ab"] = ab_compare(model, inputs, args.ab, args.ab_pairs or args.runs, train_batch, autocast)
    if args.fusion:
        from benchmark_fusion import benchmark_fusion  # this folder

        setup_fusion_process()  # fusion.py's malloc policy from here on: the inference figures are taken
        fusion = benchmark_fusion(
            args.height,
            args.width,
            args.fusion_sources,
            max(args.runs, 3),
            args.device,
            photo_fraction=args.photo_fraction,
        )
        result["fusion_seconds_per_view"] = fusion["seconds_per_view"]
        result["fusion_setting"] = f"dynamic, {args.fusion_sources} sources, {fusion['device']}"
        result["fusion_photo_fraction"] = args.photo_fraction
    result["load_average_after"] = load_average()
    return report(result, args.json)


if __name__ == "__main__":
    main()
