"""Tests for the camera geometry and the plane-sweep warp (monomvsnet/geometry.py).

Convention under test (module docstring): extrinsics are camera-from-world, pixel ``(u, v)`` has its
centre at integer coordinates, ``P = [[K E[:3, :4]], [E[3]]]`` and the warp samples the source at
the projection of ``P_ref^-1 (u d, v d, d, 1)``.
"""

import math

import pytest
import torch
import torch.nn.functional as F

from monomvsnet.geometry import (
    backproject,
    check_shape,
    cpu_channel_groups,
    gather_bilinear,
    plane_sweep_grid,
    plane_sweep_warp,
    project,
    projection_matrix,
    relative_projection,
    sample_at_pixels,
    scale_intrinsics,
)


def _K(fx, fy, cx, cy, dtype=torch.float64):
    return torch.tensor([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]], dtype=dtype)


def _E(R=None, t=(0.0, 0.0, 0.0), dtype=torch.float64):
    E = torch.eye(4, dtype=dtype)
    if R is not None:
        E[:3, :3] = R.to(dtype)
    E[:3, 3] = torch.tensor(t, dtype=dtype)
    return E


def _rodrigues(axis, angle, dtype=torch.float64):
    """Rotation matrix of ``angle`` radians about ``axis``."""
    k = torch.tensor(axis, dtype=dtype)
    k = k / k.norm()
    Kx = torch.tensor([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]], dtype=dtype)
    return torch.eye(3, dtype=dtype) + math.sin(angle) * Kx + (1 - math.cos(angle)) * Kx @ Kx


def _rel(K_src, E_src, K_ref, E_ref):
    """Batched (B=1) relative projection P_src P_ref^-1."""
    return relative_projection(projection_matrix(K_src, E_src), projection_matrix(K_ref, E_ref))[None]


def _planes(depths, H, W, dtype=torch.float64):
    return torch.tensor(depths, dtype=dtype).view(1, -1, 1, 1).expand(1, len(depths), H, W).contiguous()


# ---------------------------------------------------------------- plane-sweep warp, known answers


@pytest.mark.parametrize("dtype,atol", [(torch.float64, 1e-10), (torch.float32, 1e-5)])
def test_identity_cameras_warp_image_onto_itself(dtype, atol):
    """Same K and E for reference and source: every depth plane is the source itself, borders included."""
    H, W = 6, 9
    src = torch.rand(2, 3, H, W, dtype=dtype)
    K = _K(100.0, 110.0, 4.0, 2.5, dtype)
    E = _E(_rodrigues((1.0, 2.0, 0.5), 0.4), (0.3, -0.2, 1.5), dtype)
    rel = _rel(K, E, K, E).expand(2, 4, 4)
    depth = _planes([0.5, 1.0, 37.0, 1000.0], H, W, dtype).expand(2, 4, H, W)
    out = plane_sweep_warp(src, rel, depth)
    assert out.shape == (2, 3, 4, H, W)
    for d in range(4):
        torch.testing.assert_close(out[:, :, d], src, rtol=0, atol=atol)


def test_x_translation_integer_shift():
    """Source centre at world x=+t, fronto-parallel plane at depth d: warped[x] = src[x - fx t / d].

    E_src = [I | (-t, 0, 0)] so X_src = X_world - (t, 0, 0): a world point seen at column u in the
    reference is seen at u - fx t / d in the source (fx=100, t=10, d=250 -> 4 px). Columns whose
    source position falls left of the image are zero.
    """
    H, W, shift = 5, 12, 4
    K = _K(100.0, 100.0, 5.5, 2.0)
    rel = _rel(K, _E(t=(-10.0, 0.0, 0.0)), K, _E())
    src = torch.rand(1, 2, H, W, dtype=torch.float64)
    out = plane_sweep_warp(src, rel, _planes([250.0], H, W))[:, :, 0]
    torch.testing.assert_close(out[..., shift:], src[..., : W - shift], rtol=0, atol=1e-10)
    assert torch.all(out[..., :shift] == 0)


