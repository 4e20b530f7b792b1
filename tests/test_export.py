"""ONNX export (monomvsnet.export) and the ONNX Runtime backend of inference (runtime=onnxruntime).

The end-to-end tests (slow: an export takes about a minute on a loaded 2-core machine) export on the
CPU with random weights: the small one the network without its monocular, edge and attention parts,
the other the whole network with 5 views. Agreement thresholds are the ones the README reports:
>= 99.5 % of the depth pixels within 0.1 % and of the confidences within 1 % of PyTorch.
"""

import importlib.util
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from monomvsnet import ModelConfig, MonoMVSNet
from monomvsnet.data.io import read_pfm
from monomvsnet.export.check import agreement, scene_inputs, sharpen_untrained, torch_outputs
from monomvsnet.export.cli import cli_main as export_cli
from monomvsnet.export.exporter import export_onnx, onnx_proto
from monomvsnet.inference.config import load_inference_config
from monomvsnet.inference.onnx_network import OnnxNetwork
from monomvsnet.inference.runner import run_inference
from monomvsnet.models.checkpoint import save_model_checkpoint
from monomvsnet.utils.tracing import running_sum

REPO = Path(__file__).resolve().parents[1]
HAVE_ONNX = all(importlib.util.find_spec(name) for name in ("onnx", "onnxscript", "onnxruntime"))
needs_onnx = pytest.mark.skipif(not HAVE_ONNX, reason='needs the onnx extra: pip install -e ".[onnx]"')

SMALL = ModelConfig(
    use_mono_feature=False,
    mono_sampling=False,
    return_mono_depth=False,
    use_attention=False,
    use_cvpe=False,
)


def assert_agrees(result: dict) -> None:
    assert result["depth_within"] >= 0.995, result
    assert result["confidence_within"] >= 0.995, result
    assert result["confidence_product_within"] >= 0.995, result


def run_export(model: MonoMVSNet, path: Path, inputs: tuple[torch.Tensor, ...]) -> dict:
    """Export for the shape of ``inputs``; the agreement of ONNX Runtime with PyTorch on them."""
    V, _, H, W = inputs[0].shape[1:]
    meta = export_onnx(model, path, V, H, W)
    assert (meta["views"], meta["height"], meta["width"]) == (V, H, W)
    session = OnnxNetwork(path, threads=1)
    exported = {k: v.numpy() for k, v in session(*inputs).items()}
    assert set(exported) == set(meta["outputs"])
    return agreement(torch_outputs(model, inputs), exported)


@pytest.fixture(scope="module")
def scene(synthetic_scene):
    return synthetic_scene(seed=0, num_views=3, width=64, height=64, layouts=("generic",)) / "generic"


@needs_onnx
@pytest.mark.slow
def test_small_export_agrees_and_test_py_writes_the_same_layout(scene, tmp_path, one_torch_thread):
    """A 3-view 64x64 export runs in ONNX Runtime with PyTorch's depth and confidence, and
    ``runtime=onnxruntime`` writes the files of the PyTorch run (depth within 0.1 %)."""
    torch.manual_seed(0)
    model = MonoMVSNet(SMALL).eval()
    inputs = scene_inputs(3, 64, 64)
    sharpen_untrained(model, inputs)
    ckpt, onnx_path = tmp_path / "small.ckpt", tmp_path / "small.onnx"
    save_model_checkpoint(model, ckpt)
    assert_agrees(run_export(model, onnx_path, inputs))

    common = [f"dataset.root={scene}", "dataset.num_views=3", "num_workers=0", "compute.threads=1"]
    common.append("confidence=product")
    runs = {}
    for name, extra in (
        ("torch", [f"weights.checkpoint={ckpt}"]),
        ("onnx", ["runtime=onnxruntime", f"onnx_model={onnx_path}"]),
    ):
        out = tmp_path / name
        cfg = load_inference_config(
            REPO / "configs" / "generic_test.yaml", [*common, f"output_dir={out}", *extra]
        )
        run_inference(cfg)
        runs[name] = out
    files = sorted(p.relative_to(runs["torch"]) for p in runs["torch"].rglob("*") if p.is_file())
    assert files == sorted(p.relative_to(runs["onnx"]) for p in runs["onnx"].rglob("*") if p.is_file())
    depths = [p for p in files if len(p.parts) == 3 and p.parts[1] == "depth_est" and p.suffix == ".pfm"]
    assert depths
    for rel in depths:
        a, b = read_pfm(runs["onnx"] / rel), read_pfm(runs["torch"] / rel)
        assert (np.abs(a - b) <= 1e-3 * np.abs(b)).mean() >= 0.995
        conf = Path(*rel.parts[:1], "confidence", rel.name)
        a, b = read_pfm(runs["onnx"] / conf), read_pfm(runs["torch"] / conf)
        assert (np.abs(a - b) <= 1e-2 * np.abs(b)).mean() >= 0.995
        cams = Path(*rel.parts[:1], "cams", rel.stem + "_cam.txt")
        assert (runs["onnx"] / cams).read_bytes() == (runs["torch"] / cams).read_bytes()


