"""Every command of the README and docs/, run in the form written, on a synthetic dataset in real layouts.

The commands are read from README.md itself and from docs/*.md (their ```bash and ```python blocks), so
a command that is changed or added there is what runs here; a command with no handler below (or a reason
it is not run here) fails the test. The
placeholders (``/path/to/dtu_training``, ``/path/to/model.ckpt``, ``photos/``, ...) are replaced by
files of one workspace: the renderer's dtu_training / dtu_test / generic / dtu_eval layouts, a
BlendedMVS and a Tanks-and-Temples layout built from the generic one, the renderer's ETH3D scene (official
layout with its laser-scan GT, every ETH3D scene name linked to it), random-weight checkpoints and
backbone files. The commands run in that workspace (``configs/``, ``datasets/`` and the scripts are
linked into it), as a user in a checkout would type them. The README's recipes (test -> fuse -> evaluate
/ package) run end to end: test.py's depth maps are replaced by the scene's exact depth at the cameras
test.py wrote, so that the fusion and the evaluation after it have a known answer.

Where a command as written would take hours on a CPU (the DTU schedule, 22 test scans, 832x1152
benchmarks), "CPU sizing" arguments are appended (``train.max_steps=1``, ``dataset.scans=[scan1]``,
``--height 128``); for every training and inference run the test then checks that the resolved config
the run wrote equals the YAML plus the README's overrides plus the sizing, computed independently
here with plain dict merging. ``torchrun --nproc_per_node=4`` runs with 2 processes (gloo on the CPU).
"""

from __future__ import annotations

import json
import os
import re
import shlex
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml

from monomvsnet import ModelConfig, MonoMVSNet
from monomvsnet.data.cams import read_cam_file, write_cam_file
from monomvsnet.data.io import read_image, read_pfm, write_image, write_pfm
from monomvsnet.data.outputs import ScanOutputs
from monomvsnet.eval.tanks.evaluate import write_trajectory
from monomvsnet.models.checkpoint import save_model_checkpoint
from monomvsnet.synthetic import render_scene
from monomvsnet.synthetic.eth3d import MM_TO_M, write_eth3d_scene
from monomvsnet.synthetic.render import render_view
from monomvsnet.synthetic.scene import make_scene

REPO = Path(__file__).resolve().parents[1]
README = REPO / "README.md"
DOCS = sorted((REPO / "docs").glob("*.md"))
BIN = Path(sys.executable).parent
SIZE, VIEWS = 128, 11  # 11 views: every view has the 10 sources that 9-view BlendedMVS training needs
TNT_SCENES = ("Family", "Horse", "Playground", "Francis", "Train", "Lighthouse", "M60", "Panther")
ETH3D_SIZE, ETH3D_VIEWS = (192, 128), 6  # the synthetic ETH3D scene (W, H), seed 0

pytestmark = pytest.mark.slow


# ------------------------------------------------------------------------------------- the README


def readme_commands() -> list[str]:
    """Each command line of the bash blocks of the README and docs/*.md (continuations joined, comments
    dropped)."""
    text = "\n".join(path.read_text() for path in (README, *DOCS))
    commands = []
    for block in re.findall(r"^```bash\n(.*?)^```", text, flags=re.S | re.M):
        for line in re.sub(r"\\\n\s*", " ", block).splitlines():
            command = re.split(r"\s#\s", line)[0].strip()
            if command and not command.startswith("#"):
                commands.append(re.sub(r"\s+", " ", command))
    return commands


def readme_python_blocks() -> list[str]:
    text = "\n".join(path.read_text() for path in (README, *DOCS))
    return re.findall(r"^```python\n(.*?)^```", text, flags=re.S | re.M)


def unbracket(command: str) -> str:
    """``cmd [--a X] [--b]`` -> ``cmd --a X --b`` (every optional part given)."""
    return re.sub(r"\[([^\]]*)\]", r"\1", command)


