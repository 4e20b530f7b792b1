"""Runs are transactional: no run destroys or mixes results (monomvsnet.utils.atomic and its users).

Kills (SIGKILL) land at seeded random moments of real subprocess runs of train.py, test.py and fusion.py;
after a rerun or --resume the outputs must equal an uninterrupted run's, and no temporary may be left.
Everything is CPU-sized: 64x64 scenes, 3 views, random backbones (training without Depth Anything V2,
so that a checkpoint is 19 MB), one torch thread.
"""

import logging
import os
import random
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from helpers import cpu_run_overrides, write_inputs

from monomvsnet.config.io import ConfigError
from monomvsnet.fusion.config import load_fusion_config
from monomvsnet.fusion.scan import run_fusion
from monomvsnet.inference.config import load_inference_config
from monomvsnet.inference.runner import run_inference
from monomvsnet.models.weights import load_torch_file
from monomvsnet.sfm.colmap import ConvertConfig, convert_model
from monomvsnet.sfm.colmap_model import ColmapError
from monomvsnet.sfm.previous_run import OUTPUT_PARTS
from monomvsnet.sfm.reconstruct import reconstruct
from monomvsnet.sfm.steps import ReconstructConfig, ReconstructError
from monomvsnet.training.checkpoints import list_checkpoints
from monomvsnet.training.run import main as train_main
from monomvsnet.training.run import prepare
from monomvsnet.utils.atomic import is_temporary, json_text, remove_stale_temporaries, staging_dir_for
from monomvsnet.utils.errors import CheckpointError
from monomvsnet.utils.run_dir import MARKER, mark_folder, record_files

REPO = Path(__file__).resolve().parents[1]
ENV = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(REPO)}
# No Depth Anything V2 (and so no RC loss): 19 MB checkpoints instead of 134 MB.
LIGHT = [
    "model.use_mono_feature=false",
    "model.mono_sampling=false",
    "model.return_mono_depth=false",
    "loss.use_rc=false",
]
STEPS = 6  # 4 steps per epoch (validation and best.pt at step 4), stop at 6


pytestmark = pytest.mark.usefixtures("one_torch_thread")  # see conftest.one_torch_thread


def snapshot(folder: Path) -> dict[str, bytes]:
    """Every file under ``folder`` by relative path (hidden ones included)."""
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def temporaries(folder: Path) -> list[Path]:
    return [p for p in folder.rglob("*") if is_temporary(p.name)]


def wait_for(condition, proc: subprocess.Popen, timeout: float = 180.0) -> None:
    def reached() -> bool:
        try:
            return condition()
        except OSError:  # a folder that the run is changing at this moment
            return False

    start = time.monotonic()
    while not reached():
        if proc.poll() is not None:
            out, err = proc.communicate()
            pytest.fail(f"the run ended (status {proc.returncode}) before the kill point:\n{err[-3000:]}")
        if time.monotonic() - start > timeout:
            proc.kill()
            pytest.fail("timed out waiting for the run to reach the kill point")
        time.sleep(0.02)


# ---------------------------------------------------------------------------------------------- writers


