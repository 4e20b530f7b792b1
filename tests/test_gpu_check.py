"""scripts/gpu_check.sh, the prepared GPU run: its dry run on the CPU as docs/gpu.md types it, the sizes
of the full run, and the bookkeeping (a failing item, unknown items, no CUDA device)."""

from __future__ import annotations

import json
import os
import re
import shlex
import subprocess
import sys
from pathlib import Path

import pytest
import torch

REPO = Path(__file__).resolve().parents[1]
DOC = REPO / "docs" / "gpu.md"
# Every item of point 2 of issue 32, in the order the script runs them.
ITEMS = ["inference", "training", "ddp", "test_and_fusion", "tnt", "tests"]


@pytest.fixture()
def gpu_check(monkeypatch):
    monkeypatch.syspath_prepend(str(REPO / "scripts"))
    import gpu_check

    return gpu_check


def doc_commands() -> list[str]:
    """The command lines of docs/gpu.md's bash blocks (comments dropped)."""
    blocks = re.findall(r"^```bash\n(.*?)^```", DOC.read_text(), flags=re.S | re.M)
    lines = [re.split(r"\s#\s", line)[0].strip() for block in blocks for line in block.splitlines()]
    return [line for line in lines if line and not line.startswith("#")]


def run_as_typed(command: str, cwd: Path) -> subprocess.CompletedProcess:
    """``command`` through bash in ``cwd``, with this interpreter first on PATH as ``python``."""
    env = {**os.environ, "PATH": f"{Path(sys.executable).parent}{os.pathsep}{os.environ['PATH']}"}
    env.pop("PYTHON", None)
    env["OMP_NUM_THREADS"] = "1"  # the 2-core CI machine: one thread is faster for these tiny sizes
    return subprocess.run(["bash", "-c", command], cwd=cwd, env=env, capture_output=True, text=True)


def test_full_run_uses_the_issue_settings(gpu_check):
    """The full run's sizes are the ones point 2 of the issue asks for, and it has every item of it."""
    full = gpu_check.SIZES["full"]
    assert full["infer"][:3] == (1152, 832, 5)
    assert full["train"] == (640, 512, 5, 4, 20)
    assert full["tnt"][:3] == (1920, 1024, 21)
    assert list(gpu_check.ITEMS) == ITEMS and set(gpu_check.CHECKS) == set(ITEMS)
    assert list(gpu_check.DTYPES) == ["fp32", "bf16", "fp16"]


def test_a_failing_item_is_recorded_and_the_others_still_run(gpu_check, monkeypatch, tmp_path, capsys):
    """An item that raises is recorded with its error and traceback, marks the run failed (exit 1) and the
    table; the item after it still runs, and an item left out by --only is marked as not run."""

    def broken(device, sizes, out_dir):
        raise RuntimeError("NCCL error: unhandled system error")

    ran = []
    monkeypatch.setitem(gpu_check.CHECKS, "ddp", broken)
    monkeypatch.setitem(
        gpu_check.CHECKS, "tests", lambda *a: ran.append(a) or {"ok": True, "summary": "4 passed"}
    )
    rc = gpu_check.main(["--out", str(tmp_path), "--device", "cpu", "--tiny", "--only", "ddp,tests"])
    result = json.loads((tmp_path / "gpu_check.json").read_text())
    assert rc == 1 and len(ran) == 1
    assert result["ddp"]["ok"] is False and result["ddp"]["error"].startswith("RuntimeError: NCCL error")
    assert "raise RuntimeError" in result["ddp"]["traceback"]
    assert result["tests"]["ok"] is True and result["inference"] == {"ok": False, "error": "not run (--only)"}
    table = capsys.readouterr().out
    assert re.search(r"torchrun .*FAIL: RuntimeError: NCCL error", table)
    assert re.search(r"tests/test_gpu.py .*ok; 4 passed", table)


def test_pass_rules(gpu_check):
    """The full run's training item fails when a loss did not fall; the dry run's few steps do not judge it;
    a non-finite output fails inference and the TnT item."""
    row = {"finite": True, "loss_fell": False}
    training = {"steps": 20, **{d: dict(row) for d in gpu_check.DTYPES}}
    assert not gpu_check.passed("training", training)
    assert gpu_check.passed("training", {**training, "steps": 2})
    training["fp16"]["finite"] = False
    assert not gpu_check.passed("training", {**training, "steps": 2})
    assert not gpu_check.passed(
        "inference", {"fp32": {}, "bf16": {"finite": True}, "fp16": {"finite": False}}
    )
    tnt = {"tnt_intermediate": {"finite": True}, "tnt_advanced": {"finite": False}}
    assert not gpu_check.passed("tnt", tnt)
    assert gpu_check.passed("tnt", {**tnt, "tnt_advanced": {"finite": True}})


def test_table_reports_the_targets(gpu_check):
    """The table states whether the bf16 inference met the issue's target and whether each TnT preset fit in
    8 GB (reported, not judged: the items stay ok)."""
    result = {name: {"ok": True} for name in ITEMS}
    result["inference"].update(bf16={"seconds_per_view": 0.2, "peak_memory_gb": 0.8, "meets_target": False})
    result["tnt"].update(tnt_intermediate={"fits_target": True}, tnt_advanced={"fits_target": False})
    lines = gpu_check.table(result).splitlines()
    assert any(re.search(r"^inference .* bf16 .*ok; .*target 0.12 s, 1.0 GB MISSED", line) for line in lines)
    assert any(re.search(r"^TnT .*tnt_intermediate .*ok; within 8.0 GB: yes", line) for line in lines)
    assert any(re.search(r"^TnT .*tnt_advanced .*ok; within 8.0 GB: NO", line) for line in lines)