def test_x_translation_integer_shift_float32():
    """The same 4-pixel shift holds in float32 (the dtype the network runs in), to 1e-5."""
    H, W, shift = 5, 12, 4
    K = _K(100.0, 100.0, 5.5, 2.0, torch.float32)
    rel = _rel(K, _E(t=(-10.0, 0.0, 0.0), dtype=torch.float32), K, _E(dtype=torch.float32))
    src = torch.rand(1, 2, H, W)
    out = plane_sweep_warp(src, rel, _planes([250.0], H, W, torch.float32))[:, :, 0]
    torch.testing.assert_close(out[..., shift:], src[..., : W - shift], rtol=0, atol=1e-5)


def test_x_translation_fractional_shift_is_linear_interpolation():
    """A 1.3 px shift (fx=100, t=1.3, d=100) gives 0.7 src[x-1] + 0.3 src[x-2] (bilinear by hand)."""
    H, W = 4, 10
    K = _K(100.0, 100.0, 4.5, 1.5)
    rel = _rel(K, _E(t=(-1.3, 0.0, 0.0)), K, _E())
    src = torch.rand(1, 1, H, W, dtype=torch.float64)
    out = plane_sweep_warp(src, rel, _planes([100.0, 200.0], H, W))
    expected = 0.7 * src[..., 1 : W - 1] + 0.3 * src[..., 0 : W - 2]
    torch.testing.assert_close(out[:, :, 0, :, 2:], expected, rtol=0, atol=1e-10)
    # Second plane: 0.65 px shift -> 0.35 src[x] + 0.65 src[x-1].
    expected2 = 0.35 * src[..., 1:] + 0.65 * src[..., :-1]
    torch.testing.assert_close(out[:, :, 1, :, 1:], expected2, rtol=0, atol=1e-10)


def test_y_translation_shifts_rows():
    """Source centre at world y=+t shifts rows the same way (fy=50, t=4, d=100 -> 2 rows)."""
    H, W = 7, 5
    K = _K(80.0, 50.0, 2.0, 3.0)
    rel = _rel(K, _E(t=(0.0, -4.0, 0.0)), K, _E())
    src = torch.rand(1, 1, H, W, dtype=torch.float64)
    out = plane_sweep_warp(src, rel, _planes([100.0], H, W))[:, :, 0]
    torch.testing.assert_close(out[..., 2:, :], src[..., : H - 2, :], rtol=0, atol=1e-10)


def _texture(X):
    """A smooth analytic texture of world points ``[..., 3]``."""
    x, y, z = X.unbind(-1)
    return torch.sin(2.0 * x + 1.3 * y) + 0.5 * torch.cos(1.7 * y - 0.9 * x + 0.5 * z)


def _render_plane(K, E, n, c, H, W):
    """Ray-plane intersection with {X : n.X = c}: returns (texture image [H, W], depth [H, W])."""
    v, u = torch.meshgrid(torch.arange(H, dtype=K.dtype), torch.arange(W, dtype=K.dtype), indexing="ij")
    pix = torch.stack([u, v, torch.ones_like(u)], -1)  # H,W,3
    rays_cam = pix @ torch.inverse(K).T  # z component 1 -> scale = depth
    world_T_cam = torch.inverse(E)
    R, C = world_T_cam[:3, :3], world_T_cam[:3, 3]
    rays_world = rays_cam @ R.T
    depth = (c - n @ C) / (rays_world @ n)
    X = C + rays_world * depth.unsqueeze(-1)
    return _texture(X), depth