def test_writers_keep_the_old_file_when_the_disk_is_full(tmp_path):
    """A write that fails part-way (here: RLIMIT_FSIZE, as a full disk) leaves the earlier file byte for
    byte and no temporary, for PFM, JPEG/PNG, cam and pair files, YAML and JSON."""
    script = f"""
import resource, sys, numpy as np
from pathlib import Path
from monomvsnet.config.model import ModelConfig
from monomvsnet.config.io import save_yaml
from monomvsnet.data.cams import write_cam_file
from monomvsnet.data.io import write_image, write_pfm
from monomvsnet.data.pairs import write_pair_file
from monomvsnet.utils.atomic import atomic_write_json
d = Path({str(tmp_path)!r})
rng = np.random.default_rng(0)
def writers(k):
    yield "a.pfm", lambda p: write_pfm(p, rng.random((64, 64)).astype(np.float32) + k)
    yield "a.jpg", lambda p: write_image(p, rng.integers(0, 255, (64, 64, 3), dtype=np.uint8))
    yield "a.png", lambda p: write_image(p, rng.integers(0, 255, (64, 64, 3), dtype=np.uint8))
    yield "a_cam.txt", lambda p: write_cam_file(p, np.eye(4) * (k + 1), np.eye(3), 1.0 + k, 0.5, 192, 99.0)
    yield "pair.txt", lambda p: write_pair_file(p, [(v, list(range(20))) for v in range(20 + k)])
    yield "config.yaml", lambda p: save_yaml(ModelConfig(ndepths=(8 + k, 8, 4, 4)), p)
    yield "timing.json", lambda p: atomic_write_json(p, {{"x": list(range(100 + k))}})
for name, write in writers(0):
    write(d / name)
if sys.argv[1] == "good":
    raise SystemExit(0)
resource.setrlimit(resource.RLIMIT_FSIZE, (64, resource.RLIM_INFINITY))
for name, write in writers(1):
    try:
        write(d / name)
    except OSError:
        continue
    raise SystemExit(f"{{name}}: no error although the file cannot be written")
"""
    # The earlier files, written without a limit, are the expectation.
    cmd = [sys.executable, "-c", script]
    proc = subprocess.run([*cmd, "good"], env=ENV, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr[-3000:]
    before = snapshot(tmp_path)
    assert len(before) == 7 and not temporaries(tmp_path)
    # The same files again, then new contents under a 64-byte file size limit: every new write must fail.
    proc = subprocess.run([*cmd, "full"], env=ENV, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert snapshot(tmp_path) == before
    assert not temporaries(tmp_path)


def test_json_outputs_are_strict_json_and_stale_temporaries_are_recognised(tmp_path):
    """NaN and inf are written as null (valid JSON for any parser), and only the helper's temporaries are
    removed by remove_stale_temporaries (not other hidden files or look-alikes)."""
    text = json_text({"a": float("nan"), "b": [1.0, float("inf")], "c": np.float32(2.5), "d": np.int64(3)})
    assert text == '{\n  "a": null,\n  "b": [\n    1.0,\n    null\n  ],\n  "c": 2.5,\n  "d": 3\n}\n'
    stale = [tmp_path / ".points.ply.ab12_xyz.tmp", tmp_path / "sub" / ".00000000.png.k2j4x_9a.tmp.png"]
    keep = [
        tmp_path / ".gitignore",
        tmp_path / "notes.tmp",
        tmp_path / ".x.toolongname.tmp",
        tmp_path / "a.ply",
    ]
    for p in stale + keep:
        p.parent.mkdir(exist_ok=True)
        p.write_text("x")
    assert remove_stale_temporaries(tmp_path) == [stale[0]]
    assert remove_stale_temporaries(tmp_path, recursive=True) == [stale[1]]
    assert all(p.exists() for p in keep)


# ---------------------------------------------------------------------------------------------- training


@pytest.fixture(scope="module")
def train_scene(synthetic_scene):
    root = synthetic_scene(seed=0, num_views=4, width=64, height=64, layouts=("dtu_training",), lights=1)
    return root / "dtu_training"


def train_argv(scene: Path, run_dir: Path, *extra: str) -> list[str]:
    return cpu_run_overrides(
        scene, run_dir, "train.epochs=2", f"train.max_steps={STEPS}", "log.checkpoint_every=1", *LIGHT, *extra
    )


@pytest.fixture(scope="module")
def reference_run(train_scene, tmp_path_factory):
    """An uninterrupted run of STEPS steps (in this process)."""
    run_dir = tmp_path_factory.mktemp("reference") / "run"
    trainer = train_main(train_argv(train_scene, run_dir))
    return run_dir, trainer.history


def assert_same_final_state(run_dir: Path, reference: Path) -> None:
    ours, ref = (load_torch_file(list_checkpoints(d)[-1]) for d in (run_dir, reference))
    assert (ours["step"], ours["epoch"], ours["step_in_epoch"]) == (
        ref["step"],
        ref["epoch"],
        ref["step_in_epoch"],
    )
    for key, value in ref["model"].items():
        torch.testing.assert_close(ours["model"][key], value, rtol=0, atol=0, msg=key)
    for k, state in ref["optimizer"]["state"].items():
        for name, value in state.items():
            torch.testing.assert_close(ours["optimizer"]["state"][k][name], value, rtol=0, atol=0)
    assert ours["rng"][0]["generators"]["loss"].equal(ref["rng"][0]["generators"]["loss"])
    assert ours["best"] == ref["best"]


def start_training(scene: Path, run_dir: Path) -> subprocess.Popen:
    cmd = [sys.executable, "train.py", *train_argv(scene, run_dir)]
    return subprocess.Popen(cmd, cwd=REPO, env=ENV, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


@pytest.mark.slow
def test_kill9_during_training_then_resume_equals_the_uninterrupted_run(train_scene, reference_run, tmp_path):
    """SIGKILL at a seeded random moment (after a random checkpoint, possibly in the middle of writing the
    next one) loses at most the steps since the last checkpoint: every checkpoint left is readable, and
    --resume ends with the weights, optimizer and RNG state of the uninterrupted run; the temporary of a
    checkpoint write cut by a kill is removed."""
    rng = random.Random(20240611)
    run_dir = tmp_path / "run"
    step = rng.randint(1, STEPS - 2)  # kill after the checkpoint of this step ...
    proc = start_training(train_scene, run_dir)
    wait_for(lambda: any(p.name >= f"step_{step:08d}.pt" for p in list_checkpoints(run_dir)), proc)
    time.sleep(rng.uniform(0.0, 0.25))  # ... and a random part of a step (or checkpoint write) later
    proc.kill()
    proc.communicate()
    assert proc.returncode == -signal.SIGKILL
    for path in list_checkpoints(run_dir):
        load_torch_file(path)  # complete, never truncated
    # What a kill in the middle of a checkpoint write leaves (whether or not this one hit a write).
    (run_dir / "checkpoints" / ".step_00000003.pt.k2j4x_9a.tmp").write_bytes(b"half a checkpoint")
    train_main(["--resume", str(run_dir)])
    assert_same_final_state(run_dir, reference_run[0])
    assert not temporaries(run_dir)


@pytest.mark.slow
def test_sigint_saves_a_checkpoint_and_resume_continues_exactly(train_scene, reference_run, tmp_path):
    """SIGINT finishes the current step, saves its checkpoint, logs where (and how to resume) and exits
    non-zero; --resume then gives the uninterrupted run's result."""
    run_dir = tmp_path / "run"
    proc = start_training(train_scene, run_dir)
    wait_for(lambda: len(list_checkpoints(run_dir)) > 0, proc)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=180)
    # 130 under the CLI error contract (run_cli: "interrupted"); a bare uncaught KeyboardInterrupt gives 1.
    assert proc.returncode != 0, err[-3000:]
    line = next(line for line in err.splitlines() if "stopped by SIGINT after step" in line)
    step = int(line.split("after step ")[1].split(":")[0])
    saved = run_dir / "checkpoints" / f"step_{step:08d}.pt"
    assert str(saved) in line and f"--resume {run_dir}" in line
    assert load_torch_file(saved)["step"] == step == load_torch_file(list_checkpoints(run_dir)[-1])["step"]
    resumed = train_main(["--resume", str(run_dir)])
    assert resumed.history == reference_run[1][step:]
    assert_same_final_state(run_dir, reference_run[0])


def test_truncated_latest_checkpoint_falls_back_with_a_warning(reference_run, tmp_path, caplog):
    """A truncated newest checkpoint: --resume warns naming it and the older one it uses instead, keeps the
    damaged file as *.corrupt, and still reaches the uninterrupted run's final state."""
    run_dir = tmp_path / "run"
    shutil.copytree(reference_run[0], run_dir)
    latest = list_checkpoints(run_dir)[-1]
    latest.write_bytes(latest.read_bytes()[: latest.stat().st_size // 2])
    with caplog.at_level(logging.WARNING, logger="monomvsnet.training.trainer"):
        resumed = train_main(["--resume", str(run_dir)])
    previous = run_dir / "checkpoints" / f"step_{STEPS - 1:08d}.pt"
    assert f"{latest} is unreadable" in caplog.text and f"resuming from {previous}" in caplog.text
    assert (latest.parent / (latest.name + ".corrupt")).is_file()
    assert [r["step"] for r in resumed.history] == [STEPS]
    assert resumed.history == reference_run[1][-1:]
    assert_same_final_state(run_dir, reference_run[0])


def test_resume_with_a_mismatching_override_changes_nothing(reference_run, tmp_path):
    """--resume RUN model.group_channels=[4,4,4,4] fails on the checkpoint, before anything is written:
    config.yaml and the checkpoints are byte-identical, and a later plain --resume works."""
    run_dir = tmp_path / "run"
    shutil.copytree(reference_run[0], run_dir)
    before = snapshot(run_dir)
    with pytest.raises(CheckpointError, match=r"(?s)shape mismatches.*must keep the architecture"):
        train_main(["--resume", str(run_dir), "model.group_channels=[4,4,4,4]"])
    assert snapshot(run_dir) == before
    resumed = train_main(["--resume", str(run_dir), f"train.max_steps={STEPS + 1}"])
    assert [r["step"] for r in resumed.history] == [STEPS + 1]


def test_new_run_into_an_earlier_run_needs_overwrite(train_scene, reference_run, tmp_path, monkeypatch):
    """A new run into a folder with checkpoints is refused naming log.overwrite=true. With it, a run that
    fails before its first checkpoint leaves the earlier run's files (moved to .previous-run/); one that
    succeeds deletes them and leaves only its own checkpoints."""
    run_dir = tmp_path / "run"
    shutil.copytree(reference_run[0], run_dir)
    before = snapshot(run_dir)
    with pytest.raises(ConfigError, match=r"already holds a run.*--resume.*log.overwrite=true"):
        prepare(train_argv(train_scene, run_dir))
    assert snapshot(run_dir) == before

    def broken_step(self, batch):
        raise RuntimeError("simulated failure in the first step")

    with monkeypatch.context() as m:
        m.setattr("monomvsnet.training.trainer.Trainer.train_step", broken_step)
        with pytest.raises(RuntimeError, match="simulated"):
            train_main(train_argv(train_scene, run_dir, "log.overwrite=true"))
    old = {k: v for k, v in before.items() if k.startswith("checkpoints/")}
    assert {k: v for k, v in snapshot(run_dir / ".previous-run").items() if k in old} == old

    train_main(train_argv(train_scene, run_dir, "log.overwrite=true", "train.max_steps=2"))
    assert not (run_dir / ".previous-run").exists()
    assert [p.name for p in list_checkpoints(run_dir)] == ["step_00000001.pt", "step_00000002.pt"]
    assert len(list((run_dir / "tb").iterdir())) == 1


@pytest.mark.slow
def test_a_second_train_py_into_a_running_run_is_refused(train_scene, tmp_path):
    """train.py --resume RUN (or a new run with log.overwrite=true) while another train.py writes RUN: exit 2
    with one line naming log.run_dir and the run in progress, RUN untouched; the first run finishes."""
    run_dir = tmp_path / "run"
    first = start_training(train_scene, run_dir)
    wait_for(lambda: bool(list_checkpoints(run_dir)), first)
    first.send_signal(signal.SIGSTOP)  # held in the middle of its run while the second one starts
    try:
        before = snapshot(run_dir)
        argv = [sys.executable, "train.py", *train_argv(train_scene, run_dir, "log.overwrite=true")]
        second = subprocess.run(argv, cwd=REPO, env=ENV, capture_output=True, text=True, timeout=300)
        assert snapshot(run_dir) == before
    finally:
        first.send_signal(signal.SIGCONT)
    _, err = first.communicate(timeout=300)
    assert first.returncode == 0, err[-3000:]
    one_line_error(second, f"log.run_dir={run_dir}", "another run is writing")


def test_overwrite_run_never_deletes_its_own_inputs(train_scene, reference_run, tmp_path):
    """log.overwrite=true with weights.checkpoint inside RUN/checkpoints (which the new run would move
    aside and delete) is refused naming both, before anything is written; an init checkpoint elsewhere in
    RUN (not a part the run replaces) is accepted by the check."""
    run_dir = tmp_path / "run"
    shutil.copytree(reference_run[0], run_dir)
    init = list_checkpoints(run_dir)[-1]
    before = snapshot(run_dir)
    argv = train_argv(train_scene, run_dir, "log.overwrite=true", f"weights.checkpoint={init}")
    with pytest.raises(ConfigError, match=r"log.run_dir=.* contains weights.checkpoint="):
        prepare(argv)
    assert snapshot(run_dir) == before
    beside = run_dir / "init.pt"
    shutil.copy(init, beside)
    prepare(train_argv(train_scene, run_dir, "log.overwrite=true", f"weights.checkpoint={beside}"))


# ---------------------------------------------------------------------------------------------- test.py


@pytest.fixture(scope="module")
def infer_scene(synthetic_scene):
    return synthetic_scene(seed=0, num_views=3, width=64, height=64, layouts=("generic",)) / "generic"


def infer_overrides(scene: Path, out: Path, *extra: str) -> list[str]:
    base = ["weights.random=true", "num_workers=0", "compute.threads=1", "dataset.num_views=3"]
    return [f"dataset.root={scene}", f"output_dir={out}", *base, *extra]


def run_test_py(scene: Path, out: Path, *extra: str, wait: bool = True):
    cmd = [
        sys.executable,
        "test.py",
        "--config",
        "configs/generic_test.yaml",
        *infer_overrides(scene, out, *extra),
    ]
    if wait:
        return subprocess.run(cmd, cwd=REPO, env=ENV, capture_output=True, text=True, timeout=300)
    return subprocess.Popen(cmd, cwd=REPO, env=ENV, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def view_files(out: Path) -> dict[str, bytes]:
    """The per-view outputs (config.yaml and timing.json name the run and its times)."""
    return {k: v for k, v in snapshot(out).items() if k not in ("config.yaml", "timing.json", MARKER)}


@pytest.fixture(scope="module")
def infer_reference(infer_scene, tmp_path_factory):
    out = tmp_path_factory.mktemp("infer_reference") / "out"
    run_inference(
        load_inference_config(REPO / "configs" / "generic_test.yaml", infer_overrides(infer_scene, out))
    )
    return out


def earlier_output(reference: Path, out: Path) -> dict[str, bytes]:
    """A copy of the reference run plus a stale view that the new run does not write (an earlier run of
    more views made it: its marker lists it)."""
    shutil.copytree(reference, out)
    (out / "generic" / "depth_est" / "00000042.pfm").write_bytes(b"stale view of an earlier run")
    record_files(out, "inference", {"generic/depth_est/00000042.pfm": "inference"})
    return snapshot(out)


def test_test_py_refuses_an_earlier_run_and_replaces_it_as_a_whole(infer_scene, infer_reference, tmp_path):
    """test.py into a non-empty output_dir: exit 2 with a one-line error naming the folder and overwrite=true,
    nothing changed. With overwrite=true the earlier run is replaced as a whole: its stale view is gone,
    the new outputs equal a fresh run's, and no staging folder remains."""
    out = tmp_path / "out"
    before = earlier_output(infer_reference, out)
    proc = run_test_py(infer_scene, out)
    lines = proc.stderr.strip().splitlines()
    assert (
        proc.returncode == 2 and lines[-1].startswith("test.py: error: ") and "Traceback" not in proc.stderr
    )
    assert str(out) in lines[-1] and "overwrite=true" in lines[-1]
    assert snapshot(out) == before
    run_inference(
        load_inference_config(
            REPO / "configs" / "generic_test.yaml", infer_overrides(infer_scene, out, "overwrite=true")
        )
    )
    assert view_files(out) == view_files(infer_reference)
    assert (out / "config.yaml").is_file() and (out / "timing.json").is_file()
    assert not staging_dir_for(out).exists() and not temporaries(tmp_path)


def test_failing_test_py_run_with_overwrite_keeps_the_earlier_run(
    infer_scene, infer_reference, tmp_path, monkeypatch
):
    """A run with overwrite=true that fails after writing some views leaves the earlier output_dir (and its
    config.yaml) byte-identical and removes its staging folder."""
    out = tmp_path / "out"
    before = earlier_output(infer_reference, out)
    import monomvsnet.inference.loop as loop

    real, calls = loop._infer_batch, []

    def fail_second_batch(*args, **kwargs):
        calls.append(1)
        if len(calls) == 2:
            raise RuntimeError("simulated failure after the first view")
        return real(*args, **kwargs)

    monkeypatch.setattr(loop, "_infer_batch", fail_second_batch)
    cfg = load_inference_config(
        REPO / "configs" / "generic_test.yaml", infer_overrides(infer_scene, out, "overwrite=true")
    )
    with pytest.raises(RuntimeError, match="simulated"):
        run_inference(cfg)
    assert len(calls) == 2
    assert snapshot(out) == before
    assert not staging_dir_for(out).exists()


@pytest.mark.slow
def test_kill9_of_test_py_then_rerun_gives_the_uninterrupted_outputs(infer_scene, infer_reference, tmp_path):
    """SIGKILL of an overwrite=true run at a seeded random moment: the output_dir holds either the whole
    earlier run or the whole new one, never a mix; the rerun removes the staging folder and writes
    exactly the uninterrupted run's files."""
    rng = random.Random(7)
    out = tmp_path / "out"
    before = earlier_output(infer_reference, out)
    staging = staging_dir_for(out)
    proc = run_test_py(infer_scene, out, "overwrite=true", wait=False)
    wait_for(lambda: staging.is_dir() and any(staging.rglob("*.pfm")), proc)
    time.sleep(rng.uniform(0.0, 1.0))
    proc.kill()
    proc.communicate()
    now = snapshot(out)
    assert now == before or view_files(out) == view_files(infer_reference)
    run_inference(
        load_inference_config(
            REPO / "configs" / "generic_test.yaml", infer_overrides(infer_scene, out, "overwrite=true")
        )
    )
    assert view_files(out) == view_files(infer_reference)
    assert not staging.exists() and not temporaries(tmp_path)


# ---------------------------------------------------------------------------------------------- fusion


@pytest.mark.slow
def test_a_second_test_py_into_the_same_folder_is_refused_while_the_first_runs(
    infer_scene, infer_reference, tmp_path
):
    """Two test.py runs into one output_dir: while the first writes its staging folder, the second exits 2
    with one line naming output_dir and the run in progress, and does not touch the first one's work (before,
    it deleted the staging folder as the remains of a killed run); the first run's outputs are a fresh
    run's."""
    out = tmp_path / "out"
    first = run_test_py(infer_scene, out, wait=False)
    staging = staging_dir_for(out)
    wait_for(lambda: any((staging / "generic" / "depth_est").glob("*.pfm")), first)
    first.send_signal(signal.SIGSTOP)  # held in the middle of its run while the second one starts
    try:
        second = run_test_py(infer_scene, out, "overwrite=true")
    finally:
        first.send_signal(signal.SIGCONT)
    _, err = first.communicate(timeout=300)
    assert first.returncode == 0, err[-3000:]
    one_line_error(second, f"output_dir={out}", "another run is writing")
    assert view_files(out) == view_files(infer_reference)


def test_sigterm_of_test_py_cleans_up_and_says_interrupted(infer_scene, tmp_path):
    """SIGTERM (a scheduler's stop, ``kill``) in the middle of test.py: the run ends as after Ctrl-C, with
    the line ``interrupted`` and status 130, its staging folder removed and no output folder or temporary
    left (before, the process died at once and left its staging folder behind)."""
    out = tmp_path / "out"
    proc = run_test_py(infer_scene, out, wait=False)
    staging = staging_dir_for(out)
    wait_for(lambda: any((staging / "generic" / "depth_est").glob("*.pfm")), proc)
    proc.send_signal(signal.SIGSTOP)  # at a known moment: one view written, the others not
    proc.send_signal(signal.SIGTERM)
    proc.send_signal(signal.SIGCONT)
    _, err = proc.communicate(timeout=300)
    assert proc.returncode == 130, (proc.returncode, err[-3000:])
    assert err.strip().splitlines()[-1] == "test.py: interrupted" and "Traceback" not in err
    assert not staging.exists() and not out.exists() and not temporaries(tmp_path)


@pytest.fixture(scope="module")
def fusion_inputs(tmp_path_factory, synthetic_scene):
    """The test.py layout of a 6-view 160x128 scene's GT depth (helpers.write_inputs)."""
    root = tmp_path_factory.mktemp("fusion_scene")
    scene = synthetic_scene(seed=0, num_views=6, width=160, height=128, layouts=("generic",))
    write_inputs(scene, root / "inputs", views=range(6))
    return root / "inputs"


@pytest.fixture(scope="module")
def fusion_reference(fusion_inputs, tmp_path_factory):
    out = tmp_path_factory.mktemp("fusion_reference") / "inputs"
    shutil.copytree(fusion_inputs, out)
    start = time.perf_counter()
    (result,) = run_fusion(load_fusion_config(None, ["save_masks=true"], str(out)))
    return out, result.ply.read_bytes(), time.perf_counter() - start


def test_fusion_out_of_range_value_is_rejected_before_the_ply_is_touched(fusion_reference, tmp_path):
    """fusion.py dynamic.conf=5: exit 2 with a one-line error naming the key; the earlier PLY stays byte for
    byte (before, an impossible threshold fused no point and deleted it)."""
    out = tmp_path / "inputs"
    shutil.copytree(fusion_reference[0], out)
    before = snapshot(out)
    cmd = [sys.executable, "fusion.py", "--input", str(out), "dynamic.conf=5"]
    proc = subprocess.run(cmd, cwd=REPO, env=ENV, capture_output=True, text=True, timeout=300)
    last = proc.stderr.strip().splitlines()[-1]
    assert proc.returncode == 2 and "error: " in last and "conf=5" in last and "Traceback" not in proc.stderr
    assert snapshot(out) == before


@pytest.mark.slow
def test_kill9_of_fusion_then_rerun_gives_the_same_ply_and_no_temporaries(
    fusion_inputs, fusion_reference, tmp_path
):
    """SIGKILL of fusion.py at a seeded random moment: the PLY is the earlier run's or the new one, complete
    either way; the rerun writes the uninterrupted run's PLY and masks byte for byte and removes the
    temporaries that a kill during a write leaves."""
    rng = random.Random(11)
    out = tmp_path / "inputs"
    shutil.copytree(fusion_inputs, out)
    (earlier,) = run_fusion(load_fusion_config(None, ["method=normal"], str(out)))
    earlier_bytes = earlier.ply.read_bytes()
    cmd = [sys.executable, "fusion.py", "--input", str(out), "save_masks=true", "device=cpu"]
    proc = subprocess.Popen(cmd, cwd=REPO, env=ENV, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    wait_for(lambda: (out / "scan1" / "mask").is_dir() and any((out / "scan1" / "mask").iterdir()), proc)
    time.sleep(rng.uniform(0.0, fusion_reference[2]))
    proc.kill()
    proc.communicate()
    assert earlier.ply.read_bytes() in (earlier_bytes, fusion_reference[1])
    # What a kill in the middle of the PLY or a mask write leaves (whether or not this one hit a write).
    (out / f".{earlier.ply.name}.k2j4x_9a.tmp").write_bytes(b"half a PLY")
    (out / "scan1" / "mask" / ".00000000_geo.png.ab12cd34.tmp.png").write_bytes(b"half a PNG")
    (result,) = run_fusion(load_fusion_config(None, ["save_masks=true"], str(out)))
    assert result.ply.read_bytes() == fusion_reference[1]
    assert snapshot(out / "scan1" / "mask") == snapshot(fusion_reference[0] / "scan1" / "mask")
    assert not temporaries(out)


# ---------------------------------------------------------------------------------------------- colmap


def test_colmap2mvs_refuses_a_non_empty_folder_and_a_failed_overwrite_keeps_it(tmp_path):
    """convert_model (monomvsnet-colmap2mvs) into a non-empty folder is refused naming --overwrite; with
    overwrite, a conversion that fails (no model here) leaves the folder as it was and no staging folder."""
    out = tmp_path / "scene"
    (out / "cams").mkdir(parents=True)
    (out / "cams" / "00000000_cam.txt").write_text("an earlier scene")
    mark_folder(out, "colmap2mvs")  # an earlier conversion made it
    before = snapshot(out)
    with pytest.raises(ColmapError, match=r"already holds an earlier run: pass --overwrite"):
        convert_model(tmp_path / "no_model", out)
    with pytest.raises(ColmapError):
        convert_model(tmp_path / "no_model", out, cfg=ConvertConfig(overwrite=True))
    assert snapshot(out) == before and not staging_dir_for(out).exists()


def test_reconstruct_overwrite_that_fails_keeps_the_earlier_result(tmp_path, monkeypatch):
    """monomvsnet-reconstruct --overwrite whose SfM fails: the earlier outputs (and other files in OUT) are
    all still there, byte for byte, and the failed run's partial output is gone. A kill in the middle
    (the earlier outputs moved aside, partial new ones in place) is repaired at the next start."""
    images = tmp_path / "photos"
    images.mkdir()
    rng = np.random.default_rng(0)
    for k in range(2):
        cv2.imwrite(str(images / f"{k}.png"), rng.integers(0, 256, (32, 32, 3), dtype=np.uint8))
    out = tmp_path / "out"
    for name, text in (("scene/pair.txt", "old pairs"), ("points.ply", "old cloud"), ("summary.json", "{}")):
        (out / name).parent.mkdir(parents=True, exist_ok=True)
        (out / name).write_text(text)
    mark_folder(out, "reconstruct", OUTPUT_PARTS)  # an earlier run of reconstruct made them
    (out / "notes.txt").write_text("the user's own file")
    before = snapshot(out)

    def failing_sfm(image_dir, names, sfm_dir, cfg):
        sfm_dir.mkdir(parents=True)
        (sfm_dir / "database.db").write_text("partial")
        raise ReconstructError("simulated SfM failure")

    monkeypatch.setattr("monomvsnet.sfm.reconstruct.run_sfm", failing_sfm)
    with pytest.raises(ReconstructError, match="simulated"):
        reconstruct(images, out, ReconstructConfig(until="sfm", overwrite=True))
    assert snapshot(out) == before

    # What a SIGKILL during an --overwrite run leaves: earlier outputs aside, partial new ones in place.
    (out / ".previous-run").mkdir()
    for name in ("scene", "points.ply", "summary.json"):
        os.replace(out / name, out / ".previous-run" / name)
    (out / "sfm").mkdir()
    (out / "sfm" / "database.db").write_text("partial")
    with pytest.raises(ReconstructError, match="--overwrite"):
        reconstruct(images, out, ReconstructConfig(until="sfm"))
    assert snapshot(out) == before


# ------------------------------------------------------------------------------------------ data safety
# Each example of the data-safety review, through the real command lines: a one-line error naming the path
# or view (exit 2), and every file of the user's byte-identical afterwards.


def run_cli(*cmd: str, cwd: Path = REPO, env: dict | None = None, fsize: int | None = None):
    """Run a command line of the repository (``python test.py ...``); ``fsize``: RLIMIT_FSIZE in bytes."""

    def limit():
        import resource

        resource.setrlimit(resource.RLIMIT_FSIZE, (fsize, resource.RLIM_INFINITY))

    return subprocess.run(
        [sys.executable, *cmd],
        cwd=cwd,
        env=env or ENV,
        capture_output=True,
        text=True,
        timeout=600,
        preexec_fn=limit if fsize is not None else None,
    )


def one_line_error(proc, *names: str) -> str:
    """The run failed with exit 2 and one ``error:`` line that names each of ``names``; that line."""
    assert proc.returncode == 2, (proc.returncode, proc.stderr[-3000:])
    assert "Traceback" not in proc.stderr, proc.stderr[-3000:]
    errors = [line for line in proc.stderr.splitlines() if "error: " in line]
    assert len(errors) == 1, proc.stderr[-3000:]
    for name in names:
        assert name in errors[0], (name, errors[0])
    return errors[0]


def user_folder(path: Path) -> Path:
    """A folder of the user's: notes, photos, a sub-folder."""
    (path / "sub").mkdir(parents=True, exist_ok=True)
    (path / "notes.txt").write_text("the user's notes")
    (path / "sub" / "photo.jpg").write_bytes(b"\xff\xd8 not really a photo")
    return path


@pytest.mark.parametrize("where", ["the scene", "above the scene", "a user folder", "a run with a user file"])
def test_test_py_overwrite_never_replaces_what_it_did_not_make(infer_scene, infer_reference, tmp_path, where):
    """test.py ... overwrite=true into the scene itself, into a folder that holds the scene, into a non-empty
    folder that test.py did not make, or into an earlier run to which the user added a file: exit 2 with
    one line naming output_dir (and the file), and every file under the folder byte-identical."""
    scene = tmp_path / "scene"
    shutil.copytree(infer_scene, scene)
    out = {
        "the scene": scene,
        "above the scene": user_folder(tmp_path),
        "a user folder": user_folder(tmp_path / "mine"),
        "a run with a user file": tmp_path / "run",
    }[where]
    if where == "a run with a user file":
        shutil.copytree(infer_reference, out)
        (out / "generic" / "my_edit.txt").write_text("the user's file inside an earlier run")
    before = snapshot(out)
    proc = run_test_py(scene, out, "overwrite=true")
    line = one_line_error(proc, f"output_dir={out}")
    if where == "a run with a user file":
        assert "generic/my_edit.txt" in line
    assert snapshot(out) == before
    assert not staging_dir_for(out).exists()


@pytest.mark.parametrize("place", ["cwd", "home"])
def test_test_py_refuses_the_current_and_the_home_directory(infer_scene, tmp_path, place):
    """output_dir=. (the current directory) or output_dir=$HOME: refused before anything is written, even
    when empty of results: the folder is replaced as a whole."""
    here = user_folder(tmp_path / "here")
    env = {**ENV, "HOME": str(here)} if place == "home" else ENV
    out = "." if place == "cwd" else str(here)
    before = snapshot(here)
    proc = run_cli(
        str(REPO / "test.py"),
        "--config",
        str(REPO / "configs" / "generic_test.yaml"),
        *infer_overrides(infer_scene, Path(out), "overwrite=true"),
        cwd=here if place == "cwd" else tmp_path,
        env=env,
    )
    one_line_error(proc, f"output_dir={out}", "current directory" if place == "cwd" else "home directory")
    assert snapshot(here) == before


def test_colmap2mvs_into_its_own_model_is_refused(tmp_path):
    """monomvsnet-colmap2mvs MODEL MODEL --overwrite: exit 2 naming OUT and MODEL; the model is untouched
    (before, the model it was asked to read was deleted)."""
    model = tmp_path / "sparse"
    model.mkdir()
    for name in ("cameras.txt", "images.txt", "points3D.txt"):
        (model / name).write_text(f"# a COLMAP {name}\n")
    before = snapshot(model)
    proc = run_cli("-m", "monomvsnet.sfm.colmap", str(model), str(model), "--overwrite")
    one_line_error(proc, f"OUT={model}", "MODEL")
    assert snapshot(model) == before


def test_demo_keeps_the_files_of_the_user_in_its_out_folder(tmp_path):
    """python -m monomvsnet.demo --out DIR, DIR holding the user's files: exit 2 naming --out, before the
    demo starts; DIR is byte-identical (before, its files were deleted)."""
    out = user_folder(tmp_path / "mine")
    before = snapshot(out)
    proc = run_cli("-m", "monomvsnet.demo", "--out", str(out))
    one_line_error(proc, f"--out={out}")
    assert snapshot(out) == before and not staging_dir_for(out).exists()


@pytest.fixture
def two_scans(fusion_inputs, tmp_path):
    """make_scans(a, b): an input folder with the 6-view scan copied under the names ``a`` and ``b``."""

    def make(*names: str) -> Path:
        root = tmp_path / "results"
        for name in names:
            shutil.copytree(fusion_inputs / "scan1", root / name)
        return root

    return make


@pytest.mark.parametrize(
    "scans, options, named",
    [
        (("room1_day", "room1_night"), [], ["room1_day", "room1_night", "mvsnet001_l3.ply"]),
        (("scan1", "scan01"), [], ["scan01", "scan1", "mvsnet001_l3.ply"]),
        (("scanA", "SCANa"), ["ply_name='{scan}.ply'"], ["SCANa", "scanA"]),
        (("scan1", "scan2"), ["ply_name=points.ply"], ["scan1", "scan2", "points.ply"]),
        (("scan1",), ["ply_name=../../x_{scan}.ply"], ["ply_name", "../../x_{scan}.ply"]),
    ],
)
def test_fusion_output_names_are_one_per_scan_and_inside_the_output(two_scans, scans, options, named):
    """fusion.py over scans whose PLY names collide (also case-insensitively), a fixed ply_name for two
    scans, or a ply_name that leaves the output folder: exit 2 naming the scans / the template, before any
    PLY is written; the input folder (and the folders above it) byte-identical."""
    root = two_scans(*scans)
    before = snapshot(root.parent)
    proc = run_cli("fusion.py", "--input", str(root), *options)
    one_line_error(proc, *named)
    assert snapshot(root.parent) == before


def test_fusion_cleanup_deletes_only_its_own_scans_ply(two_scans):
    """A scan that fuses to no point deletes the PLY that an earlier fusion of that scan made, never a PLY
    of the same name that the user put there: that one is refused by name, and nothing is touched."""
    root = two_scans("scan1", "scan2")
    proc = run_cli("fusion.py", "--input", str(root), "scans=[scan1]")
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert (root / "mvsnet001_l3.ply").is_file()
    # The user's own cloud under the name that scan2 would get; a no-point fusion must not delete it.
    (root / "mvsnet002_l3.ply").write_bytes(b"ply\nthe user's own cloud\n")
    before = snapshot(root)
    proc = run_cli("fusion.py", "--input", str(root), "dynamic.conf=1.0")
    one_line_error(proc, "mvsnet002_l3.ply", "scan2")
    assert snapshot(root) == before
    # scan1's PLY of the earlier fusion is deleted when no point survives (the stale-output cleanup).
    proc = run_cli("fusion.py", "--input", str(root), "dynamic.conf=1.0", "scans=[scan1]")
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert not (root / "mvsnet001_l3.ply").exists() and (root / "mvsnet002_l3.ply").is_file()


@pytest.mark.parametrize(
    "line, named",
    [("0 1 0 1.0", "lists itself"), ("0 2 1 1.0 1 0.5", "more than once"), ("0 1 9 1.0", "9")],
)
def test_pair_lists_without_a_multi_view_check_are_refused(fusion_inputs, infer_scene, tmp_path, line, named):
    """A pair list where view 0's only source is itself, with a duplicate source, or with a source that is
    not a view of the scene: fusion.py and test.py exit 2 naming pair.txt, its line and the view; nothing
    is written (before, fusion made 'consistent' points that had no multi-view check)."""
    results = tmp_path / "results"
    shutil.copytree(fusion_inputs, results)
    pair = results / "scan1" / "pair.txt"
    lines = pair.read_text().splitlines()
    lines[1:3] = line.split(" ", 1)
    pair.write_text("\n".join(lines) + "\n")
    before = snapshot(results)
    one_line_error(run_cli("fusion.py", "--input", str(results)), str(pair), named)
    assert snapshot(results) == before

    scene = tmp_path / "scene"
    shutil.copytree(infer_scene, scene)
    pair = scene / "pair.txt"
    lines = pair.read_text().splitlines()
    lines[1:3] = line.split(" ", 1)
    pair.write_text("\n".join(lines) + "\n")
    out = tmp_path / "out"
    one_line_error(run_test_py(scene, out), str(pair), named)
    assert not out.exists()


# The export case is slow: exporting the whole network to ONNX costs more than the rest of this module's
# inner-loop tests together.
WRITERS = ["test.py", "fusion.py", pytest.param("monomvsnet-export", marks=pytest.mark.slow), "train.py"]


@pytest.mark.parametrize("writer", WRITERS)
def test_a_full_disk_during_each_writer_is_one_line_and_leaves_no_partial_file(
    writer, infer_scene, fusion_inputs, train_scene, tmp_path
):
    """A file-size limit (RLIMIT_FSIZE, what a full disk does to a write) below the size of the writer's
    main output: exit 2 with one line naming the file and the cause, no traceback, and no partial file
    (no temporary, no truncated output; test.py's output folder not created)."""
    if writer == "test.py":
        out = tmp_path / "out"
        cmd = ["test.py", "--config", "configs/generic_test.yaml", *infer_overrides(infer_scene, out)]
        fsize, named = 12_000, "00000000.pfm"  # a 64x64 depth map is 16 kB
    elif writer == "fusion.py":
        out = tmp_path / "results"
        shutil.copytree(fusion_inputs, out)
        cmd, fsize, named = ["fusion.py", "--input", str(out)], 20_000, "mvsnet001_l3.ply"
    elif writer == "monomvsnet-export":
        out = tmp_path / "export"
        out.mkdir()
        onnx = out / "m.onnx"
        cmd = [
            "-m",
            "monomvsnet.export",
            "--views",
            "2",
            "--height",
            "64",
            "--width",
            "64",
            "--out",
            str(onnx),
        ]
        fsize, named = 200_000, str(onnx)
    else:
        out = tmp_path / "run"
        cmd, fsize, named = ["train.py", *train_argv(train_scene, out)], 1_000_000, ".pt"
    before = snapshot(out) if out.exists() else {}
    line = one_line_error(run_cli(*cmd, fsize=fsize), named)
    assert "file too large" in line
    assert not temporaries(tmp_path)
    if writer == "test.py":
        assert not out.exists() and not staging_dir_for(out).exists()
    elif writer == "fusion.py":
        assert {k: v for k, v in snapshot(out).items() if k != MARKER} == before
    elif writer == "monomvsnet-export":
        assert not onnx.exists() and not onnx.with_suffix(".json").exists()
    else:
        assert not list((out / "checkpoints").glob("*.pt"))