def test_unknown_item_is_a_usage_error(gpu_check, tmp_path, capsys):
    """--only with a misspelt item exits 2 and names it, before anything runs."""
    assert gpu_check.main(["--out", str(tmp_path), "--device", "cpu", "--only", "inference,trainig"]) == 2
    assert "unknown item(s) ['trainig']" in capsys.readouterr().err
    assert not (tmp_path / "gpu_check.json").exists()


@pytest.mark.skipif(torch.cuda.is_available(), reason="checks the message of a machine without CUDA")
def test_without_cuda_the_gpu_run_says_so(gpu_check, tmp_path, capsys):
    """The GPU run on a machine without CUDA exits 2 with one line that points at the dry run."""
    assert gpu_check.main(["--out", str(tmp_path)]) == 2
    assert capsys.readouterr().err.strip() == "error: no CUDA device (DEVICE=cpu runs the dry run)"


def test_cuda_only_branches_call_existing_torch_cuda_functions(gpu_check, monkeypatch, tmp_path):
    """The CUDA-only lines (synchronise, peak reset, device name; the dry run takes none of them) call
    functions that exist in torch.cuda, with the device: each is replaced by a recorder (monkeypatch refuses
    a name torch.cuda lacks) and the helpers and main() run with device cuda."""
    calls = []
    for name in ("synchronize", "empty_cache", "reset_peak_memory_stats", "get_device_name", "is_available"):
        monkeypatch.setattr(torch.cuda, name, lambda *a, name=name: calls.append((name, a)) or "Fake GPU")
    cuda = torch.device("cuda")
    gpu_check.sync(cuda)
    gpu_check.reset_peak(cuda)
    monkeypatch.setitem(gpu_check.CHECKS, "tests", lambda *a: {"ok": True, "summary": "4 passed"})
    assert gpu_check.main(["--out", str(tmp_path), "--only", "tests"]) == 0
    assert json.loads((tmp_path / "gpu_check.json").read_text())["device"] == "Fake GPU"
    assert [c[0] for c in calls] == [
        "synchronize",
        "empty_cache",
        "reset_peak_memory_stats",
        "is_available",
        "get_device_name",
    ]
    assert calls[0][1] == (cuda,) and calls[2][1] == (cuda,) and calls[4][1] == (cuda,)


def test_docs_dry_run_command_is_the_one_run_here():
    """docs/gpu.md types the dry run as ``DEVICE=cpu bash scripts/gpu_check.sh DIR`` (what the slow test
    below runs), and its other commands are the GPU run itself (CUDA only)."""
    commands = doc_commands()
    dry = [c for c in commands if c.startswith("DEVICE=cpu ")]
    assert len(dry) == 1 and len(shlex.split(dry[0])) == 4, commands
    assert all(
        re.match(r"^(ONLY=[a-z_,]+ )?bash scripts/gpu_check\.sh \S+$", c) for c in commands if c not in dry
    )


@pytest.mark.slow  # 1-2 minutes of a 2-core machine: seven child processes (torchrun, test.py, fusion.py)
def test_dry_run_as_typed_runs_every_item(tmp_path):
    """``DEVICE=cpu bash scripts/gpu_check.sh DIR``, as docs/gpu.md types it (in a folder that links the
    checkout's scripts/, so DIR lands there): exit 0,
    every item ok in DIR/gpu_check.json (tiny sizes), the fusion's CPU points non-empty, and one table with
    a row per measured setting."""
    (command,) = [c for c in doc_commands() if c.startswith("DEVICE=cpu ")]
    (tmp_path / "scripts").symlink_to(REPO / "scripts")  # a checkout's layout around the output folder
    proc = run_as_typed(command, tmp_path)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    out = tmp_path / shlex.split(command)[-1]
    result = json.loads((out / "gpu_check.json").read_text())
    assert result["sizes"] == "tiny" and result["device"] == "cpu"
    assert [name for name in ITEMS if not result[name]["ok"]] == []
    assert all(result["inference"][d]["seconds_per_view"] > 0 for d in ("fp32", "bf16", "fp16"))
    assert all(result["training"][d]["finite"] for d in ("fp32", "bf16", "fp16"))
    assert result["ddp"]["backend"] == "gloo" and result["ddp"]["checkpoints"]
    assert result["test_and_fusion"]["points_cpu"] == result["test_and_fusion"]["points_device"] > 0
    assert {"tnt_intermediate", "tnt_advanced"} <= set(result["tnt"])
    assert result["tests"]["tests"] > 0 and result["tests"]["failures"] == 0
    rows = proc.stdout.split("-+-", 1)[1].splitlines()[1:]
    assert [r.split(" | ")[0].strip() for r in rows] == (
        ["inference"] * 3
        + ["training"] * 3
        + ["torchrun", "test.py+fusion", "TnT", "TnT", "tests/test_gpu.py"]
    )
