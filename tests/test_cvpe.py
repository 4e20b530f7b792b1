"""CVPE camera matrices (monomvsnet.models.cvpe) against values computed by hand for a hand-built camera.

The camera: f = 2, principal point (4, 3), rotation of 90 degrees about z, t = (1, 2, 3)::

    K = [[2, 0, 4], [0, 2, 3], [0, 0, 1]]        R = [[0, -1, 0], [1, 0, 0], [0, 0, 1]]
    K^-1 = [[0.5, 0, -2], [0, 0.5, -1.5], [0, 0, 1]]

"inverse" is E^-1 K4^-1 = [[R^T K^-1, -R^T t], [0, 1]]. "legacy" scales the rows of K by the stage-1
width and height (w, h) = (10, 5) first, K' = [[20, 0, 40], [0, 10, 15], [0, 0, 1]], and gives
E K4'^-1 = [[R K'^-1, t], [0, 1]].
"""

import math

import pytest
import torch

from monomvsnet.models.cvpe import SourceEnhancer, image_to_world, sinusoidal_position_encoding
from monomvsnet.models.execution import ExecutionPolicy

K = torch.tensor([[2.0, 0.0, 4.0], [0.0, 2.0, 3.0], [0.0, 0.0, 1.0]], dtype=torch.float64)
E = torch.tensor(
    [[0.0, -1.0, 0.0, 1.0], [1.0, 0.0, 0.0, 2.0], [0.0, 0.0, 1.0, 3.0], [0.0, 0.0, 0.0, 1.0]],
    dtype=torch.float64,
)
SIZE = (5, 10)  # (h, w)
INVERSE = torch.tensor(
    [[0.0, 0.5, -1.5, -2.0], [-0.5, 0.0, 2.0, 1.0], [0.0, 0.0, 1.0, -3.0], [0.0, 0.0, 0.0, 1.0]],
    dtype=torch.float64,
)
LEGACY = torch.tensor(
    [[0.0, -0.1, 1.5, 1.0], [0.05, 0.0, -2.0, 2.0], [0.0, 0.0, 1.0, 3.0], [0.0, 0.0, 0.0, 1.0]],
    dtype=torch.float64,
)


def test_inverse_is_the_hand_computed_image_to_world_matrix():
    """mode "inverse" equals E^-1 K4^-1 worked out by hand (module docstring)."""
    torch.testing.assert_close(image_to_world(K[None], E[None], SIZE, "inverse")[0], INVERSE)


def test_inverse_maps_a_pixel_and_depth_to_its_world_point():
    """[u d, v d, d, 1] goes to the world point: the principal point (4, 3) at depth 2 is the camera point
    (0, 0, 2), i.e. the world point R^T ((0, 0, 2) - t) = (-2, 1, -1)."""
    i2w = image_to_world(K[None], E[None], SIZE, "inverse")[0]
    world = i2w @ torch.tensor([8.0, 6.0, 2.0, 1.0], dtype=torch.float64)
    torch.testing.assert_close(world, torch.tensor([-2.0, 1.0, -1.0, 1.0], dtype=torch.float64))
    cam = E @ world  # and back into the camera
    torch.testing.assert_close(cam, torch.tensor([0.0, 0.0, 2.0, 1.0], dtype=torch.float64))


def test_legacy_is_the_hand_computed_pre_fix_matrix():
    """mode "legacy" equals E K4'^-1 with K's rows scaled by w and h (module docstring); it depends on the
    stage-1 size, "inverse" does not."""
    torch.testing.assert_close(image_to_world(K[None], E[None], SIZE, "legacy")[0], LEGACY)
    other = image_to_world(K[None], E[None], (8, 16), "legacy")[0]
    assert not torch.allclose(other, LEGACY)
    torch.testing.assert_close(image_to_world(K[None], E[None], (8, 16), "inverse")[0], INVERSE)


def test_modes_are_batched_and_leave_the_inputs_alone():
    """A batch of cameras gives one matrix per camera (here K scaled by 2: the inverse's first two
    columns halve); K and E are not modified."""
    Ks = torch.stack([K, torch.diag(torch.tensor([2.0, 2.0, 1.0], dtype=torch.float64)) @ K])
    Es = torch.stack([E, E])
    K_before, E_before = Ks.clone(), Es.clone()
    for mode in ("inverse", "legacy"):
        out = image_to_world(Ks, Es, SIZE, mode)
        assert out.shape == (2, 4, 4)
        torch.testing.assert_close(out[0], INVERSE if mode == "inverse" else LEGACY)
    torch.testing.assert_close(image_to_world(Ks, Es, SIZE, "inverse")[1, :3, :2], INVERSE[:3, :2] / 2)
    assert torch.equal(Ks, K_before) and torch.equal(Es, E_before)