@needs_onnx
@pytest.mark.slow
def test_whole_network_five_view_export_agrees(tmp_path, one_torch_thread):
    """The whole network (Depth Anything, TEED, CVPE attention, mono-guided sampling with its top-k
    least-squares alignment), 5 views of the synthetic scene at 128x128: ONNX Runtime agrees."""
    torch.manual_seed(0)
    model = MonoMVSNet().eval()
    inputs = scene_inputs(5, 128, 128)
    sharpen_untrained(model, inputs)
    result = run_export(model, tmp_path / "model.onnx", inputs)
    assert_agrees(result)
    assert result["mono_depth_max_abs_diff"] < 1e-4
    import onnx

    ops = [n.op_type for n in onnx.load(tmp_path / "model.onnx", load_external_data=False).graph.node]
    assert ops.count("MultiHeadAttention") == 12  # one per ViT-S block
    assert "Einsum" not in ops  # the CVPE linear attention as matrix products


@needs_onnx
@pytest.mark.parametrize("standard_ops", [False, True])
def test_vit_attention_exports_as_multi_head_attention_unless_standard_ops(standard_ops):
    """Depth Anything V2's attention block goes into the graph as ONNX Runtime's contrib
    com.microsoft.MultiHeadAttention (no score matrix), or with standard_ops as ONNX's own MatMul and
    Softmax; both give PyTorch's output in ONNX Runtime (6 heads of 64, 101 tokens)."""
    import onnxruntime as ort

    from monomvsnet.models.dinov2 import Attention

    block = Attention(384, 6)
    x = torch.randn(1, 101, 384)
    proto = onnx_proto(block, (x,), standard_ops)
    ops = [(n.domain, n.op_type) for n in proto.graph.node]
    fused = ("com.microsoft", "MultiHeadAttention")
    assert (fused not in ops) is standard_ops
    assert any(op == "Softmax" for _, op in ops) is standard_ops
    session = ort.InferenceSession(proto.SerializeToString(), providers=["CPUExecutionProvider"])
    (got,) = session.run(None, {session.get_inputs()[0].name: x.numpy()})
    with torch.no_grad():
        want = block(x).numpy()
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-6)


def test_sidecar_names_the_contrib_operator_unless_standard_ops():
    """A tool reading model.json learns whether the graph needs ONNX Runtime's contrib operator."""
    from monomvsnet.export.exporter import sidecar

    fused = sidecar(ModelConfig(), 5, 256, 320, ["depth"])["exporter"]["operators"]
    plain = sidecar(ModelConfig(), 5, 256, 320, ["depth"], standard_ops=True)["exporter"]["operators"]
    assert "com.microsoft.MultiHeadAttention" in fused
    assert "com.microsoft" not in plain and plain.startswith("ONNX opset")


@needs_onnx
@pytest.mark.parametrize("flag, standard", [([], False), (["--standard-ops"], True)])
def test_export_cli_passes_standard_ops(flag, standard, monkeypatch, tmp_path):
    """monomvsnet-export --standard-ops reaches export_onnx (the export itself is stubbed here)."""
    from monomvsnet.export import cli

    seen = {}

    def fake_export(model, path, views, height, width, standard_ops=False):
        seen["standard_ops"] = standard_ops
        return {"size_rule": "fixed"}

    monkeypatch.setattr(cli, "export_onnx", fake_export)
    args = ["--views", "2", "--height", "64", "--width", "64", "--out", str(tmp_path / "m.onnx"), *flag]
    assert export_cli(args) == 0
    assert seen == {"standard_ops": standard}


def test_finest_fpn_level_export_form_is_the_same_maths():
    """The exported finest FPN level (inner folded into out4, out4 of the upsampled map tap by tap, no
    64-channel full-resolution map) equals out4(inner3(c0) + up2(t1)) to float rounding, borders included
    (a non-square map, a non-zero lateral bias)."""
    from monomvsnet.models.fpn import FPN4, _lateral_conv3x3, _up2

    fpn = FPN4()
    torch.nn.init.normal_(fpn.inner3.bias)
    c0, t1 = torch.randn(1, 8, 40, 56), torch.randn(1, 64, 20, 28)
    with torch.no_grad():
        want = fpn.out4(fpn.inner3(c0) + _up2(t1))
        got = _lateral_conv3x3(fpn.inner3, fpn.out4, c0, t1)
    torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-5)