def merged(base: dict, update: dict) -> dict:
    out = dict(base)
    for k, v in update.items():
        out[k] = merged(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def expected_config(yaml_file: Path | None, overrides: list[str]) -> dict:
    """YAML + dotted overrides as plain nested dicts (an explicit mapping value replaces, dots merge)."""
    cfg = yaml.safe_load(yaml_file.read_text()) if yaml_file else {}
    for item in overrides:
        key, raw = item.split("=", 1)
        value = yaml.safe_load(raw)
        node_path = key.split(".")
        update = value
        for part in reversed(node_path):
            update = {part: update}
        if isinstance(value, dict):  # replace the mapping at that key
            node = cfg
            for part in node_path[:-1]:
                node = node.setdefault(part, {})
            node[node_path[-1]] = value
        else:
            cfg = merged(cfg, update)
    return cfg


def assert_config_contains(resolved: dict, expected: dict, where: str = "") -> None:
    """Every value the YAML or an override set is the value in the resolved config."""
    for key, value in expected.items():
        dotted = f"{where}.{key}" if where else key
        assert key in resolved, f"{dotted}: missing from the resolved config"
        if isinstance(value, dict) and isinstance(resolved[key], dict):
            assert_config_contains(resolved[key], value, dotted)
        else:
            got, want = resolved[key], value
            if isinstance(want, float) or isinstance(got, float):
                assert got == pytest.approx(want), f"{dotted}: {got!r} != {want!r}"
            else:
                assert got == want, f"{dotted}: {got!r} != {want!r}"


# ------------------------------------------------------------------------------------- workspace


class Workspace:
    """A folder laid out like a user's checkout with their data and weights next to it."""

    def __init__(self, root: Path) -> None:
        self.root = root
        self.data = root / "data"
        self.subs: dict[str, str] = {}

    @staticmethod
    def env() -> dict[str, str]:
        """This Python's scripts first on PATH, this checkout's package importable, one thread."""
        env = dict(os.environ)
        env["PATH"] = f"{BIN}{os.pathsep}{env.get('PATH', '')}"
        env["PYTHONPATH"] = f"{REPO}{os.pathsep}{env.get('PYTHONPATH', '')}"
        env.setdefault("OMP_NUM_THREADS", "1")
        env["PYTHONUNBUFFERED"] = "1"
        return env

    def run(self, command: str, cwd: Path | None = None, timeout: int = 600) -> subprocess.CompletedProcess:
        """Run one shell command (after placeholder substitution); it must exit 0."""
        start = time.perf_counter()
        proc = subprocess.run(
            ["bash", "-c", command],
            cwd=cwd or self.root,
            env=self.env(),
            capture_output=True,
            text=True,
            timeout=timeout,
        )
        sys.stderr.write(f"[{time.perf_counter() - start:5.1f} s] {command}\n")
        assert proc.returncode == 0, (
            f"{command}\nexit {proc.returncode}\n{proc.stdout[-3000:]}\n{proc.stderr[-5000:]}"
        )
        return proc


def link_checkout(folder: Path) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    for name in ("configs", "datasets", "scripts", "tests", "train.py", "test.py", "fusion.py"):
        (folder / name).symlink_to(REPO / name)


def scan_list(name: str) -> list[str]:
    lines = (REPO / "datasets" / name).read_text().splitlines()
    return [s.split("#")[0].strip() for s in lines if s.split("#")[0].strip()]


def build_workspace(root: Path, synthetic_scene) -> Workspace:
    ws = Workspace(root)
    link_checkout(root)
    synth, data = ws.data / "synth", ws.data
    render_scene(synth, seed=0, num_views=VIEWS, width=SIZE, height=SIZE)
    gen = synth / "generic"

    # DTU training: every scan of the shipped split lists is the synthetic scan.
    dtu_train = data / "dtu_training"
    (dtu_train / "Rectified").mkdir(parents=True)
    (dtu_train / "Depths_raw").mkdir()
    (dtu_train / "Cameras").symlink_to(synth / "dtu_training" / "Cameras")
    for scan in {*scan_list("dtu/train.txt"), *scan_list("dtu/test.txt"), *scan_list("dtu/val.txt")}:
        (dtu_train / "Rectified" / f"{scan}_train").symlink_to(
            synth / "dtu_training" / "Rectified" / "scan1_train"
        )
        (dtu_train / "Depths_raw" / scan).symlink_to(synth / "dtu_training" / "Depths_raw" / "scan1")
    dtu_test = data / "dtu_test"
    dtu_test.mkdir()
    for scan in scan_list("dtu/test.txt"):
        (dtu_test / scan).symlink_to(synth / "dtu_test" / "scan1")

    # BlendedMVS low_res: one training scan and the shipped validation scans.
    low_res = data / "blendedmvs" / "low_res"
    bmvs = low_res / "5a0271884e62597cdee0d0eb"
    for sub in ("blended_images", "rendered_depth_maps", "cams"):
        (bmvs / sub).mkdir(parents=True)
    for vid in range(VIEWS):
        name = f"{vid:08d}"
        write_image(bmvs / "blended_images" / f"{name}.jpg", read_image(gen / "images" / f"{name}.png"))
        shutil.copy(gen / "depths" / f"{name}.pfm", bmvs / "rendered_depth_maps" / f"{name}.pfm")
        shutil.copy(gen / "cams" / f"{name}_cam.txt", bmvs / "cams" / f"{name}_cam.txt")
    shutil.copy(gen / "pair.txt", bmvs / "cams" / "pair.txt")
    for scan in scan_list("blendedmvs/val.txt"):
        (low_res / scan).symlink_to(bmvs)

    # Tanks and Temples intermediate: every scene is the synthetic one.
    tnt = data / "tankandtemples" / "intermediate"
    for scene in TNT_SCENES:
        folder = tnt / scene
        (folder / "images").mkdir(parents=True)
        (folder / "cams_1").mkdir()
        for vid in range(VIEWS):
            name = f"{vid:08d}"
            write_image(folder / "images" / f"{name}.jpg", read_image(gen / "images" / f"{name}.png"))
            cam = read_cam_file(gen / "cams" / f"{name}_cam.txt")
            d_max = cam.depth_min + cam.depth_interval * (cam.num_depth - 1)
            write_cam_file(
                folder / "cams_1" / f"{name}_cam.txt",
                cam.extrinsic,
                cam.intrinsic,
                cam.depth_min,
                None,
                None,
                d_max,
            )
        shutil.copy(gen / "pair.txt", folder / "new_pair.txt")
        write_trajectory(tnt / f"{scene}.log", [np.eye(4)] * VIEWS)
    fused = root / "outputs" / "tnt_intermediate_fused"
    fused.mkdir(parents=True)
    for i, scene in enumerate(TNT_SCENES):
        import open3d as o3d

        points = np.random.default_rng(i).normal(size=(50, 3))
        o3d.io.write_point_cloud(
            str(fused / f"{scene}.ply"), o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
        )

    # Tanks and Temples training scene Barn (GT files) and a reconstruction of it.
    from tanks_helpers import make_gt_scene, reconstruction

    barn, gt_points, poses = make_gt_scene(data / "trainingdata" / "Barn")
    ply, log = reconstruction(data, gt_points, poses, noise=0.001)
    shutil.move(ply, root / "Barn.ply")
    shutil.move(log, root / "Barn.log")

    # ETH3D, official layout: every training and test scene is the synthetic one (seed 0).
    eth3d_synth = write_eth3d_scene(data / "eth3d_synth", 0, ETH3D_VIEWS, *ETH3D_SIZE)["official"]
    eth3d = data / "eth3d"
    eth3d.mkdir()
    for scene in {*scan_list("eth3d/train.txt"), *scan_list("eth3d/test.txt")}:
        (eth3d / scene).symlink_to(eth3d_synth)

    # Weights: random backbones in the official files' layout, and whole-model checkpoints.
    weights = data / "weights"
    weights.mkdir()
    torch.manual_seed(0)
    model = MonoMVSNet(ModelConfig())
    torch.save(model.mono.state_dict(), weights / "depth_anything_v2_vits.pth")
    torch.save(model.edge.state_dict(), weights / "TEED_model.pth")
    save_model_checkpoint(model, weights / "model.ckpt")
    for name in ("dtu_best.ckpt", "bld_best.ckpt"):
        shutil.copy(weights / "model.ckpt", weights / name)

    # "Inference outputs" whose depth is the exact GT depth (confidence 1): fusion and the DTU protocol
    # then have a known answer. Cams and images as test.py writes them (the generic views at 128x128).
    oracle = data / "outputs" / "scan1"
    for sub in ("depth_est", "confidence", "cams", "images"):
        (oracle / sub).mkdir(parents=True)
    for vid in range(VIEWS):
        name = f"{vid:08d}"
        depth = read_pfm(gen / "depths" / f"{name}.pfm")
        write_pfm(oracle / "depth_est" / f"{name}.pfm", depth)
        write_pfm(oracle / "confidence" / f"{name}.pfm", np.ones_like(depth))
        shutil.copy(gen / "cams" / f"{name}_cam.txt", oracle / "cams" / f"{name}_cam.txt")
        write_image(oracle / "images" / f"{name}.jpg", read_image(gen / "images" / f"{name}.png"))
    shutil.copy(gen / "pair.txt", oracle / "pair.txt")

    # Photos for structure from motion: 8 views at 320x256 (128x128 is too small for SIFT + mapping).
    photos_scene = synthetic_scene(seed=0, num_views=16, width=320, height=256, layouts=("generic",))
    (root / "photos").mkdir()
    for vid in range(0, 16, 2):
        shutil.copy(
            photos_scene / "generic" / "images" / f"{vid:08d}.png", root / "photos" / f"{vid:08d}.png"
        )

    ws.subs = {
        "/path/to/dtu_training": str(dtu_train),
        "/path/to/depth_anything_v2_vits.pth": str(weights / "depth_anything_v2_vits.pth"),
        "/path/to/TEED_model.pth": str(weights / "TEED_model.pth"),
        "/path/to/blendedmvs/low_res": str(low_res),
        "/path/to/low_res": str(low_res),
        "/path/to/dtu_best.ckpt": str(weights / "dtu_best.ckpt"),
        "/path/to/bld_best.ckpt": str(weights / "bld_best.ckpt"),
        "/path/to/model.ckpt": str(weights / "model.ckpt"),
        "/path/to/dtu_test": str(dtu_test),
        "/path/to/tankandtemples": str(data / "tankandtemples"),
        "/path/to/my_scene": str(gen),
        "/path/to/trainingdata/Barn": str(barn),
        '"/path/to/SampleSet/MVS Data"': str(synth / "dtu_eval"),
        "/path/to/gt_depths": str(gen / "depths"),
        "/path/to/outputs": str(data / "outputs"),
        "/path/to/eth3d": str(eth3d),
    }
    return ws


@pytest.fixture(scope="module")
def ws(tmp_path_factory, synthetic_scene) -> Workspace:
    return build_workspace(tmp_path_factory.mktemp("readme"), synthetic_scene)


# ------------------------------------------------------------------------------------- handlers


def substitute(ws: Workspace, command: str) -> str:
    for placeholder in sorted(ws.subs, key=len, reverse=True):
        command = command.replace(placeholder, ws.subs[placeholder])
    return command


def overrides_of(command: str) -> tuple[Path | None, list[str]]:
    """The --config file and the KEY=VALUE overrides of a train.py / test.py command."""
    args = shlex.split(command)
    config = Path(args[args.index("--config") + 1]) if "--config" in args else None
    return config, [a for a in args if "=" in a and not a.startswith("-")]


TRAIN_SIZING = ["train.max_steps=1", "train.batch_size=1", "data.num_workers=0", "log.progress=false"]
INFER_SIZING = {
    "dtu_test.yaml": ["dataset.scans=[scan1]", "num_workers=0"],
    "tnt_intermediate.yaml": ["dataset.num_views=5", "dataset.scans=[Family,Lighthouse]", "num_workers=0"],
    "generic_test.yaml": ["num_workers=0"],
    "eth3d_test.yaml": ["dataset.scans=[courtyard]", "num_workers=0"],
}


def check_train_run(ws: Workspace, command: str, sizing: list[str], cwd: Path) -> None:
    config, overrides = overrides_of(command)
    run_dir = cwd / yaml.safe_load((REPO / config).read_text())["log"]["run_dir"] if config else None
    for item in overrides:
        if item.startswith("log.run_dir="):
            run_dir = cwd / item.split("=", 1)[1]
    resolved = yaml.safe_load((run_dir / "config.yaml").read_text())
    assert_config_contains(resolved, expected_config(REPO / config if config else None, overrides + sizing))


def handle_train(ws: Workspace, command: str) -> None:
    cwd = ws.root
    if command.startswith("torchrun"):
        cwd = ws.root / "ddp"  # the README's alternatives share a run_dir: one checkout each
        if not cwd.exists():
            link_checkout(cwd)
        command = command.replace("--nproc_per_node=4", "--nproc_per_node=2 --standalone")
    sizing = TRAIN_SIZING if "--resume" not in command else ["train.max_steps=2"]
    if "outputs/train/dtu/checkpoints/best.pt" in command:
        # best.pt needs a validated epoch of DTU training; the stand-in is a checkpoint of the same kind.
        command = command.replace("outputs/train/dtu/checkpoints/best.pt", ws.subs["/path/to/dtu_best.ckpt"])
    ws.run(f"{command} {' '.join(sizing)}", cwd=cwd)
    if "--resume" in command:
        run_dir = cwd / shlex.split(command)[shlex.split(command).index("--resume") + 1]
        resolved = yaml.safe_load((run_dir / "config.yaml").read_text())
        assert resolved["train"]["max_steps"] == 2
        assert (run_dir / "checkpoints" / "step_00000002.pt").is_file()
    else:
        check_train_run(ws, command, sizing, cwd)


def handle_test(ws: Workspace, command: str) -> None:
    cwd = ws.root
    if command.startswith("torchrun"):
        first = next(
            c for c in readme_commands() if c.startswith("python test.py --config configs/dtu_test.yaml")
        )
        command = command.replace(" ...", " " + first.split("configs/dtu_test.yaml", 1)[1])
        command = command.replace("--nproc_per_node=4", "--nproc_per_node=2 --standalone")
        command = command.replace("output_dir=outputs/dtu_test", "output_dir=outputs/dtu_test_ddp")
        command = substitute(ws, command)
    config, overrides = overrides_of(command)
    sizing = INFER_SIZING.get(config.name, ["num_workers=0"])
    ws.run(f"{command} {' '.join(sizing)}", cwd=cwd)
    out = cwd / next(o.split("=", 1)[1] for o in overrides if o.startswith("output_dir="))
    resolved = yaml.safe_load((out / "config.yaml").read_text())
    assert_config_contains(resolved, expected_config(REPO / config, overrides + sizing))
    depths = sorted(out.glob("*/depth_est/*.pfm"))
    assert depths, f"{command}: no depth map written"
    assert all(np.isfinite(read_pfm(p)).all() for p in depths[:3])


def write_exact_depth(scan: ScanOutputs, metres: bool = False) -> None:
    """The renderer's depth (confidence 1) at the cameras test.py wrote, in place of the random-weight
    network's, so that fusion and evaluation after it have a known answer; that holds only if test.py's
    cameras are the scene's (in mm, or in metres for ETH3D)."""
    scene = make_scene(0)
    scale = MM_TO_M if metres else 1.0
    for vid in scan.view_ids():
        cam = read_cam_file(scan.cam(vid))
        height, width = read_pfm(scan.depth(vid)).shape
        E = cam.extrinsic.copy()
        E[:3, 3] /= scale
        depth = render_view(scene, cam.intrinsic, E, width, height, shade=False)["depth"] * scale
        write_pfm(scan.depth(vid), depth.astype(np.float32))
        write_pfm(scan.confidence(vid), np.ones_like(depth, dtype=np.float32))


# The recipes of the README (test -> fuse -> evaluate / package): test.py's output folders whose depth maps
# are replaced by the exact depth before the fusion command of the recipe runs.
RECIPE_OUTPUTS = ("outputs/dtu_test", "outputs/tnt_intermediate")


def handle_test_recipe(ws: Workspace, command: str) -> None:
    handle_test(ws, command)
    out = ws.root / next(o.split("=", 1)[1] for o in shlex.split(command) if o.startswith("output_dir="))
    scans = [d for d in sorted(out.iterdir()) if (d / "depth_est").is_dir()]
    assert scans, f"{command}: no scan written"
    for folder in scans:
        write_exact_depth(ScanOutputs(folder))


def handle_test_eth3d(ws: Workspace, command: str) -> None:
    """test.py on the ETH3D scene as written, then the renderer's exact depth (confidence 1) at the cameras
    test.py wrote in place of the random-weight network's: fusion and eval.eth3d then have a known answer,
    which holds only if test.py's cameras are the scene's, in metres, in the frame of the scan GT."""
    handle_test(ws, command)
    out = ws.root / next(o.split("=", 1)[1] for o in shlex.split(command) if o.startswith("output_dir="))
    scan = ScanOutputs(out / "courtyard")
    assert scan.view_ids() == list(range(ETH3D_VIEWS))
    for vid in scan.view_ids():
        height, width = read_pfm(scan.depth(vid)).shape
        assert (width, height) == ETH3D_SIZE  # a multiple of 64 under 1920x1280: not resized
    write_exact_depth(scan, metres=True)


def handle_fusion(ws: Workspace, command: str) -> None:
    proc = ws.run(command)
    if "--input outputs/dtu_test" in command:  # the DTU recipe, on test.py's cameras with exact depth
        import open3d as o3d

        ply = ws.root / "outputs" / "dtu_test" / "mvsnet001_l3.ply"
        assert len(o3d.io.read_point_cloud(str(ply)).points) > 1000
        return
    if "--input outputs/tnt_intermediate" in command:  # the TnT recipe: one cloud per scene test.py ran
        import open3d as o3d

        for scene in ("Family", "Lighthouse"):
            ply = ws.root / "outputs" / "tnt_intermediate" / f"{scene}.ply"
            assert len(o3d.io.read_point_cloud(str(ply)).points) > 1000, ply
        return
    if "fusion_tnt" in command:
        assert "points" in proc.stdout
        return
    if "fusion_eth3d" in command:  # handle_test_eth3d's exact depth maps: most pixels are consistent
        ply = ws.root / "outputs" / "eth3d" / "courtyard.ply"
        import open3d as o3d

        assert (
            len(o3d.io.read_point_cloud(str(ply)).points) > ETH3D_VIEWS * ETH3D_SIZE[0] * ETH3D_SIZE[1] // 4
        )
        return
    ply = ws.data / "outputs" / "mvsnet001_l3.ply"  # the GT-depth outputs: a real cloud
    import open3d as o3d

    assert len(o3d.io.read_point_cloud(str(ply)).points) > 1000


def handle_eval_dtu(ws: Workspace, command: str) -> None:
    """The README's DTU recipe (test.py's cameras, exact depth, fused) and the evaluation page's command (the
    GT-depth outputs): the exact depth scores sub-mm accuracy and completeness (a known answer)."""
    if "--pred outputs/dtu_test" in command:
        ws.run(command)
        args = shlex.split(command)
        report = json.loads((ws.root / args[args.index("--out") + 1] / "dtu_eval.json").read_text())
        assert len(report["scans"]) == 1, report["scans"]  # scan1: the CPU sizing's one scan
        assert report["mean"]["acc"] < 0.5 and report["mean"]["comp"] < 1.0, report["mean"]
        return
    if not (ws.data / "outputs" / "mvsnet001_l3.ply").is_file():
        ws.run(f"python fusion.py --config configs/fusion_dtu.yaml --input {ws.data / 'outputs'}")
    command = (
        unbracket(command).replace("--scans 1 4 9", "--scans 1").replace("--out DIR", "--out dtu_eval_out")
    )
    ws.run(command)
    report = yaml.safe_load((ws.root / "dtu_eval_out" / "dtu_eval.json").read_text())
    assert report["mean"]["acc"] < 0.5 and report["mean"]["comp"] < 1.0  # exact depth: sub-mm (known answer)


def handle_eval_eth3d(ws: Workspace, command: str) -> None:
    """The fusion of exact depth maps against the scene's two laser scans: over 99 % accurate at every
    tolerance from 1 cm (the fused points lie on the scanned surfaces) and complete at 0.1 m; at 1 cm the
    completeness is lower: the consistency check drops scanned parts that too few views see."""
    ws.run(command)
    result = json.loads((ws.root / "outputs" / "eth3d" / "courtyard.json").read_text())
    assert result["tolerances"] == [0.01, 0.02, 0.05, 0.1, 0.2, 0.5] and result["num_points"] > 0
    assert min(result["accuracy"]) > 0.99, result
    assert result["completeness"][0] > 0.8 and result["completeness"][2] > 0.98, result
    assert result["completeness"][3] == 1.0, result


def handle_eval_depth(ws: Workspace, command: str) -> None:
    ws.run(unbracket(command))
    result = yaml.safe_load((ws.root / "out.json").read_text())
    assert result["mean"]["mae"] < 1e-3  # the prediction is the GT depth itself


def handle_tanks(ws: Workspace, command: str) -> None:
    if " package " in command and "--input outputs/tnt_intermediate " in command:
        # The README's TnT recipe ran two scenes (CPU sizing); the others get the workspace's stand-in clouds.
        ran = ws.root / "outputs" / "tnt_intermediate"
        for scene in TNT_SCENES:
            if not (ran / f"{scene}.ply").is_file():
                stand_in = ws.root / "outputs" / "tnt_intermediate_fused" / f"{scene}.ply"
                shutil.copy(stand_in, ran / f"{scene}.ply")
    ws.run(command)
    if " package " in command:
        lines = (ws.root / "submission" / "md5_check.txt").read_text().splitlines()
        hashed = {line.split("###")[0] for line in lines if not line.endswith("###")}
        assert hashed == {f"{scene}.{ext}" for scene in TNT_SCENES for ext in ("ply", "log")}
    else:
        assert any((ws.root / "eval" / "Barn").iterdir())


def handle_synthetic(ws: Workspace, command: str) -> None:
    command = command.replace("--size 640x512", "--size 128x128").replace("--size 320x256", "--size 128x128")
    ws.run(command)
    out = ws.root / shlex.split(command)[shlex.split(command).index("--out") + 1]
    assert (out / "scene.json").is_file()


def handle_reconstruct(ws: Workspace, command: str) -> None:
    sizing = (
        "--infer dataset.max_w=128 --infer dataset.max_h=128 --camera-model SIMPLE_PINHOLE --single-camera"
    )
    ws.run(f"{unbracket(command)} {sizing}")
    summary = json.loads((ws.root / "out" / "summary.json").read_text())
    assert len(summary["registered"]) == 8 and summary["num_views"] == 8
    # Random weights: the consistency checks may leave no point, which the summary then says.
    assert (ws.root / "out" / "points.ply").is_file() == (summary["num_points"] > 0)


def handle_colmap2mvs(ws: Workspace, command: str) -> None:
    if not (ws.root / "out" / "sfm").is_dir():
        ws.run(
            "monomvsnet-reconstruct photos/ out/ --until sfm --camera-model SIMPLE_PINHOLE --single-camera"
        )
    model = next((ws.root / "out" / "sfm").glob("sparse/0"))
    command = unbracket(command).replace("MODEL_DIR", str(model)).replace("IMAGE_DIR", "photos")
    ws.run(command)
    assert (ws.root / "scene" / "pair.txt").is_file() and any((ws.root / "scene" / "images").iterdir())


def handle_test_on_converted_scene(ws: Workspace, command: str) -> None:
    if not (ws.root / "scene" / "pair.txt").is_file():  # the README's colmap2mvs command writes it first
        handle_colmap2mvs(ws, next(c for c in readme_commands() if c.startswith("monomvsnet-colmap2mvs")))
    ws.run(f"{command} dataset.max_w=128 dataset.max_h=128 num_workers=0 overwrite=true")
    assert any((ws.root / "outputs" / "my_scene").glob("*/depth_est/*.pfm"))


def handle_tensorboard(ws: Workspace, command: str) -> None:
    logdir = ws.root / shlex.split(command)[2]
    if not logdir.exists():
        handle_train(ws, "python train.py --config configs/synthetic.yaml")
    proc = subprocess.Popen(
        [*shlex.split(command), "--port", "0"],
        cwd=ws.root,
        env=ws.env(),
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    try:
        for line in proc.stdout:
            if "TensorBoard" in line and "http" in line:
                break
        else:
            pytest.fail(f"{command}: TensorBoard did not start")
    finally:
        proc.kill()
        proc.wait()


def handle_benchmark(ws: Workspace, command: str) -> None:
    command = command.replace("--height 832 --width 1152", "--height 128 --width 128").replace(
        "--runs 3", "--runs 1"
    )
    command = command.replace("--height 1024 --width 1920", "--height 128 --width 192")
    command = command.replace("--height 256 --width 320", "--height 64 --width 64").replace(
        "--ab-pairs 6", "--ab-pairs 1"
    )
    # The fusion and view sweeps: this checkout only (the base revisions of the docs' tables need not be
    # in a shallow clone), fusion over two small counts, the view sweep once.
    command = re.sub(r" --base \S+", "", command.replace("--views 50,150,300", "--views 3,6"))
    command = re.sub(r"--rounds \d+", "--rounds 1", command)
    ws.run(command.replace("--sources 10", "--sources 2"))


def fused_outputs(ws: Workspace) -> Path:
    """The PLY (and its fusion record) of the GT-depth outputs: the README's DTU fusion, run if it has not."""
    ply = ws.data / "outputs" / "mvsnet001_l3.ply"
    if not ply.is_file():
        ws.run(f"python fusion.py --config configs/fusion_dtu.yaml --input {ws.data / 'outputs'}")
    return ply


def handle_report(ws: Workspace, command: str) -> None:
    fused_outputs(ws)
    command = unbracket(command)
    out = ws.root / shlex.split(command)[shlex.split(command).index("--out") + 1]
    shutil.rmtree(out, ignore_errors=True)  # each report command as on a fresh folder
    ws.run(command)
    args = shlex.split(command)
    views = (
        [int(a) for a in args[args.index("--views") + 1 : args.index("--out")]] if "--views" in args else []
    )
    rows = sorted(p.name for p in (out / "scan1").glob("*.png"))
    assert rows == [f"{v:08d}.png" for v in (views or range(VIEWS))]
    summary = json.loads((out / "report.json").read_text())["scans"]["scan1"]
    # The outputs are the GT depth: the error is 0 on every view; fusion kept points of each.
    assert all(v["metrics"]["mae"] < 1e-3 and v["fusion"]["kept"] > 0 for v in summary["views"].values())
    assert "data:image/png;base64," in (out / "index.html").read_text()


def handle_view(ws: Workspace, command: str) -> None:
    """The viewer serves its page: the printed address answers with viser's web client."""
    import urllib.request

    fused_outputs(ws)
    command = re.sub(r"--port \d+", "--port 0", unbracket(command))
    proc = subprocess.Popen(
        shlex.split(command),
        cwd=ws.root,
        env=ws.env(),
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    import threading

    timer = threading.Timer(120, proc.kill)  # a viewer that never prints its address ends the loop below
    timer.start()
    try:
        url = None
        for line in proc.stdout:
            match = re.match(r"viewer: (http://\S+) \((\d+) points, (\d+) cameras", line)
            if match:
                url, cameras = match.group(1), int(match.group(3))
                break
        assert url, f"{command}: the viewer did not start"
        assert cameras == VIEWS
        with urllib.request.urlopen(url, timeout=30) as page:
            assert page.status == 200 and b"<html" in page.read().lower()
    finally:
        timer.cancel()
        proc.kill()
        proc.wait()


def handle_pytest(ws: Workspace, command: str) -> None:
    ws.run(command, cwd=REPO)


def handle_config_tables(ws: Workspace, command: str) -> None:
    """The check of docs/configuration.md's generated tables, as the page types it: they match."""
    proc = ws.run(command, cwd=REPO)
    assert "match the dataclasses" in proc.stdout


def handle_mkdocs(ws: Workspace, command: str) -> None:
    """The strict docs build of docs/index.md, into the workspace instead of the checkout's site/."""
    ws.run(f"{command} --site-dir {ws.root / 'site'}", cwd=REPO)
    assert (ws.root / "site" / "index.html").is_file()


# Commands that are not run here, each with the reason.
NOT_RUN = {
    "bash scripts/run.sh demo": "set-up + `python -m monomvsnet.demo`, which tests/test_demo.py runs",
    "bash scripts/run.sh test": "this test suite itself: CI runs it as .ci/run",
    'pip install -e ".[colmap]"': "installation (the dev extra that the tests run with includes pycolmap)",
    "bash scripts/gpu_check.sh OUT_DIR": "CUDA only",
    "bash scripts/gpu_check.sh gpu_check_out": "CUDA only (docs/gpu.md)",
    "ONLY=inference,tnt bash scripts/gpu_check.sh gpu_check_out": "CUDA only (docs/gpu.md)",
    "DEVICE=cpu bash scripts/gpu_check.sh gpu_dry_run": "the dry run of docs/gpu.md: tests/test_gpu_check.py",
    'python -m pytest -q -m "not slow"': "a subset of this suite, which CI runs whole",
    'pip install -e ".[onnx]"': "installation (the onnx extra; tests/test_export.py runs with it)",
    'pip install -e ".[viewer]"': "installation (the viewer extra; the dev extra has viser too)",
    "monomvsnet-export --checkpoint /path/to/model.ckpt --views 5 --height 512 --width 640 "
    "--out model.onnx": "an export takes minutes; tests/test_export.py exports and runs test.py with it",
    "python test.py --config configs/generic_test.yaml dataset.root=/path/to/my_scene runtime=onnxruntime "
    "onnx_model=model.onnx output_dir=outputs/my_scene_onnx": "needs the export above (tests/test_export.py)",
}

HANDLERS = [
    (r"^(python|torchrun .*) train\.py", handle_train),
    (r"^python test\.py .*dataset\.root=scene ", handle_test_on_converted_scene),
    (r"^python test\.py --config configs/eth3d_test\.yaml", handle_test_eth3d),
    (rf"^python test\.py .*output_dir=({'|'.join(RECIPE_OUTPUTS)})$", handle_test_recipe),
    (r"^(python|torchrun .*) test\.py", handle_test),
    (r"^python fusion\.py", handle_fusion),
    (r"^python -m monomvsnet\.eval\.dtu", handle_eval_dtu),
    (r"^python -m monomvsnet\.eval\.depth", handle_eval_depth),
    (r"^python -m monomvsnet\.eval\.eth3d", handle_eval_eth3d),
    (r"^python -m monomvsnet\.eval\.tanks", handle_tanks),
    (r"^python -m monomvsnet\.synthetic", handle_synthetic),
    (r"^monomvsnet-reconstruct", handle_reconstruct),
    (r"^monomvsnet-colmap2mvs", handle_colmap2mvs),
    (r"^tensorboard", handle_tensorboard),
    (r"^python scripts/benchmark", handle_benchmark),
    (r"^python -m pytest", handle_pytest),
    (r"^(monomvsnet-report|python -m monomvsnet\.report)", handle_report),
    (r"^monomvsnet-view", handle_view),
    (r"^python scripts/config_tables\.py", handle_config_tables),
    (r"^mkdocs build", handle_mkdocs),
]


def handler_for(command: str):
    for pattern, handler in HANDLERS:
        if re.match(pattern, command):
            return handler
    return None


def test_every_readme_command_has_a_handler_or_a_reason():
    """A command added to the README without a way to run it here fails this test."""
    commands = readme_commands()
    assert len(commands) > 25
    missing = [c for c in commands if handler_for(c) is None and c not in NOT_RUN]
    assert not missing, f"README commands that no test runs: {missing}"


def test_readme_commands_run_as_written(ws):
    """Each README command, placeholders replaced, exits 0, writes what it promises, and (for train.py and
    test.py) resolves exactly the config the YAML plus the overrides say."""
    done = set()
    for command in readme_commands():
        handler = handler_for(command)
        if handler is None or command in done or command in NOT_RUN:
            continue
        done.add(command)
        handler(ws, substitute(ws, command))


def test_readme_python_snippets_run(ws):
    """The README's Python blocks run as written (weights and data paths replaced, inputs defined)."""
    images = torch.rand(1, 3, 3, 64, 64)
    K = torch.tensor([[60.0, 0, 32], [0, 60.0, 32], [0, 0, 1]]).expand(1, 3, 3, 3)
    E = torch.eye(4).expand(1, 3, 4, 4).clone()
    E[0, 1, 0, 3], E[0, 2, 0, 3] = 5.0, -5.0
    subs = {
        "weights/depth_anything_v2_vits.pth": ws.subs["/path/to/depth_anything_v2_vits.pth"],
        "weights/TEED_model.pth": ws.subs["/path/to/TEED_model.pth"],
        "weights/dtu_best.ckpt": ws.subs["/path/to/dtu_best.ckpt"],
        "/path/to/dtu_training": ws.subs["/path/to/dtu_training"],
        '"datasets/dtu/train.txt"': repr(str(REPO / "datasets" / "dtu" / "train.txt")),
    }
    blocks = readme_python_blocks()
    assert len(blocks) >= 2
    for block in blocks:
        for old, new in subs.items():
            block = block.replace(old, new)
        namespace = {
            "images": images,
            "intrinsics": K,
            "extrinsics": E,
            "depth_range": torch.tensor([[50.0, 150.0]]),
        }
        exec(compile(block, "README.md", "exec"), namespace)  # noqa: S102