def test_unknown_mode_is_an_error():
    with pytest.raises(ValueError, match="unknown cvpe_camera mode 'transpose'"):
        image_to_world(K[None], E[None], SIZE, "transpose")


@pytest.mark.parametrize("mode", ["inverse", "legacy"])
def test_encoder_gets_each_direction_its_target_camera(mode):
    """In eval mode the camera encoder sees, for the B*S volumes warped onto the sources, each source's
    matrix, then for the B*S volumes warped onto the reference, the reference's, in that mode."""
    torch.manual_seed(0)
    B, V, C, h, w = 2, 3, 16, 4, 6
    enhancer = SourceEnhancer(d_model=C, heads=2, pairs=1, planes=2, camera_mode=mode).eval()
    seen = []
    encoder = enhancer.FMT_with_CVPE.cam_encode
    gate = encoder.camera_gate
    encoder.camera_gate = lambda camera: seen.append(camera.clone()) or gate(camera)
    K1 = K.float().expand(B, V, 3, 3).clone()
    K1[:, :, 0, 0] = torch.arange(1.0, B * V + 1).view(B, V)  # a different camera per view
    Es = E.float().expand(B, V, 4, 4).clone()
    src = [torch.randn(B, V - 1, C, h, w)]
    with torch.no_grad():
        enhancer(torch.randn(B, C, h, w), src, K1, Es, torch.tensor([[1.0, 10.0]] * B))
    (cameras,) = seen
    i2w = image_to_world(K1.reshape(-1, 3, 3), Es.reshape(-1, 4, 4), (h, w), mode).view(B, V, 4, 4)
    expected = torch.cat([i2w[:, 1:].reshape(-1, 4, 4), i2w[:, :1].expand(B, V - 1, 4, 4).reshape(-1, 4, 4)])
    torch.testing.assert_close(cameras, expected)


def test_position_encoding_hand_values():
    """Channels 4k..4k+3 are sin/cos of w_k x and w_k y with 1-based x, y; w_0 = 1, w_1 = 10000^(-1/2)
    for C = 8."""
    pe = sinusoidal_position_encoding(8, 2, 3)
    assert pe.shape == (8, 2, 3)
    x, y = 3.0, 2.0  # the last column and row
    w1 = 10000.0**-0.5
    expected = [math.sin(x), math.cos(x), math.sin(y), math.cos(y)]
    expected += [math.sin(w1 * x), math.cos(w1 * x), math.sin(w1 * y), math.cos(w1 * y)]
    torch.testing.assert_close(pe[:, 1, 2], torch.tensor(expected, dtype=torch.float32))


def test_exported_form_one_encoder_call_per_volume_is_the_same_maths():
    """While exported, the eval-mode CVPE calls the camera encoder once per warped volume (one volume
    alive at a time in ONNX Runtime) instead of once over all of them: the same enhanced source
    features to float rounding, pairs in the same order (batch 2, 3 sources, BatchNorm statistics set)."""
    torch.manual_seed(0)
    B, V, C, h, w = 2, 4, 16, 4, 6
    enhancer = SourceEnhancer(d_model=C, heads=2, pairs=1, planes=2).eval()
    for module in enhancer.modules():
        if isinstance(module, torch.nn.modules.batchnorm._BatchNorm):
            module.running_mean.normal_()
            module.running_var.uniform_(0.5, 2.0)
    K1 = K.float().expand(B, V, 3, 3).clone()
    K1[:, :, 0, 2] += torch.arange(B * V, dtype=torch.float32).view(B, V)  # a different camera per view
    Es = E.float().expand(B, V, 4, 4).clone()
    Es[:, :, 0, 3] += torch.linspace(0.0, 0.3, B * V).view(B, V)
    inputs = (
        torch.randn(B, C, h, w),
        [torch.randn(B, V - 1, C, h, w)],
        K1,
        Es,
        torch.tensor([[1.0, 10.0]] * B),
    )
    with torch.no_grad():
        (want,) = enhancer(*inputs, ExecutionPolicy(lean=True))
        (got,) = enhancer(*inputs, ExecutionPolicy(lean=True, export=True))
    torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-5)