def test_textured_plane_warps_onto_reference():
    """A tilted textured plane seen by two rotated cameras: warping the source with the true per-pixel
    plane depth reproduces the reference image where the source sees the plane; a wrong depth does not.
    """
    H, W = 48, 64
    K_ref = _K(80.0, 80.0, 31.5, 23.5)
    K_src = _K(90.0, 85.0, 30.0, 25.0)
    E_ref = _E(_rodrigues((0.2, 1.0, 0.1), 0.15), (0.2, -0.1, 0.3))
    E_src = _E(_rodrigues((0.3, 1.0, -0.4), 0.2), (-0.2, 0.1, 0.1))
    n = torch.tensor([0.1, -0.2, 1.0], dtype=torch.float64)
    n = n / n.norm()
    c = 5.0
    ref_img, ref_depth = _render_plane(K_ref, E_ref, n, c, H, W)
    src_img, _ = _render_plane(K_src, E_src, n, c, H, W)
    assert torch.all(ref_depth > 0)

    rel = _rel(K_src, E_src, K_ref, E_ref)
    warped = plane_sweep_warp(src_img[None, None], rel, ref_depth[None, None])[0, 0, 0]

    # Visibility: the plane point projects strictly inside the source image.
    pts = backproject(ref_depth[None], K_ref[None], E_ref[None]).reshape(1, -1, 3)
    uv, z = project(pts, K_src[None], E_src[None])
    uv, z = uv[0].reshape(H, W, 2), z[0].reshape(H, W)
    visible = (uv[..., 0] >= 0) & (uv[..., 0] <= W - 1) & (uv[..., 1] >= 0) & (uv[..., 1] <= H - 1) & (z > 0)
    assert visible.float().mean() > 0.6
    err = (warped - ref_img).abs()[visible]
    assert err.max() < 1e-2

    wrong = plane_sweep_warp(src_img[None, None], rel, 1.1 * ref_depth[None, None])[0, 0, 0]
    assert (wrong - ref_img).abs()[visible].max() > 0.1


# ---------------------------------------------------------------- backproject / project


def _random_camera(seed, B):
    g = torch.Generator().manual_seed(seed)
    K = torch.stack(
        [_K(*(torch.rand(4, generator=g, dtype=torch.float64) * 40 + 40).tolist()) for _ in range(B)]
    )
    E = torch.stack(
        [
            _E(
                _rodrigues(tuple(torch.randn(3, generator=g).tolist()), 0.3),
                tuple((torch.randn(3, generator=g) * 0.3).tolist()),
            )
            for _ in range(B)
        ]
    )
    return K, E


def test_backproject_then_project_is_identity():
    """project(backproject(depth)) in the same camera returns the pixel grid and the depth itself."""
    B, H, W = 2, 4, 6
    K, E = _random_camera(1, B)
    depth = torch.rand(B, H, W, dtype=torch.float64) * 5 + 1
    uv, z = project(backproject(depth, K, E).reshape(B, -1, 3), K, E)
    v, u = torch.meshgrid(
        torch.arange(H, dtype=torch.float64), torch.arange(W, dtype=torch.float64), indexing="ij"
    )
    grid = torch.stack([u, v], -1).reshape(1, -1, 2).expand(B, -1, -1)
    torch.testing.assert_close(uv, grid, rtol=0, atol=1e-9)
    torch.testing.assert_close(z, depth.reshape(B, -1), rtol=1e-12, atol=0)


def test_backproject_known_answer():
    """Pixel (u, v) at depth d with identity extrinsics is ((u - cx) d / fx, (v - cy) d / fy, d)."""
    K = _K(100.0, 50.0, 1.0, 0.5)[None]
    depth = torch.full((1, 2, 3), 10.0, dtype=torch.float64)
    depth[0, 1, 2] = 20.0
    pts = backproject(depth, K, _E()[None])
    torch.testing.assert_close(pts[0, 1, 2], torch.tensor([0.2, 0.2, 20.0], dtype=torch.float64))
    torch.testing.assert_close(pts[0, 0, 0], torch.tensor([-0.1, -0.1, 10.0], dtype=torch.float64))
    # A camera translated by E = [I | t] sees the world shifted by -t.
    pts_t = backproject(depth, K, _E(t=(1.0, 2.0, 3.0))[None])
    torch.testing.assert_close(pts_t, pts - torch.tensor([1.0, 2.0, 3.0], dtype=torch.float64))


def test_plane_sweep_grid_matches_explicit_reprojection():
    """plane_sweep_grid's source coordinates equal project(backproject(d, ref), src) at every plane."""
    B, H, W = 2, 5, 7
    K_ref, E_ref = _random_camera(2, B)
    K_src, E_src = _random_camera(3, B)
    depth = torch.rand(B, 3, H, W, dtype=torch.float64) * 4 + 2
    rel = relative_projection(projection_matrix(K_src, E_src), projection_matrix(K_ref, E_ref))
    grid = plane_sweep_grid(rel, depth)
    assert grid.shape == (B, 3, H, W, 2)
    for d in range(3):
        pts = backproject(depth[:, d], K_ref, E_ref).reshape(B, -1, 3)
        uv, _ = project(pts, K_src, E_src)
        torch.testing.assert_close(grid[:, d], uv.reshape(B, H, W, 2), rtol=0, atol=1e-8)


