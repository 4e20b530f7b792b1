"""Ray casting and shading of the synthetic scene (see :mod:`monomvsnet.synthetic` for the conventions)."""

from __future__ import annotations

import numpy as np
import open3d as o3d
import torch

from .. import geometry
from .scene import _CELL_SIZES_MM, Scene

DTU_CROP = (80, 44)  # DTU training: columns/rows cut from each side of the /2 raw depth (640x512 images)


_OCTAVE_WEIGHTS = (0.5, 0.3, 0.2)


_LIGHT_DIR = np.array([0.4, -0.6, 1.0]) / np.linalg.norm([0.4, -0.6, 1.0])


_AMBIENT, _DIFFUSE, _EXPOSURE = 0.35, 0.65, 0.95 * 255.0


def crop_margins(width: int, height: int) -> tuple[int, int]:
    """(mx, my): DTU's crop margins (80, 44) of a 640x512 image, scaled to a W x H image."""
    return round(DTU_CROP[0] * width / 640), round(DTU_CROP[1] * height / 512)


def raw_camera(K: np.ndarray, width: int, height: int) -> tuple[np.ndarray, int, int]:
    """K_raw, raw width and raw height of the raw depth grid of a W x H image with intrinsics K.

    Raw pixel (2 (u + mx), 2 (v + my)) has the ray of image pixel (u, v), with (mx, my) from
    :func:`crop_margins`; the raw size is 2 (W + 2 mx) x 2 (H + 2 my) (1600x1200 for 640x512).
    """
    mx, my = crop_margins(width, height)
    K_raw = K.copy()
    K_raw[:2] *= 2.0
    K_raw[0, 2] += 2 * mx
    K_raw[1, 2] += 2 * my
    return K_raw, 2 * (width + 2 * mx), 2 * (height + 2 * my)


def cast_depth(
    raycaster: o3d.t.geometry.RaycastingScene, K: np.ndarray, E: np.ndarray, width: int, height: int
) -> dict:
    """Cast the pixel-centre rays K^-1 [u, v, 1] of one camera (K without skew), one per integer (u, v).

    Returns:
        dict with depth [H, W] float32 camera-z depth (0 = miss), object [H, W] int32 geometry id (-1 = miss),
        prim [H, W] int64 triangle index within the object, rays [H, W, 6] float32 (origin, direction).
    """
    R, t = E[:3, :3], E[:3, 3]
    x = (np.arange(width) - K[0, 2]) / K[0, 0]
    y = (np.arange(height) - K[1, 2]) / K[1, 1]
    rays = np.empty((height, width, 6), np.float32)
    rays[..., :3] = -R.T @ t
    # World direction R^T [x, y, 1]: its camera z is 1, so the ray parameter t_hit is the camera-z depth.
    rays[..., 3:] = x[None, :, None] * R[0] + y[:, None, None] * R[1] + R[2]
    hit = raycaster.cast_rays(o3d.core.Tensor(rays))
    t_hit = hit["t_hit"].numpy()
    valid = np.isfinite(t_hit)
    return {
        "depth": np.where(valid, t_hit, 0.0).astype(np.float32),
        "object": np.where(valid, hit["geometry_ids"].numpy().astype(np.int64), -1).astype(np.int32),
        "prim": np.where(valid, hit["primitive_ids"].numpy().astype(np.int64), 0),
        "rays": rays,
    }


def _hash_cells(cx: np.ndarray, cy: np.ndarray, cz: np.ndarray, salt: np.ndarray) -> np.ndarray:
    """splitmix64-style hash of integer lattice cells (given as floats, one array per axis) -> uint64."""
    h = cx.astype(np.int64).view(np.uint64) * np.uint64(0x9E3779B97F4A7C15)
    h ^= cy.astype(np.int64).view(np.uint64) * np.uint64(0xC2B2AE3D27D4EB4F)
    h ^= cz.astype(np.int64).view(np.uint64) * np.uint64(0x165667B19E3779F9)
    h ^= salt
    h ^= h >> np.uint64(30)
    h *= np.uint64(0xBF58476D1CE4E5B9)
    h ^= h >> np.uint64(27)
    h *= np.uint64(0x94D049BB133111EB)
    return h ^ (h >> np.uint64(31))


