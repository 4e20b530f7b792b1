"""The error contract of every command-line entry point.

A user error (a missing file, a corrupt checkpoint, an unknown config key, a file that does not
parse) ends with exactly one line on stderr, ``<prog>: error: <message>`` naming the fault, and exit
status 2, never a traceback; ``--debug`` (or MONOMVSNET_DEBUG=1) shows the traceback instead.
Errors raised in DataLoader worker processes reach the user as the same one line.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from monomvsnet.data.io import MVSFormatError, read_pfm, write_pfm
from monomvsnet.data.ply import write_ply
from monomvsnet.eval.tanks.evaluate import write_trajectory
from monomvsnet.utils.errors import UserError, one_line, run_cli

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def files(tmp_path_factory, synthetic_scene):
    """A small scene in the generic and DTU-training layouts, a garbage checkpoint and a copy of the
    generic scene with one image that does not decode."""
    root = tmp_path_factory.mktemp("cli")
    scene = synthetic_scene(seed=0, num_views=4, width=64, height=64, layouts=("generic", "dtu_training"))
    garbage = root / "garbage.ckpt"
    garbage.write_bytes(b"this is not a checkpoint\n" * 10)
    broken = root / "broken"
    shutil.copytree(scene / "generic", broken)
    (broken / "images" / "00000002.png").write_bytes(b"\x89PNG\r\n\x1a\n not really")
    (root / "alias.yaml").write_text("dataset: &d {num_views: 3}\nother: *d\n")
    return {
        "root": root,
        "generic": scene / "generic",
        "dtu": scene / "dtu_training",
        "garbage": garbage,
        "broken": broken,
    }


def run(args: list[str], cwd: Path, env: dict | None = None) -> subprocess.CompletedProcess:
    full_env = {k: v for k, v in os.environ.items() if k != "MONOMVSNET_DEBUG"}
    full_env.update({"OMP_NUM_THREADS": "1", **(env or {})})
    full_env["PYTHONPATH"] = f"{REPO}{os.pathsep}{os.environ.get('PYTHONPATH', '')}"
    return subprocess.run(
        [sys.executable, *args], cwd=cwd, env=full_env, capture_output=True, text=True, timeout=300
    )


def assert_one_line_error(proc: subprocess.CompletedProcess, *needles: str) -> str:
    """Exit 2, and the last stderr line is the only one that is not a log line: `...error: ...`."""
    assert proc.returncode == 2, f"exit {proc.returncode}\n{proc.stderr[-3000:]}"
    assert "Traceback" not in proc.stderr, proc.stderr[-3000:]
    lines = [line for line in proc.stderr.splitlines() if line.strip()]
    errors = [line for line in lines if "error:" in line]
    assert len(errors) == 1 and errors[0] == lines[-1], proc.stderr[-3000:]
    for needle in needles:
        assert needle in errors[0], f"{needle!r} not in {errors[0]!r}"
    return errors[0]


def cases(f) -> list[tuple[str, list[str], tuple[str, ...]]]:
    """(name, argv, substrings the error line must contain) for every CLI."""
    generic, dtu, garbage = str(f["generic"]), str(f["dtu"]), str(f["garbage"])
    out = str(f["root"] / "out")
    train = [
        "train.py",
        "--config",
        "configs/synthetic.yaml",
        f"data.train.root={dtu}",
        f"log.run_dir={f['root'] / 'run'}",
        "data.num_workers=0",
        "log.progress=false",
    ]
    infer = [
        "test.py",
        "--config",
        "configs/generic_test.yaml",
        f"dataset.root={generic}",
        f"output_dir={out}",
    ]
    return [
        ("train unknown key", [*train, "train.learning_rate=1"], ("train.learning_rate",)),
        ("train missing config", ["train.py", "--config", "nope.yaml"], ("nope.yaml",)),
        (
            "train bad checkpoint",
            [*train, f"weights.checkpoint={garbage}", "weights.random=false"],
            (garbage, "not a readable PyTorch checkpoint"),
        ),
        ("train bad tuple", [*train, "train.betas=[1,2,3]"], ("train.betas",)),
        ("train resume missing", ["train.py", "--resume", str(f["root"] / "no_run")], ("no_run",)),
        ("test unknown key", [*infer, "weights.random=true", "dataset.nope=1"], ("dataset.nope",)),
        (
            "test missing checkpoint",
            [*infer, "weights.checkpoint=/no/such/model.ckpt"],
            ("/no/such/model.ckpt",),
        ),
        ("test bad checkpoint", [*infer, f"weights.checkpoint={garbage}"], (garbage,)),
        (
            "test config not text",
            ["test.py", "--config", str(f["broken"] / "images" / "00000000.png")],
            ("00000000.png", "not a YAML text file"),
        ),
        (
            "test config with aliases",
            ["test.py", "--config", str(f["root"] / "alias.yaml")],
            ("alias.yaml", "aliases"),
        ),
        (
            "test non-finite value",
            [*infer, "weights.random=true", "model.depth_interval_ratio=[.nan,0.5,0.5,0.5]"],
            ("model.depth_interval_ratio[0]", "finite"),
        ),
        ("train non-finite value", [*train, "train.lr=.inf"], ("train.lr", "finite")),
        (
            "fusion non-finite value",
            ["fusion.py", "--config", "configs/fusion_dtu.yaml", "--input", out, "dynamic.conf=.nan"],
            ("dynamic.conf", "finite"),
        ),
        (
            "fusion unknown key",
            ["fusion.py", "--config", "configs/fusion_dtu.yaml", "--input", out, "nope=1"],
            ("nope",),
        ),
        (
            "fusion missing input",
            ["fusion.py", "--config", "configs/fusion_dtu.yaml", "--input", "/no/such/dir"],
            ("/no/such/dir",),
        ),
        ("colmap missing model", ["-m", "monomvsnet.sfm.colmap", "/no/such/model", out], ("/no/such/model",)),
        (
            "reconstruct missing photos",
            ["-m", "monomvsnet.sfm.reconstruct", "/no/such/photos", out, "--until", "sfm"],
            ("/no/such/photos",),
        ),
        (
            "reconstruct unknown --infer key",
            [
                "-m",
                "monomvsnet.sfm.reconstruct",
                generic + "/images",
                out,
                "--random-weights",
                "--infer",
                "foo=1",
            ],
            ("--infer", "foo"),
        ),
        (
            "reconstruct bad checkpoint",
            ["-m", "monomvsnet.sfm.reconstruct", generic + "/images", out, "--checkpoint", "/no/such.ckpt"],
            ("/no/such.ckpt",),
        ),
        (
            "eval.depth missing pred",
            ["-m", "monomvsnet.eval.depth", "--pred", "/no/pred", "--gt", generic],
            ("/no/pred",),
        ),
        (
            "eval.dtu missing gt",
            ["-m", "monomvsnet.eval.dtu", "--pred", generic, "--gt", "/no/gt", "--scans", "1"],
            ("mvsnet001_l3.ply",),
        ),
        (
            "eval.tanks missing ply",
            [
                "-m",
                "monomvsnet.eval.tanks",
                "evaluate",
                "--ply",
                "/no/x.ply",
                "--gt-dir",
                generic,
                "--scene",
                "Barn",
            ],
            ("Barn",),
        ),
    ]


CASE_NAMES = [c[0] for c in cases({k: Path("/") for k in ("root", "generic", "dtu", "garbage", "broken")})]


@pytest.mark.parametrize("name", CASE_NAMES)
def test_cli_user_errors_are_one_line_and_exit_2(files, name):
    """Each CLI answers a missing file, an unreadable checkpoint or an unknown key with one line."""
    _, argv, needles = next(c for c in cases(files) if c[0] == name)
    assert_one_line_error(run(argv, REPO), *needles)


def test_file_faults_reach_the_user_as_one_line(files, tmp_path):
    """Faults inside files, through the real CLIs: an infinite depth given to fusion, a PLY cut short
    given to the TnT packager, a HEIC photo given to reconstruct, num_views=1 given to test.py."""
    gen = files["generic"]
    outputs = tmp_path / "outputs" / "scan1"
    for sub in ("depth_est", "confidence", "cams", "images"):
        (outputs / sub).mkdir(parents=True)
    for vid in range(4):
        name = f"{vid:08d}"
        depth = read_pfm(gen / "depths" / f"{name}.pfm")
        if vid == 1:
            depth[3, 5] = np.inf
        write_pfm(outputs / "depth_est" / f"{name}.pfm", depth)
        write_pfm(outputs / "confidence" / f"{name}.pfm", np.ones_like(depth))
        shutil.copy(gen / "cams" / f"{name}_cam.txt", outputs / "cams")
        shutil.copy(gen / "images" / f"{name}.png", outputs / "images" / f"{name}.jpg")
    shutil.copy(gen / "pair.txt", outputs / "pair.txt")
    argv = ["fusion.py", "--config", "configs/fusion_dtu.yaml", "--input", str(tmp_path / "outputs")]
    assert_one_line_error(run(argv, REPO), "00000001.pfm")

    fused = tmp_path / "fused"
    fused.mkdir()
    for scene in ("Family", "Horse", "Playground", "Francis", "Train", "Lighthouse", "M60", "Panther"):
        write_ply(fused / f"{scene}.ply", np.random.default_rng(0).normal(size=(20, 3)).astype(np.float32))
        write_trajectory(fused / f"{scene}.log", [np.eye(4)] * 3)
    data = (fused / "Horse.ply").read_bytes()
    (fused / "Horse.ply").write_bytes(data[: len(data) - 30])
    argv = ["-m", "monomvsnet.eval.tanks", "package", "--input", str(fused), "--split", "intermediate"]
    assert_one_line_error(run([*argv, "--out", str(tmp_path / "sub")], REPO), "Horse.ply")
    assert not (tmp_path / "sub").exists()

    photos = tmp_path / "photos"
    shutil.copytree(gen / "images", photos)
    (photos / "IMG_0001.HEIC").write_bytes(b"\x00\x00\x00\x18ftypheic")
    argv = ["-m", "monomvsnet.sfm.reconstruct", str(photos), str(tmp_path / "rec"), "--until", "sfm"]
    assert_one_line_error(run(argv, REPO), "IMG_0001.HEIC")

    argv = ["test.py", "--config", "configs/generic_test.yaml", f"dataset.root={gen}", "weights.random=true"]
    proc = run([*argv, f"output_dir={tmp_path / 'o'}", "dataset.num_views=1"], REPO)
    assert_one_line_error(proc, "num_views")


def test_a_prediction_without_valid_pixels_is_missing_not_perfect(files, tmp_path):
    """eval.depth on an all-NaN prediction: exit 0, the image reported missing and null in the JSON (it
    used to score 0 % of pixels above every threshold)."""
    pred = tmp_path / "pred"
    pred.mkdir()
    gt = read_pfm(files["generic"] / "depths" / "00000000.pfm")
    write_pfm(pred / "00000000.pfm", np.full_like(gt, np.nan))
    out = tmp_path / "m.json"
    argv = ["-m", "monomvsnet.eval.depth", "--pred", str(pred), "--gt", str(files["generic"] / "depths")]
    proc = run([*argv, "--json", str(out)], REPO)
    assert proc.returncode == 0, proc.stderr
    mean = json.loads(out.read_text())["mean"]  # strict JSON: NaN would not parse
    assert mean["num_missing"] == 1 and mean["mae"] is None


def test_debug_flag_and_environment_show_the_traceback(files):
    """--debug, or MONOMVSNET_DEBUG=1, turns the one-line error back into the traceback."""
    argv = ["-m", "monomvsnet.eval.depth", "--pred", "/no/pred", "--gt", str(files["generic"])]
    for extra, env in (([], {"MONOMVSNET_DEBUG": "1"}), (["--debug"], None)):
        proc = run(argv + extra, REPO, env)
        assert proc.returncode != 0 and "Traceback" in proc.stderr and "/no/pred" in proc.stderr


def test_python_m_of_cli_modules_parses_arguments():
    """`python -m monomvsnet.sfm.colmap` / `.reconstruct` without arguments print usage and exit 2 (they used
    to exit 0 having done nothing)."""
    for module in ("monomvsnet.sfm.colmap", "monomvsnet.sfm.reconstruct"):
        proc = run(["-m", module], REPO)
        assert proc.returncode == 2 and "usage:" in proc.stderr, (module, proc.stderr)


def test_worker_errors_are_the_same_one_line_as_in_the_main_process(files, tmp_path):
    """test.py on a scene with an image that does not decode: with DataLoader workers (the default) and
    without, the user sees the same single line naming the file."""
    base = [
        "test.py",
        "--config",
        "configs/generic_test.yaml",
        f"dataset.root={files['broken']}",
        "weights.random=true",
    ]
    lines = []
    for workers in (2, 0):
        proc = run([*base, f"output_dir={tmp_path / f'w{workers}'}", f"num_workers={workers}"], REPO)
        lines.append(assert_one_line_error(proc, "00000002.png"))
    assert lines[0] == lines[1]


def test_one_line_recovers_the_message_of_a_reraised_worker_error():
    """torch re-raises a worker's exception as type(exc)(text with the traceback); one_line gives back the
    original message, for our multi-argument MVSFormatError too."""
    wrapped = MVSFormatError(
        "Caught MVSFormatError in DataLoader worker process 0.\nOriginal Traceback (most recent call last):\n"
        '  File "x.py", line 1, in f\n    raise X\n'
        "monomvsnet.data.io.MVSFormatError: /data/cams/00000003_cam.txt line 2: expected 4 numbers\n"
    )
    assert isinstance(wrapped, UserError)
    assert one_line(wrapped) == "/data/cams/00000003_cam.txt line 2: expected 4 numbers"
    assert one_line(MVSFormatError("/a.pfm", "truncated", 3)) == "/a.pfm line 3: truncated"


def test_run_cli_contract_in_process(capsys):
    """run_cli: a UserError -> 'prog: error: msg' and 2; a bug (any other exception) keeps its traceback."""

    def user_error(argv):
        raise MVSFormatError("/x.txt", "bad\nsecond line")

    def bug(argv):
        raise KeyError("bug")

    assert run_cli(user_error, [], prog="tool") == 2
    assert capsys.readouterr().err == "tool: error: /x.txt: bad; second line\n"
    with pytest.raises(KeyError):
        run_cli(bug, [], prog="tool")
    assert run_cli(lambda argv: None, []) == 0


@pytest.mark.parametrize(
    "code, cause",
    [
        ("ENOSPC", "no space left"),
        ("EFBIG", "file too large"),
        ("EDQUOT", "quota"),
        ("EROFS", "read-only"),
        ("EBUSY", "mount point"),
        ("EXDEV", "another file system"),
        ("ENAMETOOLONG", "name too long"),
    ],
)
def test_storage_failures_are_one_line_naming_the_path(capsys, code, cause):
    """run_cli: an OS failure of the storage (full disk, file-size limit, quota, read-only, busy or
    cross-device target, too long a name) -> one line naming the path and the cause, exit 2; an OS error of
    another kind (here: a refused connection) is a bug and keeps its traceback."""
    import errno as errno_module

    number = getattr(errno_module, code)

    def failing(argv):
        raise OSError(number, os.strerror(number), "/data/out/scan1/depth_est/00000000.pfm")

    assert run_cli(failing, [], prog="tool") == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("tool: error: /data/out/scan1/depth_est/00000000.pfm: ")
    assert cause in err

    def network(argv):
        raise ConnectionRefusedError(errno_module.ECONNREFUSED, "refused")

    with pytest.raises(ConnectionRefusedError):
        run_cli(network, [], prog="tool")