def test_projection_matrix_layout():
    """P has K E[:3, :4] on top and E's last row at the bottom; E is not modified."""
    K = _K(2.0, 3.0, 4.0, 5.0)
    E = _E(_rodrigues((0.0, 0.0, 1.0), 0.5), (1.0, 2.0, 3.0))
    E_before = E.clone()
    P = projection_matrix(K, E)
    torch.testing.assert_close(P[:3], K @ E[:3])
    torch.testing.assert_close(P[3], torch.tensor([0.0, 0.0, 0.0, 1.0], dtype=torch.float64))
    assert torch.equal(E, E_before)


# ---------------------------------------------------------------- small helpers


def test_scale_intrinsics_scales_first_two_rows_only():
    """scale_intrinsics multiplies rows 0 and 1 only and leaves row 2 and the input unchanged."""
    K = torch.tensor([[100.0, 2.0, 50.0], [0.0, 120.0, 40.0], [0.5, 0.25, 1.0]])
    K_before = K.clone()
    got = scale_intrinsics(K, 0.25)
    expected = torch.tensor([[25.0, 0.5, 12.5], [0.0, 30.0, 10.0], [0.5, 0.25, 1.0]])
    assert torch.equal(got, expected)
    assert torch.equal(K, K_before)
    batched = scale_intrinsics(torch.stack([K, 2 * K]), 0.5)
    assert torch.equal(batched[1, :2], K[:2])
    assert torch.equal(batched[1, 2], 2 * K[2])


def test_check_shape_accepts_matching_shapes():
    """check_shape returns silently for correct shapes, with ints and repeated string dims."""
    check_shape(torch.zeros(2, 3, 4, 4), ["B", 3, "H", "H"], "feat")
    check_shape(torch.zeros(1, 4, 4), ["B", 4, 4], "E")


@pytest.mark.parametrize(
    "shape,dims",
    [
        ((2, 3, 4), ["B", 3, "H", "W"]),  # wrong number of dims
        ((2, 5, 4, 4), ["B", 3, "H", "W"]),  # wrong fixed size
        ((2, 3, 4, 5), ["B", 3, "H", "H"]),  # inconsistent named dim
    ],
)
def test_check_shape_raises_naming_the_variable(shape, dims):
    """A mismatch raises ValueError whose message names the variable."""
    with pytest.raises(ValueError, match="my_tensor"):
        check_shape(torch.zeros(shape), dims, "my_tensor")


# ---------------------------------------------------------------- gradients


def test_plane_sweep_warp_gradcheck_wrt_source():
    """float64 gradcheck of plane_sweep_warp w.r.t. the source map (1x2x3x5, fractional positions)."""
    H, W = 3, 5
    K = _K(10.0, 12.0, 2.0, 1.0)
    rel = _rel(K, _E(_rodrigues((0.0, 1.0, 0.2), 0.05), (-0.37, 0.21, 0.05)), K, _E())
    depth = _planes([3.0, 7.0], H, W)
    src = torch.rand(1, 2, H, W, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda s: plane_sweep_warp(s, rel, depth), (src,))


def test_plane_sweep_warp_no_gradient_to_depth():
    """The sampling grid carries no gradient: depth and cameras never receive one."""
    H, W = 3, 5
    K = _K(10.0, 12.0, 2.0, 1.0)
    rel = _rel(K, _E(t=(-0.37, 0.0, 0.0)), K, _E()).requires_grad_(True)
    depth = _planes([3.0, 7.0], H, W).requires_grad_(True)
    src = torch.rand(1, 2, H, W, dtype=torch.float64)
    assert not plane_sweep_warp(src, rel, depth).requires_grad
    src.requires_grad_(True)
    plane_sweep_warp(src, rel, depth).sum().backward()
    assert src.grad is not None and depth.grad is None and rel.grad is None