class _FourTerms(torch.nn.Module):
    """x * w0 + x * w1 + x * w2 + x * w3, summed by running_sum or by Python's left-to-right sum."""

    def __init__(self, running: bool) -> None:
        super().__init__()
        self.weights = torch.nn.Parameter(torch.randn(4, 1, 8, 1, 1))
        self.running = running

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        terms = (x * w for w in self.weights)
        return running_sum(terms) if self.running else sum(terms)


@needs_onnx
@pytest.mark.parametrize("running, most_alive", [(True, 2), (False, 4)])
def test_running_sum_makes_onnx_runtime_add_term_by_term(running, most_alive, tmp_path):
    """ONNX Runtime runs a plainly traced sum of 4 products with all 4 alive before the first addition,
    and running_sum's graph with at most 2 (the order of the runner's session, read from its profile);
    both give the left-to-right sum."""
    import onnxruntime as ort

    from monomvsnet.inference.onnx_network import session_options

    module = _FourTerms(running)
    x = torch.randn(1, 8, 16, 16)
    options = session_options(ort, threads=1)
    options.enable_profiling = True
    options.profile_file_prefix = str(tmp_path / "profile")
    session = ort.InferenceSession(onnx_proto(module, (x,)).SerializeToString(), options)
    (got,) = session.run(None, {session.get_inputs()[0].name: x.numpy()})
    events = json.loads(Path(session.end_profiling()).read_text())
    ops = [
        e["args"]["op_name"] for e in events if e.get("cat") == "Node" and e["name"].endswith("_kernel_time")
    ]
    assert sorted(ops) == ["Add"] * 3 + ["Mul"] * 4
    alive = [ops[: i + 1].count("Mul") - ops[: i + 1].count("Add") for i in range(len(ops))]
    assert max(alive) == most_alive, ops
    with torch.no_grad():
        want = x * module.weights[0]
        for w in module.weights[1:]:
            want = want + x * w  # left to right
    assert torch.equal(torch.from_numpy(got), want)


def test_linear_attention_export_form_is_the_same_maths():
    """The CVPE linear attention's exported form (batched matrix products instead of ONNX Runtime's slow
    Einsum) gives the einsum form's output to float rounding."""
    from monomvsnet.models import cvpe

    attention = cvpe.LinearAttention(64, 8)
    x, source = torch.randn(2, 300, 64), torch.randn(2, 200, 64)
    with torch.no_grad():
        want = attention(x, source)
        got = attention(x, source, exported=True)
    torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-6)


def _error_line(capsys) -> str:
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and "Traceback" not in err, err
    return err


@needs_onnx
def test_runner_session_memory_settings(tmp_path, monkeypatch):
    """The runner's session holds no memory pattern, shrinks its arena after every run (the peak RSS
    of repeated runs), stops the graph optimisations before the NCHWc layout (the 8-channel maps padded
    to 16) and trims the heap after the load, README "Export"; threads as asked. A one-node graph with a
    sidecar stands in for an export."""
    import onnx
    import onnxruntime as ort
    from onnx import TensorProto, helper

    from monomvsnet.export.exporter import sidecar
    from monomvsnet.utils.atomic import atomic_write_json

    x = helper.make_tensor_value_info("images", TensorProto.FLOAT, [1, 2, 3, 64, 64])
    y = helper.make_tensor_value_info("depth", TensorProto.FLOAT, [1, 2, 3, 64, 64])
    graph = helper.make_graph([helper.make_node("Identity", ["images"], ["depth"])], "g", [x], [y])
    path = tmp_path / "m.onnx"
    onnx.save(helper.make_model(graph, opset_imports=[helper.make_opsetid("", 18)]), path)
    atomic_write_json(path.with_suffix(".json"), sidecar(ModelConfig(), 2, 64, 64, ["depth"]))
    from monomvsnet.inference import onnx_network

    released = []
    monkeypatch.setattr(onnx_network, "release_free_memory", lambda: released.append(True))
    network = OnnxNetwork(path, threads=1)
    assert released == [True]  # the heap trimmed once, after the load
    options = network.session.get_session_options()
    assert not options.enable_mem_pattern
    assert options.enable_cpu_mem_arena
    assert options.graph_optimization_level == ort.GraphOptimizationLevel.ORT_ENABLE_EXTENDED
    assert (options.intra_op_num_threads, options.inter_op_num_threads) == (1, 1)
    assert network.run_options.get_run_config_entry("memory.enable_memory_arena_shrinkage") == "cpu:0"


