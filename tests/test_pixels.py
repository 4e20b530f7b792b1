"""uint8 images: the loaders hand un-augmented views over as the files' pixels, the network converts them
where it reads a view (monomvsnet.utils.pixels), and the outputs equal those of the float images exactly."""

import numpy as np
import pytest
import torch
from helpers import make_inputs

from monomvsnet import ModelConfig, MonoMVSNet
from monomvsnet.data.common import to_float_image
from monomvsnet.models.execution import RuntimeSettings
from monomvsnet.utils.pixels import PIXEL_SCALE, check_image_dtype, uint8_image, unit_images

H, W = 128, 192


def test_unit_images_is_the_loaders_conversion_for_every_pixel_value():
    """For each of the 256 values, the network's conversion (torch, float32) gives the loaders'
    to_float_image (NumPy) bit for bit; PIXEL_SCALE is the float32 nearest 1/255; floats pass unchanged."""
    values = np.arange(256, dtype=np.uint8).reshape(16, 16, 1).repeat(3, axis=2)
    ours = unit_images(torch.from_numpy(values.transpose(2, 0, 1).copy()))
    assert ours.dtype == torch.float32
    np.testing.assert_array_equal(ours.numpy().transpose(1, 2, 0), to_float_image(values))
    assert PIXEL_SCALE == float(np.float32(1 / 255)) and PIXEL_SCALE != 1 / 255
    x = torch.rand(3, 4, 4)
    assert unit_images(x) is x


def test_uint8_image_gives_the_pixels_back():
    """uint8_image of a uint8 image is its pixels in [H, W, 3]; of its float conversion, the same pixels."""
    pixels = torch.randint(0, 256, (3, 5, 7), dtype=torch.uint8, generator=torch.Generator().manual_seed(0))
    expected = pixels.permute(1, 2, 0)
    assert torch.equal(uint8_image(pixels), expected)
    assert torch.equal(uint8_image(unit_images(pixels)), expected)


def test_other_dtypes_are_refused_with_the_input_named():
    """An integer image other than uint8 is a ValueError naming the input and the dtype (forward too)."""
    expected = r"edge_images: expected uint8 pixels or floats in \[0, 1\], got torch.int32"
    with pytest.raises(ValueError, match=expected):
        check_image_dtype(torch.zeros(3, 2, 2, dtype=torch.int32), "edge_images")
    images, K, E, depth_range = make_inputs(1, 2, 64, 64)
    model = MonoMVSNet(ModelConfig(ndepths=(8, 8, 4, 4))).eval()
    with torch.no_grad(), pytest.raises(ValueError, match="images: .*got torch.int64"):
        model((images * 255).long(), K, E, depth_range)


@pytest.fixture(scope="module")
def paths(one_torch_thread):
    """One set of weights on the three CPU paths: batched, per source, per source with streamed sources."""
    torch.manual_seed(0)
    models = {}
    for name, settings in {
        "batched": RuntimeSettings(fpn_decode_chunk=1000),
        "per_source": RuntimeSettings(fpn_decode_chunk=1),
        "streamed": RuntimeSettings(fpn_decode_chunk=1, stream_sources=True),
    }.items():
        model = MonoMVSNet(ModelConfig()).eval()
        if models:
            model.load_state_dict(next(iter(models.values())).state_dict())
        model.runtime = settings
        models[name] = model
    return models


@pytest.mark.parametrize("path", ["batched", "per_source", "streamed"])
def test_uint8_images_give_the_outputs_of_their_float_conversion_bit_for_bit(paths, path):
    """On each path, uint8 images (and a uint8 edge image) give every output of their to_float_image
    conversion exactly (torch.equal): depth, confidence, the priors and each stage's volume."""
    images, K, E, depth_range = make_inputs(1, 4, H, W, seed=3)
    pixels = (images * 255).round().to(torch.uint8)
    floats = torch.from_numpy(to_float_image(pixels.permute(0, 1, 3, 4, 2).numpy())).permute(0, 1, 4, 2, 3)
    model = paths[path]
    with torch.no_grad():
        assert model.execution_policy(pixels).per_source == (path != "batched")
        a = model(pixels, K, E, depth_range, edge_images=pixels[:, 0])
        b = model(floats.contiguous(), K, E, depth_range, edge_images=floats[:, 0].contiguous())
    for key in ("depth", "confidence", "depth_expectation", "mono_depth", "edge"):
        assert torch.equal(a[key], b[key]), key
    for s, (x, y) in enumerate(zip(a["stages"], b["stages"])):
        assert torch.equal(x["prob_volume"], y["prob_volume"]), s