@pytest.mark.parametrize("dtype, atol", [(torch.float64, 1e-12), (torch.float32, 2e-6)])
def test_gather_bilinear_equals_grid_sample(dtype, atol):
    """The exported warp (four gathers) equals grid_sample(bilinear, zeros, align_corners=True) at points
    inside the map, on its border, on pixel centres, just outside and far outside, for each batch element."""
    g = torch.Generator().manual_seed(0)
    B, C, Hs, Ws = 2, 5, 7, 9
    src = torch.randn(B, C, Hs, Ws, generator=g, dtype=dtype)
    inside = torch.rand(B, 6, 8, 2, generator=g, dtype=dtype) * 2 - 1
    border = torch.tensor(
        [[-1.0, -1.0], [1.0, 1.0], [-1.0, 0.3], [0.2, 1.0], [1.0, -0.7], [0.0, 0.0]], dtype=dtype
    )
    centres = torch.tensor([[2 / (Ws - 1) - 1, 4 / (Hs - 1) - 1], [1.0, -1.0]], dtype=dtype)
    near = torch.tensor(
        [[-1.1, 0.0], [1.1, 0.5], [0.3, -1.2], [-0.4, 1.15], [1.3, 1.3], [-1.01, -1.01]], dtype=dtype
    )
    far = torch.tensor([[-5.0, 0.0], [0.0, 7.0], [40.0, -30.0], [-3.0, -3.0]], dtype=dtype)
    extra = torch.cat([border, centres, near, far]).expand(B, 1, -1, 2)
    grid = torch.cat([inside.reshape(B, 1, -1, 2), extra], dim=2)
    expected = F.grid_sample(src, grid, mode="bilinear", padding_mode="zeros", align_corners=True)
    torch.testing.assert_close(gather_bilinear(src, grid), expected, rtol=0, atol=atol)
    assert (gather_bilinear(src, grid)[..., -4:] == 0).all()


@pytest.mark.parametrize(
    "batch, channels_last, threads, groups",
    [
        (1, False, 4, 4),
        (1, True, 4, 4),
        (1, False, 3, 2),
        (2, False, 4, 2),
        (2, True, 4, 1),
        (2, False, 2, 1),
    ],
)
def test_warp_in_channel_groups_is_bit_identical(monkeypatch, batch, channels_last, threads, groups):
    """On the CPU, sample_at_pixels warps the channels in groups (one batch element each, so that
    grid_sample's batch-parallel kernel uses the threads); the output and the source gradient are those of
    one plain grid_sample call, bit for bit, for the standard and the channels-last layout. The group
    count is the largest divisor of C up to ceil(threads / B), 1 where the groups would not be a view."""
    g = torch.Generator().manual_seed(0)
    C, Hs, Ws, D, H, W = 8, 11, 13, 3, 9, 10
    src = torch.randn(batch, C, Hs, Ws, generator=g)
    if channels_last:
        src = src.contiguous(memory_format=torch.channels_last)
    uv = torch.rand(batch, D, H, W, 2, generator=g) * torch.tensor([Ws + 3.0, Hs + 3.0]) - 1.5
    grad_out = torch.randn(batch, C, D, H, W, generator=g)
    monkeypatch.setattr(torch, "get_num_threads", lambda: threads)
    assert cpu_channel_groups(src, uv) == groups

    def run(warp):
        s = src.clone().requires_grad_(True)
        out = warp(s)
        out.backward(grad_out)
        return out, s.grad

    norm = torch.tensor([(Ws - 1) / 2, (Hs - 1) / 2])
    grid = (uv / norm - 1).reshape(batch, D * H, W, 2)
    plain = run(lambda s: F.grid_sample(s, grid, align_corners=True).view(batch, C, D, H, W))
    ours = run(lambda s: sample_at_pixels(s, uv))
    assert torch.equal(ours[0], plain[0]) and torch.equal(ours[1], plain[1])


def test_no_channel_groups_when_the_grid_needs_a_gradient():
    """A grid that needs a gradient is sampled in one call (its gradient would be summed over groups)."""
    src, uv = torch.rand(1, 8, 5, 6), torch.rand(1, 2, 5, 6, 2)
    assert cpu_channel_groups(src, uv, threads=4) == 4
    assert cpu_channel_groups(src, uv.requires_grad_(True), threads=4) == 1
