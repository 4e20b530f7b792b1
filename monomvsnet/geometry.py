"""Camera geometry: the one place where the camera convention is written down.

Convention (OpenCV / MVSNet), used everywhere in this package:

* Camera frame: x right, y down, z forward. Depth is the z coordinate in the camera frame.
* ``extrinsics`` are 4x4 **camera-from-world** (world-to-camera) matrices ``cam_T_world``:
  ``X_cam = E[:3, :3] @ X_world + E[:3, 3]``.
* ``intrinsics`` are 3x3 matrices ``K`` of the **full-resolution** input image.
* Pixel-centre convention: the pixel in column ``u`` and row ``v`` (integers from 0) has its centre
  at image coordinates ``(u, v)``; its ray is ``K^-1 [u, v, 1]^T``. This is what
  ``grid_sample(align_corners=True)`` with the normalisation ``u / ((W - 1) / 2) - 1`` samples, and
  what MVSNet-format cam files assume. (COLMAP places pixel centres at ``+0.5``.)
* Pyramid stages: the intrinsics of a map ``f`` times smaller are ``K`` with its first two rows
  divided by ``f`` (:func:`scale_intrinsics`). This simple scaling is what the released weights
  were trained with; it is exact for the ``+0.5`` convention and off by ``(f - 1) / (2 f)`` pixel
  for ours, a constant sub-pixel shift that the network has learnt around.

Projection matrices are 4x4 ``P = [[K @ E[:3, :4]], [E[3]]]``, mapping world points to
``(u z, v z, z, 1)``. The single plane-sweep warp of the package, :func:`plane_sweep_warp`, is
shared by the cost volume, the cross-view position encoding and depth-map fusion.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn.functional as F

from .utils.tracing import running_sum

# Projected depths exactly equal to zero are replaced by this before the perspective division.
_Z_EPS = 1e-9


def check_shape(x: torch.Tensor, dims: Sequence[str | int], name: str) -> None:
    """Raise ValueError naming ``name`` unless ``x`` has the given dims.

    ``dims`` entries are ints (exact size) or strings (any size; equal strings must agree).
    """
    if x.dim() != len(dims):
        raise ValueError(f"{name}: expected {len(dims)} dims {list(dims)}, got shape {list(x.shape)}")
    seen: dict[str, int] = {}
    for i, (d, n) in enumerate(zip(dims, x.shape)):
        if isinstance(d, int):
            if n != d:
                raise ValueError(f"{name}: dim {i} must be {d} (shape {list(dims)}), got {list(x.shape)}")
        elif seen.setdefault(d, n) != n:
            raise ValueError(f"{name}: dim {d!r} is inconsistent in shape {list(x.shape)}")


def scale_intrinsics(K: torch.Tensor, scale: float) -> torch.Tensor:
    """Intrinsics of an image resized by ``scale`` (first two rows multiplied).

    Args:
        K: ``[..., 3, 3]`` intrinsics.
        scale: resize factor (0.125 for the stage-1 map of a full-resolution K).

    Returns:
        ``[..., 3, 3]`` scaled intrinsics.
    """
    K = K.clone()
    K[..., :2, :] = K[..., :2, :] * scale
    return K


def projection_matrix(K: torch.Tensor, E: torch.Tensor) -> torch.Tensor:
    """4x4 projection ``P`` = E with its top 3x4 replaced by ``K @ E[:3, :4]``.

    Args:
        K: ``[..., 3, 3]`` intrinsics.
        E: ``[..., 4, 4]`` camera-from-world extrinsics.

    Returns:
        ``[..., 4, 4]``.
    """
    P = E.clone()
    P[..., :3, :4] = K @ E[..., :3, :4]
    return P


def relative_projection(P_src: torch.Tensor, P_ref: torch.Tensor) -> torch.Tensor:
    """``P_src @ P_ref^-1``: maps ``(u z, v z, z, 1)`` of the reference to the source view."""
    return P_src @ torch.inverse(P_ref)


def pixel_grid(height: int, width: int, device=None, dtype=torch.float32) -> torch.Tensor:
    """Homogeneous pixel coordinates ``[3, H*W]`` (rows ``u``, ``v``, ``1``), row-major."""
    v, u = torch.meshgrid(
        torch.arange(height, device=device, dtype=dtype),
        torch.arange(width, device=device, dtype=dtype),
        indexing="ij",
    )
    return torch.stack([u.reshape(-1), v.reshape(-1), torch.ones_like(u).reshape(-1)])


def plane_sweep_grid(src_P_ref: torch.Tensor, depth: torch.Tensor) -> torch.Tensor:
    """Source-view pixel coordinates of every reference pixel at every hypothesis depth.

    Args:
        src_P_ref: ``[B, 4, 4]`` relative projection (:func:`relative_projection`).
        depth: ``[B, D, H, W]`` depth hypotheses in the reference camera.

    Returns:
        ``[B, D, H, W, 2]`` source pixel coordinates ``(u, v)`` in our pixel-centre convention.
    """
    B, D, H, W = depth.shape
    rot, trans = src_P_ref[:, :3, :3], src_P_ref[:, :3, 3:4]
    xyz = rot @ pixel_grid(H, W, depth.device, depth.dtype)  # B,3,HW
    pts = torch.addcmul(trans.unsqueeze(2), xyz.unsqueeze(2), depth.reshape(B, 1, D, H * W))  # B,3,D,HW
    z = pts[:, 2:3]
    z = z.masked_fill(z == 0, _Z_EPS)
    uv = pts[:, :2].div_(z)  # B,2,D,HW
    return uv.permute(0, 2, 3, 1).reshape(B, D, H, W, 2)


def sample_at_pixels(
    src: torch.Tensor, uv: torch.Tensor, export_gather_channels: int | None = None
) -> torch.Tensor:
    """Bilinearly sample ``src`` at pixel coordinates, zeros outside.

    Args:
        src: ``[B, C, Hs, Ws]`` map.
        uv: ``[B, D, H, W, 2]`` pixel coordinates in ``src``.
        export_gather_channels: None for the eager form (``grid_sample``, on the CPU over channel groups,
            :func:`cpu_channel_groups`); a number for the exported form: one ``grid_sample``, or
            :func:`gather_bilinear` for maps of at least that many channels (the execution policy's
            ``gather_min_channels``).

    Returns:
        ``[B, C, D, H, W]``.
    """
    B, C, Hs, Ws = src.shape
    _, D, H, W, _ = uv.shape
    # align_corners=True puts pixel centres at the integer coordinates (module docstring).
    norm = uv.new_tensor([(Ws - 1) / 2, (Hs - 1) / 2])
    grid = (uv / norm - 1).reshape(B, D * H, W, 2)
    exported = export_gather_channels is not None
    if exported and C >= export_gather_channels:
        return gather_bilinear(src, grid).view(B, C, D, H, W)
    groups = 1 if exported else cpu_channel_groups(src, grid)  # exported: one GridSample node
    if groups > 1:  # channel groups as batch elements: the same numbers, one thread per group
        src, grid = _channel_groups_as_batch(src, groups), _repeat_per_group(grid, groups)
    out = F.grid_sample(src, grid, mode="bilinear", padding_mode="zeros", align_corners=True)
    return out.view(B, C, D, H, W)


def _channel_groups_as_batch(src: torch.Tensor, groups: int) -> torch.Tensor:
    """``[B, C, H, W]`` -> ``[B * groups, C / groups, H, W]``, group-major within each batch element; a view
    of ``src`` (standard layout, or channels-last at batch 1)."""
    B, C, H, W = src.shape
    if src.is_contiguous():
        return src.view(B * groups, C // groups, H, W)
    return src.permute(0, 2, 3, 1).view(H, W, groups, C // groups).permute(2, 3, 0, 1)


def _repeat_per_group(grid: torch.Tensor, groups: int) -> torch.Tensor:
    """``grid.repeat_interleave(groups, 0)``; a view (no copy) at batch 1."""
    return grid.unsqueeze(1).expand(-1, groups, -1, -1, -1).flatten(0, 1)


def cpu_channel_groups(src: torch.Tensor, grid: torch.Tensor, threads: int | None = None) -> int:
    """How many channel groups :func:`sample_at_pixels` warps ``src`` in, as separate batch elements.

    PyTorch's CPU ``grid_sample`` (forward and backward) spreads its work over the batch only: at batch 1
    a warp ran on one thread of two. Channels are sampled independently at the same points, so cutting
    ``C`` into ``G`` groups of ``C / G`` gives the same output and the same input gradient, bit for bit
    (each gradient element gets its contributions in the same order), and lets ``G`` threads work. Measured
    on 2 cores, 2 threads, forward + backward of a channels-last map: the 8-channel stage-4 warp of a
    256x192 training step 1.8x faster (17.6 -> 9.8 ms), the 16- to 64-channel ones 1.5-1.7x.

    ``G`` is the largest divisor of ``C`` up to ``ceil(threads / B)`` (1 where the batch already fills the
    threads). Always 1 off the CPU, where the grid needs a gradient
    (its gradient would be summed over the groups in another order), and where the groups are not a view
    of ``src``: a layout other than the standard one or channels-last at batch 1.
    """
    B, C = src.shape[:2]
    viewable = src.is_contiguous() or (B == 1 and src.is_contiguous(memory_format=torch.channels_last))
    if src.device.type != "cpu" or grid.requires_grad or not viewable:
        return 1
    want = -(-(torch.get_num_threads() if threads is None else threads) // B)
    return max(g for g in range(1, min(C, want) + 1) if C % g == 0)


def gather_bilinear(src: torch.Tensor, grid: torch.Tensor) -> torch.Tensor:
    """``grid_sample(src, grid, "bilinear", "zeros", align_corners=True)`` from four gathers.

    The exported form of :func:`sample_at_pixels` (ONNX Runtime's CPU GridSample is slow on wide maps):
    the map gets a zero border, the coordinates are clamped onto it, and the four corners of each
    point are gathered as rows of the channels-last map (integer floor, no masks: a corner outside the
    map reads the border) and weighted. The same values as ``grid_sample`` to float rounding.

    Args:
        src: ``[B, C, Hs, Ws]`` map.
        grid: ``[B, H, W, 2]`` normalised coordinates ``(x, y)``, -1 and 1 at the corner pixels' centres.

    Returns:
        ``[B, C, H, W]``.
    """
    B, C, Hs, Ws = src.shape
    _, H, W, _ = grid.shape
    # grid_sample's unnormalisation for align_corners=True; the clamp keeps every corner on the border,
    # where a point outside gets the weight 0 or reads zeros (NaN and infinite coordinates read zeros
    # where grid_sample gives NaN).
    x = ((grid[..., 0] + 1) * ((Ws - 1) / 2)).reshape(B, H * W)
    y = ((grid[..., 1] + 1) * ((Hs - 1) / 2)).reshape(B, H * W)
    x = torch.where(torch.isnan(x), -1.0, x).clamp(-1, Ws)
    y = torch.where(torch.isnan(y), -1.0, y).clamp(-1, Hs)
    x0, y0 = x.floor(), y.floor()
    fx, fy = (x - x0).unsqueeze(2), (y - y0).unsqueeze(2)  # B,HW,1
    gx, gy = 1 - fx, 1 - fy
    Wp = Ws + 3  # one zero column on the left, two on the right (x = Ws has its x0 + 1 there)
    rows = F.pad(src, (1, 2, 1, 2)).flatten(2).transpose(1, 2)  # B,(Hs+3)*Wp,C
    i00 = ((y0 + 1) * Wp + (x0 + 1)).long()  # B,HW; exact below 2^24 pixels
    out = []
    for b in range(B):
        i, m = i00[b], rows[b]
        corners = (
            (i, gx[b] * gy[b]),
            (i + 1, fx[b] * gy[b]),
            (i + Wp, gx[b] * fy[b]),
            (i + (Wp + 1), fx[b] * fy[b]),
        )
        s = running_sum(m.index_select(0, j) * weight for j, weight in corners)  # one corner at a time
        out.append(s.transpose(0, 1))  # C,HW
    return torch.stack(out).view(B, C, H, W)


def plane_sweep_warp(
    src: torch.Tensor,
    src_P_ref: torch.Tensor,
    depth: torch.Tensor,
    export_gather_channels: int | None = None,
) -> torch.Tensor:
    """Warp a source map onto the reference grid at each hypothesis depth.

    For reference pixel ``(u, v)`` and depth ``d``, the point ``P_ref^-1 (u d, v d, d, 1)`` is
    projected into the source and ``src`` is sampled there (bilinear, zeros outside). The grid
    carries no gradient (as in the reference); gradients reach ``src`` only.

    Args:
        src: ``[B, C, Hs, Ws]`` source feature or image.
        src_P_ref: ``[B, 4, 4]`` relative projection ``P_src @ P_ref^-1`` at this resolution.
        depth: ``[B, D, H, W]`` reference depth hypotheses.
        export_gather_channels: the sampling form (:func:`sample_at_pixels`); None: eager.

    Returns:
        ``[B, C, D, H, W]`` warped source.
    """
    with torch.no_grad():
        uv = plane_sweep_grid(src_P_ref, depth)
    return sample_at_pixels(src, uv, export_gather_channels)


def backproject(depth: torch.Tensor, K: torch.Tensor, E: torch.Tensor) -> torch.Tensor:
    """World points of every pixel of a depth map.

    Args:
        depth: ``[B, H, W]`` depth.
        K: ``[B, 3, 3]`` intrinsics of the depth map's resolution.
        E: ``[B, 4, 4]`` camera-from-world extrinsics.

    Returns:
        ``[B, H, W, 3]`` world coordinates.
    """
    B, H, W = depth.shape
    rays = torch.inverse(K) @ pixel_grid(H, W, depth.device, depth.dtype)  # B,3,HW
    cam = rays * depth.reshape(B, 1, H * W)
    world_T_cam = torch.inverse(E)
    world = world_T_cam[:, :3, :3] @ cam + world_T_cam[:, :3, 3:4]
    return world.transpose(1, 2).reshape(B, H, W, 3)


def project(points: torch.Tensor, K: torch.Tensor, E: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Project world points into a camera.

    Args:
        points: ``[B, N, 3]`` world points.
        K: ``[B, 3, 3]`` intrinsics.
        E: ``[B, 4, 4]`` camera-from-world extrinsics.

    Returns:
        ``uv [B, N, 2]`` pixel coordinates and ``z [B, N]`` depths in that camera.
    """
    cam = points @ E[:, :3, :3].transpose(1, 2) + E[:, None, :3, 3]
    z = cam[..., 2]
    pix = cam @ K.transpose(1, 2)
    zs = torch.where(z == 0, torch.full_like(z, _Z_EPS), z)
    return pix[..., :2] / zs.unsqueeze(-1), z
