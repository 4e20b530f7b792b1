"""The public API (``monomvsnet.__all__``): ``load_model`` is a thin front over the one builder, and
``import monomvsnet`` loads no torch until a name that needs it is used."""

import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

import monomvsnet
from monomvsnet import ModelConfig, MonoMVSNet
from monomvsnet.config.io import ConfigError
from monomvsnet.config.sections import WeightsSection
from monomvsnet.models.checkpoint import build_model, save_model_checkpoint

REPO = Path(__file__).resolve().parents[1]
# No Depth Anything V2 and no TEED: a checkpoint small enough to save and load in a test.
LIGHT = ModelConfig(use_mono_feature=False, mono_sampling=False, return_mono_depth=False, attn_temp=3.0)


def small_inputs(V: int = 3, H: int = 64, W: int = 64) -> tuple[torch.Tensor, ...]:
    """Random images and a row of cameras along x (translations in the unit of the depth range)."""
    g = torch.Generator().manual_seed(0)
    images = torch.rand(1, V, 3, H, W, generator=g)
    K = torch.tensor([[80.0, 0.0, W / 2], [0.0, 80.0, H / 2], [0.0, 0.0, 1.0]]).expand(1, V, 3, 3).clone()
    E = torch.eye(4).expand(1, V, 4, 4).clone()
    E[:, :, 0, 3] = -0.2 * torch.arange(V, dtype=torch.float32)
    return images, K, E, torch.tensor([[2.0, 6.0]])


@pytest.fixture
def checkpoint_file(tmp_path):
    torch.manual_seed(0)
    path = tmp_path / "ours.ckpt"
    save_model_checkpoint(MonoMVSNet(LIGHT), path)
    return path


def test_load_model_is_the_builder_with_inference_rules(checkpoint_file):
    """load_model(checkpoint) gives what build_model gives for it: the stored config, the same weights,
    equal outputs, in eval mode; a model override is set over the stored config."""
    loaded = monomvsnet.load_model(checkpoint_file)
    built = build_model(weights=WeightsSection(checkpoint=str(checkpoint_file))).eval()
    assert not loaded.training and loaded.config == built.config == LIGHT
    state = built.state_dict()
    assert all(torch.equal(v, state[k]) for k, v in loaded.state_dict().items())
    with torch.inference_mode():
        a, b = loaded(*small_inputs()), built(*small_inputs())
    assert torch.equal(a["depth"], b["depth"]) and torch.equal(a["confidence"], b["confidence"])
    over = monomvsnet.load_model(checkpoint_file, model={"ndepths": [16, 8, 4, 4]})
    assert over.config.ndepths == (16, 8, 4, 4) and over.config.attn_temp == 3.0  # the rest: stored


def test_load_model_refuses_no_weights_and_a_bad_field(checkpoint_file):
    """No checkpoint without random=True, and an unknown model field, are ConfigErrors naming the key."""
    with pytest.raises(ConfigError, match=r"no weights: set weights\.checkpoint=") as err:
        monomvsnet.load_model()
    assert err.value.key == "weights.checkpoint"
    with pytest.raises(ConfigError, match=r"model\.ndepth\b") as err:
        monomvsnet.load_model(checkpoint_file, model={"ndepth": [8, 8, 4, 4]})
    assert err.value.key == "model.ndepth"
    torch.manual_seed(5)
    reference = MonoMVSNet(LIGHT)
    untrained = monomvsnet.load_model(random=True, seed=5, model=LIGHT.to_dict())
    assert all(torch.equal(v, reference.state_dict()[k]) for k, v in untrained.state_dict().items())


def test_public_names_are_all_and_import_loads_no_torch():
    """``__all__`` lists the public names, each resolves; ``import monomvsnet`` (and an internal module
    such as the config io) loads torch only when MonoMVSNet or load_model is first used."""
    assert sorted(monomvsnet.__all__) == ["ModelConfig", "MonoMVSNet", "load_model"]
    code = (
        "import sys\n"
        "import monomvsnet, monomvsnet.config.io\n"
        "assert 'torch' not in sys.modules, 'torch loaded by import monomvsnet'\n"
        "load = monomvsnet.load_model\n"
        "assert 'torch' in sys.modules and callable(load)\n"
        "assert all(hasattr(monomvsnet, name) for name in monomvsnet.__all__)\n"
    )
    env = {**os.environ, "PYTHONPATH": f"{REPO}{os.pathsep}{os.environ.get('PYTHONPATH', '')}"}
    proc = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