def _albedo(points: np.ndarray, ids: np.ndarray, scene: Scene) -> np.ndarray:
    """[N, 3] albedo at world points [3, N] of objects ``ids`` [N]: cell noise, one hash per octave and
    21 of its bits per colour channel."""
    objects = scene.objects
    colour = np.array([o.colour for o in objects])[ids]
    noise = np.zeros((len(ids), 3))
    salt = (scene.seed * 1000 + ids.astype(np.int64) * 10).astype(np.uint64)
    for k, ((R, offset), size, weight) in enumerate(zip(scene.lattices, _CELL_SIZES_MM, _OCTAVE_WEIGHTS)):
        M, b = R / size, offset / size
        cells = [
            np.floor(points[0] * M[i, 0] + points[1] * M[i, 1] + points[2] * M[i, 2] + b[i]) for i in range(3)
        ]
        h = _hash_cells(*cells, salt + np.uint64(k))
        for c in range(3):
            noise[:, c] += ((h >> np.uint64(21 * c)) & np.uint64(0x1FFFFF)) * (weight / (1 << 21))
    textured = np.array([o.textured for o in objects])[ids]
    return np.where(textured[:, None], colour * (0.2 + 0.8 * noise), colour)


def _shade(scene: Scene, cast: dict, window: tuple) -> np.ndarray:
    """Lambertian radiance (before exposure) [h, w, 3] of the cast samples in ``window`` = (rows, cols)."""
    depth = cast["depth"][window]
    flat = np.flatnonzero(depth > 0)
    rays = cast["rays"][window].reshape(-1, 6)[flat].T.astype(np.float64)  # 6,N
    points = rays[:3] + depth.ravel()[flat] * rays[3:]  # world hit points [3, N]
    ids = cast["object"][window].ravel()[flat]
    n = scene.normals[scene.normal_offsets[ids] + cast["prim"][window].ravel()[flat]]
    n_dot_l = n[:, 0] * _LIGHT_DIR[0] + n[:, 1] * _LIGHT_DIR[1] + n[:, 2] * _LIGHT_DIR[2]
    # Face the ray, so that triangle winding does not matter.
    facing = n[:, 0] * rays[3] + n[:, 1] * rays[4] + n[:, 2] * rays[5] < 0
    shading = _AMBIENT + _DIFFUSE * np.maximum(np.where(facing, n_dot_l, -n_dot_l), 0.0)
    out = np.zeros((depth.size, 3))
    out[flat] = _albedo(points, ids, scene) * shading[:, None]
    return out.reshape(depth.shape + (3,))


def render_view(
    scene: Scene, K: np.ndarray, E: np.ndarray, width: int, height: int, shade: bool = True
) -> dict:
    """Render one view: raw-grid depth, image-resolution depth and the light-independent radiance.

    Returns:
        dict with depth_raw [raw H, raw W] float32 (see :func:`raw_camera`), depth [H, W] float32
        (= depth_raw[2 my::2, 2 mx::2][:H, :W]), object [H, W] int32 (-1 = miss) and radiance [H, W, 3]
        float64 (times a light gain, then rounded, gives the uint8 image; None when ``shade`` is False).
    """
    K_raw, raw_width, raw_height = raw_camera(K, width, height)
    cast = cast_depth(scene.raycaster, K_raw, E, raw_width, raw_height)
    mx, my = crop_margins(width, height)
    y0, x0 = 2 * my, 2 * mx
    window = (slice(y0 - 1, y0 + 2 * height), slice(x0 - 1, x0 + 2 * width))  # tent support, odd size
    image = None
    if shade:
        radiance = _shade(scene, cast, window)
        tent = (0.25, 0.5, 0.25)
        image = _EXPOSURE * sum(
            tent[a] * tent[b] * radiance[a : a + 2 * height - 1 : 2, b : b + 2 * width - 1 : 2]
            for a in range(3)
            for b in range(3)
        )
    return {
        "depth_raw": cast["depth"],
        "depth": cast["depth"][y0::2, x0::2][:height, :width],
        "object": cast["object"][y0::2, x0::2][:height, :width],
        "radiance": image,
    }


def to_uint8(radiance: np.ndarray, gain: float = 1.0) -> np.ndarray:
    return np.clip(np.rint(radiance * gain), 0, 255).astype(np.uint8)


def backproject(depth: np.ndarray, K: np.ndarray, E: np.ndarray) -> np.ndarray:
    """World points [N, 3] (float64) of the pixels with depth > 0, in row-major order: the network's
    :func:`monomvsnet.geometry.backproject` (pixel-centre convention) computed in float64."""
    world = geometry.backproject(
        torch.from_numpy(np.asarray(depth, dtype=np.float64))[None],
        torch.from_numpy(np.asarray(K, dtype=np.float64))[None],
        torch.from_numpy(np.asarray(E, dtype=np.float64))[None],
    )[0]
    return world[torch.from_numpy(np.asarray(depth) > 0)].numpy()