@pytest.mark.parametrize(
    "args,expected",
    [
        (["--views", "1"], "--views 1: need a reference and at least one source"),
        (["--views", "40"], "at most 16"),
        (["--height", "500"], "multiples of 64 (e.g. 448x640"),
        (["--width", "0"], "positive multiples of 64"),
    ],
)
def test_bad_export_shape_is_a_one_line_error(args, expected, capsys, tmp_path):
    """An unsupported V or a size that is not a multiple of 64 is refused before any weights are read."""
    assert export_cli([*args, "--out", str(tmp_path / "m.onnx")]) == 2
    err = _error_line(capsys)
    assert err.startswith("monomvsnet-export: error: ") and expected in err
    assert not (tmp_path / "m.onnx").exists()


def test_torch_without_is_exporting_is_a_one_line_error(capsys, tmp_path, monkeypatch):
    """On a torch older than 2.7 (no torch.compiler.is_exporting) the exporter would trace the eager
    paths: monomvsnet-export refuses with one line naming the version it needs, before reading weights."""
    monkeypatch.delattr(torch.compiler, "is_exporting")
    assert (
        export_cli(["--checkpoint", str(tmp_path / "missing.ckpt"), "--out", str(tmp_path / "m.onnx")]) == 2
    )
    err = _error_line(capsys)
    assert "needs torch >= 2.7" in err and torch.__version__ in err
    assert not (tmp_path / "m.onnx").exists()


@needs_onnx
def test_checkpoint_that_does_not_fit_is_a_one_line_error(capsys, tmp_path):
    """An authors'-format checkpoint (no stored config) of another stage layout names the keys and fields;
    a file that is not a checkpoint names the file."""
    torch.manual_seed(0)
    state = MonoMVSNet(ModelConfig(group_channels=(8, 8, 8, 8))).state_dict()
    ckpt = tmp_path / "other.ckpt"
    torch.save({"epoch": 1, "model": state}, ckpt)
    assert export_cli(["--checkpoint", str(ckpt), "--out", str(tmp_path / "m.onnx")]) == 2
    err = _error_line(capsys)
    assert "reg.2.conv0.conv.weight" in err and "model.group_channels" in err
    text = tmp_path / "notes.ckpt"
    text.write_text("not a checkpoint")
    assert export_cli(["--checkpoint", str(text)]) == 2
    assert "notes.ckpt" in _error_line(capsys)
    assert export_cli(["model.nviews=5"]) == 2
    assert "nviews" in _error_line(capsys)


def test_package_works_without_onnx_and_says_what_to_install(tmp_path):
    """With onnx, onnxscript and onnxruntime unimportable the package (inference, export CLI, runner)
    imports; runtime=onnxruntime and monomvsnet-export fail with one line naming the extra."""
    model = tmp_path / "m.onnx"
    model.touch()
    out = tmp_path / "out"
    script = f"""
import sys
for name in ("onnx", "onnxruntime", "onnxscript"):
    sys.modules[name] = None  # "import name" raises ImportError
import monomvsnet, monomvsnet.inference.runner, monomvsnet.export.exporter, monomvsnet.inference.onnx_network
from monomvsnet.inference.cli import cli_main
from monomvsnet.export.cli import cli_main as export_main
run = ["dataset.root={tmp_path}", "output_dir={out}", "runtime=onnxruntime", "onnx_model={model}"]
print(cli_main(["--config", "generic_test", *run], prog="test.py"), export_main(["--out", "{model}"]))
"""
    env = {**os.environ, "PYTHONPATH": f"{REPO}{os.pathsep}{os.environ.get('PYTHONPATH', '')}"}
    proc = subprocess.run(
        [sys.executable, "-c", script], capture_output=True, text=True, env=env, cwd=tmp_path
    )
    assert proc.stdout.split() == ["2", "2"], proc.stderr
    errors = [line for line in proc.stderr.splitlines() if "error:" in line]
    assert len(errors) == 2, proc.stderr
    assert errors[0].startswith("test.py: error: runtime=onnxruntime needs onnxruntime")
    assert errors[1].startswith("monomvsnet-export: error: exporting needs the onnx extra")
    assert all('pip install "monomvsnet[onnx]"' in e for e in errors)
