"""Synthetic DTU-scale multi-view-stereo scene, ray cast with Open3D on the CPU, deterministic per seed.

Run ``python -m monomvsnet.data.synthetic --out DIR --seed N [--views 16] [--size 640x512]`` or call
:func:`render_scene`.

Scene (millimetres, world z up, ground at z = 0): a textured 400x400 mm ground square, a textured sphere,
a textured rotated box, a textured torus, a uniform-colour ("textureless") box in front of the textured
box (a depth discontinuity) and a thin 3x3x110 mm pole. Albedo is a procedural 3-D texture (three octaves
of per-channel cell noise on randomly rotated lattices) evaluated at the hit point, so a surface point has
the same colour in every view; shading is Lambertian with one fixed directional light plus ambient. Rays
that hit nothing are black and have depth 0. The seed changes textures, colours and small object offsets;
the cameras do not depend on it.

Camera convention (project-wide): E = 4x4 world-to-camera, OpenCV axes (x right, y down, z forward);
K = 3x3 for the full image; integer pixel (u, v) = (column, row) is the pixel centre, whose ray is
K^-1 [u, v, 1]^T in camera coordinates (MVSNet, grid_sample(align_corners=True)); depth = camera z.
K has fx = fy = 2.25 W and cx = (W - 1) / 2, cy = (H - 1) / 2 (fx = 1440 for W = 640, close to DTU's).
The V cameras sit on two arcs (elevation 30 and 45 degrees, azimuth -60..60) about 650 mm from (0, 0, 30).

Rendering: each view is ray cast once on a "raw" grid of twice the image resolution plus DTU's crop
margin, raw size (2 (W + 160)) x (2 (H + 88)) = 1600x1200 for 640x512, with
    K_raw = [[2 fx, 0, 2 (cx + 80)], [0, 2 fy, 2 (cy + 44)], [0, 0, 1]],
so raw pixel (2u + 160, 2v + 88) carries exactly the ray of image pixel (u, v) and
    depth_image = depth_raw[88::2, 160::2][:H, :W].
That is the DTU training loader's "nearest downsample by 2 (top-left pixel of each 2x2 block), then centre
crop rows 44..44+H-1, cols 80..80+W-1". Colours are shaded on the raw grid and filtered with the 3x3 tent
[1, 2, 1]^T [1, 2, 1] / 16 centred on those even raw pixels, which anti-aliases and keeps the pixel centre.

Outputs under DIR (V views, vid = 0..V-1):
  generic/                        MVSNet scene layout
    images/{vid:08d}.png          RGB, light 3 (gain 1.0)
    cams/{vid:08d}_cam.txt        E, K (full image), "depth_min depth_interval 192 depth_max"
    depths/{vid:08d}.pfm          GT depth, 0 where no surface
    masks/{vid:08d}.png           greyscale, 255 where depth > 0
    pair.txt                      per view the min(10, V-1) best sources (MVSNet angle score)
  dtu_test/scan1/                 DTU test layout
    images/{vid:08d}.jpg          real JPEG (OpenCV quality 95) of the light-3 image
    cams/{vid:08d}_cam.txt        as generic/cams
    pair.txt                      as generic/pair.txt
  dtu_training/                   DTU training layout (one camera set shared by all scans)
    Cameras/pair.txt              as generic/pair.txt
    Cameras/train/{vid:08d}_cam.txt     K for a (W/4)x(H/4) image (DTU's 160x128 cams), same depth line
    Rectified/scan1_train/rect_{vid+1:03d}_{light}_r5000.png   lights 0..6 = brightness gains 0.7..1.3
    Depths_raw/scan1/depth_map_{vid:04d}.pfm       raw-grid depth, see above
    Depths_raw/scan1/depth_visual_{vid:04d}.png    greyscale, 255 where raw depth > 0
  dtu_eval/                       DTU evaluation layout (SampleSet "MVS Data")
    Points/stl/stl001_total.ply   visible-surface GT: all views' back-projected GT depth, one point per
                                  gt_voxel cube (float32 x, y, z; points lie exactly on the mesh)
    ObsMask/ObsMask1_10.mat       ObsMask (bool [X, Y, Z]: voxels within 10 mm of a GT point), BB (2x3,
                                  voxel-centre min/max xyz), Res (voxel size, 2 mm)
    ObsMask/Plane1.mat            P = [0, 0, 1, -0.5]^T (4x1): completeness ignores the ground
  mesh.ply                        the scene mesh (float32 vertices, faces with an "object" index)
  scene.json                      seed, sizes, cameras, depth ranges, objects, sha256 of every other file

Depth ranges: per view, depth_min = floor(0.95 min GT), depth_max = ceil(1.05 max GT) and
depth_interval = (depth_max - depth_min) / 191, so the 192 hypotheses d_min + k interval end at depth_max.
"""

from __future__ import annotations

import argparse
import hashlib
import io
import json
import logging
import time
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import open3d as o3d
import plyfile
import scipy.io
from scipy import ndimage

from monomvsnet.data.io import write_cam_file, write_image, write_pair_file, write_pfm

logger = logging.getLogger(__name__)

CROP_X, CROP_Y = 80, 44  # DTU training: columns/rows cropped from each side of the /2 raw depth
NUM_DEPTH = 192
LIGHT_GAINS = (0.70, 0.80, 0.90, 1.00, 1.10, 1.20, 1.30)  # DTU's 7 lights, as brightness variations
TEST_LIGHT = 3  # the light of the generic / dtu_test images (DTU evaluates "l3")
GT_VOXEL_MM = 0.4  # one GT point per cube of this size (pixels are ~0.45 mm apart on the surface)
OBS_RES_MM, OBS_MARGIN_MM = 2.0, 10.0
PLANE = (0.0, 0.0, 1.0, -0.5)
_CELL_SIZES_MM = (1.2, 3.5, 10.0)
_OCTAVE_WEIGHTS = (0.5, 0.3, 0.2)
_LIGHT_DIR = np.array([0.4, -0.6, 1.0]) / np.linalg.norm([0.4, -0.6, 1.0])
_AMBIENT, _DIFFUSE, _EXPOSURE = 0.35, 0.65, 0.8 * 255.0


@dataclass(frozen=True, eq=False)
class SceneObject:
    """One closed (or planar) triangle mesh with its material.

    Attributes:
        name: e.g. "ground", "pole".
        vertices: [N, 3] float64, mm.
        triangles: [T, 3] int32.
        normals: [T, 3] float64 unit face normals (exact for boxes, so flat faces shade uniformly).
        colour: [3] base RGB albedo in [0, 1].
        textured: False for a uniform albedo.
    """

    name: str
    vertices: np.ndarray
    triangles: np.ndarray
    normals: np.ndarray
    colour: np.ndarray
    textured: bool = True


def _rot_z(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _face_normals(v: np.ndarray, t: np.ndarray) -> np.ndarray:
    n = np.cross(v[t[:, 1]] - v[t[:, 0]], v[t[:, 2]] - v[t[:, 0]])
    return n / np.linalg.norm(n, axis=1, keepdims=True)


def _box(name, size, centre, angle, colour, textured=True) -> SceneObject:
    """Box with edge lengths ``size``, rotated by ``angle`` about z; two triangles per face."""
    R = _rot_z(angle)
    corners = np.array([[x, y, z] for x in (-0.5, 0.5) for y in (-0.5, 0.5) for z in (-0.5, 0.5)])
    verts, tris, normals = [], [], []
    for axis in range(3):
        for sign in (-1.0, 1.0):
            on_face = np.flatnonzero(corners[:, axis] == 0.5 * sign)  # 4 corners, order 0,1,2,3
            a, b = [k for k in range(3) if k != axis]
            quad = on_face[np.lexsort((corners[on_face, b], corners[on_face, a]))]
            base = len(verts) * 4
            verts.append(corners[quad])
            tris += [[base, base + 1, base + 3], [base, base + 3, base + 2]]
            n = np.zeros(3)
            n[axis] = sign
            normals += [R @ n] * 2
    v = np.concatenate(verts) * np.asarray(size) @ R.T + np.asarray(centre)
    return SceneObject(name, v, np.array(tris, np.int32), np.array(normals), np.asarray(colour), textured)


def _from_o3d(name, mesh: o3d.geometry.TriangleMesh, offset, colour) -> SceneObject:
    v = np.asarray(mesh.vertices) + np.asarray(offset)
    t = np.asarray(mesh.triangles).astype(np.int32)
    return SceneObject(name, v, t, _face_normals(v, t), np.asarray(colour))


def build_scene(seed: int = 0) -> list[SceneObject]:
    """The scene's objects; object i is geometry id i of :func:`raycasting_scene`."""
    rng = np.random.default_rng(seed)
    colours = rng.uniform(0.45, 0.95, size=(5, 3))
    jitter = rng.uniform(-6.0, 6.0, size=(6, 2))

    def at(k, x, y, z):
        return (x + jitter[k, 0], y + jitter[k, 1], z)

    ground = SceneObject(
        "ground",
        np.array([[-200.0, -200.0, 0.0], [200.0, -200.0, 0.0], [200.0, 200.0, 0.0], [-200.0, 200.0, 0.0]]),
        np.array([[0, 1, 2], [0, 2, 3]], np.int32),
        np.array([[0.0, 0.0, 1.0]] * 2),
        colours[0],
    )
    return [
        ground,
        _from_o3d("sphere", o3d.geometry.TriangleMesh.create_sphere(38.0, 60), at(1, -65, 35, 38), colours[1]),
        _box("box", (60, 50, 70), at(2, 60, 45, 35), rng.uniform(0.2, 1.2), colours[2]),
        _from_o3d("torus", o3d.geometry.TriangleMesh.create_torus(32.0, 11.0, 60, 24), at(3, -55, -55, 11),
                  colours[3]),
        _box("textureless_box", (50, 45, 40), at(4, 40, -45, 20), 0.3, (0.80, 0.78, 0.74), textured=False),
        _box("pole", (3, 3, 110), at(5, 0, 5, 55), 0.5, colours[4]),
    ]


def scene_mesh(objects: list[SceneObject]) -> o3d.geometry.TriangleMesh:
    """All objects merged into one legacy Open3D mesh (for distance queries and export)."""
    offsets = np.cumsum([0] + [len(o.vertices) for o in objects])
    mesh = o3d.geometry.TriangleMesh()
    mesh.vertices = o3d.utility.Vector3dVector(np.concatenate([o.vertices for o in objects]))
    mesh.triangles = o3d.utility.Vector3iVector(
        np.concatenate([o.triangles + off for o, off in zip(objects, offsets)])
    )
    return mesh


def raycasting_scene(objects: list[SceneObject]) -> o3d.t.geometry.RaycastingScene:
    """Open3D ray-casting scene whose geometry ids are the object indices."""
    scene = o3d.t.geometry.RaycastingScene()
    for i, obj in enumerate(objects):
        gid = scene.add_triangles(
            o3d.core.Tensor(obj.vertices.astype(np.float32)), o3d.core.Tensor(obj.triangles.astype(np.uint32))
        )
        assert gid == i, "Open3D numbers geometries in insertion order"
    return scene


def make_cameras(num_views: int = 16, width: int = 640, height: int = 512) -> tuple[np.ndarray, np.ndarray]:
    """Intrinsics [3, 3] (shared) and world-to-camera extrinsics [V, 4, 4] on two arcs around the scene."""
    K = np.array([[2.25 * width, 0.0, (width - 1) / 2], [0.0, 2.25 * width, (height - 1) / 2], [0, 0, 1.0]])
    target = np.array([0.0, 0.0, 30.0])
    n_low = (num_views + 1) // 2
    rows = [(30.0, 670.0, np.linspace(-60, 60, n_low)), (45.0, 630.0, np.linspace(52, -52, num_views - n_low))]
    extrinsics = []
    for elevation, radius, azimuths in rows:  # serpentine order: consecutive ids are neighbours
        el = np.deg2rad(elevation)
        for az in np.deg2rad(azimuths):
            centre = target + radius * np.array([np.cos(el) * np.sin(az), -np.cos(el) * np.cos(az), np.sin(el)])
            forward = (target - centre) / np.linalg.norm(target - centre)
            right = np.cross(forward, [0.0, 0.0, 1.0])
            right /= np.linalg.norm(right)
            R = np.stack([right, np.cross(forward, right), forward])  # rows: camera x (right), y (down), z
            E = np.eye(4)
            E[:3, :3], E[:3, 3] = R, -R @ centre
            extrinsics.append(E)
    return K, np.stack(extrinsics)


def raw_intrinsics(K: np.ndarray) -> np.ndarray:
    """K of the raw depth grid: raw pixel (2u + 160, 2v + 88) has the ray of image pixel (u, v)."""
    K_raw = K.copy()
    K_raw[:2] *= 2.0
    K_raw[0, 2] += 2 * CROP_X
    K_raw[1, 2] += 2 * CROP_Y
    return K_raw


def cast_depth(scene: o3d.t.geometry.RaycastingScene, K: np.ndarray, E: np.ndarray, width: int, height: int):
    """Cast the pixel-centre rays of one camera.

    Returns:
        depth [H, W] float32 camera-z depth (0 = miss), object [H, W] int32 geometry id (-1 = miss),
        prim [H, W] int64 triangle index within the object, normal [H, W, 3] float32 (unoriented).
    """
    u, v = np.meshgrid(np.arange(width, dtype=np.float64), np.arange(height, dtype=np.float64))
    # Camera-frame directions with z = 1, so the ray parameter t_hit is the camera-z depth.
    d_cam = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1)
    R, t = E[:3, :3], E[:3, 3]
    rays = np.empty((height, width, 6), np.float32)
    rays[..., :3] = -R.T @ t
    rays[..., 3:] = d_cam @ R  # row-vector form of R^T d
    hit = scene.cast_rays(o3d.core.Tensor(rays))
    t_hit = hit["t_hit"].numpy()
    valid = np.isfinite(t_hit)
    obj = np.where(valid, hit["geometry_ids"].numpy().astype(np.int64), -1).astype(np.int32)
    prim = np.where(valid, hit["primitive_ids"].numpy().astype(np.int64), 0)
    return np.where(valid, t_hit, 0.0).astype(np.float32), obj, prim, hit["primitive_normals"].numpy()


def _hash_cells(cells: np.ndarray, salt: int) -> np.ndarray:
    """splitmix64-style hash of integer lattice cells [N, 3] -> [N] uint64."""
    c = np.ascontiguousarray(cells, dtype=np.int64).view(np.uint64)
    h = (c[:, 0] * np.uint64(0x9E3779B97F4A7C15)) ^ (c[:, 1] * np.uint64(0xC2B2AE3D27D4EB4F))
    h ^= (c[:, 2] * np.uint64(0x165667B19E3779F9)) ^ np.uint64(salt)
    h ^= h >> np.uint64(30)
    h *= np.uint64(0xBF58476D1CE4E5B9)
    h ^= h >> np.uint64(27)
    h *= np.uint64(0x94D049BB133111EB)
    return h ^ (h >> np.uint64(31))


def _albedo(points: np.ndarray, obj_index: int, obj: SceneObject, lattices: list, seed: int) -> np.ndarray:
    """[N, 3] albedo at world points of one object: cell noise, one hash per octave, 21 bits per channel."""
    if not obj.textured:
        return np.broadcast_to(obj.colour, points.shape)
    noise = np.zeros(points.shape)
    for k, ((R, offset), size, weight) in enumerate(zip(lattices, _CELL_SIZES_MM, _OCTAVE_WEIGHTS)):
        cells = np.floor((points @ R.T + offset) / size)
        h = _hash_cells(cells, salt=(seed * 1000 + obj_index * 10 + k) & 0xFFFFFFFF)
        for c in range(3):
            noise[:, c] += weight * ((h >> np.uint64(21 * c)) & np.uint64(0x1FFFFF)) / float(1 << 21)
    return obj.colour * (0.2 + 0.8 * noise)


def _shade(scene_data: dict, K_raw: np.ndarray, E: np.ndarray, cast: tuple, window: tuple) -> np.ndarray:
    """Lambertian radiance (before exposure) of the raw samples in ``window`` = (row slice, col slice)."""
    depth, obj, prim, normal = (a[window] for a in cast)
    out = np.zeros(depth.shape + (3,))
    hit = depth > 0
    rows, cols = np.nonzero(hit)
    rows, cols = rows + window[0].start, cols + window[1].start
    d_cam = np.stack([(cols - K_raw[0, 2]) / K_raw[0, 0], (rows - K_raw[1, 2]) / K_raw[1, 1], np.ones(len(rows))], -1)
    R, t = E[:3, :3], E[:3, 3]
    d_world = d_cam @ R
    points = depth[hit][:, None] * d_world - R.T @ t  # world hit points, float64
    ids, tri = obj[hit], prim[hit]
    n = scene_data["normals"][scene_data["normal_offsets"][ids] + tri]
    n = np.where(np.sum(n * d_world, 1)[:, None] > 0, -n, n)  # face the ray: winding does not matter
    shading = _AMBIENT + _DIFFUSE * np.maximum(n @ _LIGHT_DIR, 0.0)
    colour = np.empty((len(ids), 3))
    for i, obj_i in enumerate(scene_data["objects"]):
        sel = ids == i
        if sel.any():
            colour[sel] = _albedo(points[sel], i, obj_i, scene_data["lattices"], scene_data["seed"])
    out[hit] = colour * shading[:, None]
    return out


def render_view(scene_data: dict, K: np.ndarray, E: np.ndarray, width: int, height: int) -> dict:
    """Render one view: raw-grid depth, image-resolution depth and the light-independent radiance.

    Returns:
        dict with depth_raw [2(H+88), 2(W+160)] float32, depth [H, W] float32 (= depth_raw[88::2, 160::2]),
        object [H, W] int32 (-1 = miss) and radiance [H, W, 3] float64 (x gain, then round, gives uint8).
    """
    K_raw = raw_intrinsics(K)
    cast = cast_depth(scene_data["rays"], K_raw, E, 2 * (width + 2 * CROP_X), 2 * (height + 2 * CROP_Y))
    y0, x0 = 2 * CROP_Y, 2 * CROP_X
    window = (slice(y0 - 1, y0 + 2 * height), slice(x0 - 1, x0 + 2 * width))  # tent support, odd size
    radiance = _shade(scene_data, K_raw, E, cast, window)
    tent = (0.25, 0.5, 0.25)
    image = sum(
        tent[a] * tent[b] * radiance[a : a + 2 * height - 1 : 2, b : b + 2 * width - 1 : 2]
        for a in range(3)
        for b in range(3)
    )
    return {
        "depth_raw": cast[0],
        "depth": cast[0][y0::2, x0::2][:height, :width],
        "object": cast[1][y0::2, x0::2][:height, :width],
        "radiance": image * _EXPOSURE,
    }


def _to_uint8(radiance: np.ndarray, gain: float = 1.0) -> np.ndarray:
    return np.clip(np.rint(radiance * gain), 0, 255).astype(np.uint8)


def backproject(depth: np.ndarray, K: np.ndarray, E: np.ndarray) -> np.ndarray:
    """World points [N, 3] of the pixels with depth > 0 (row-major order), pixel-centre convention."""
    v, u = np.nonzero(depth > 0)
    d_cam = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones(len(u))], -1)
    R, t = E[:3, :3], E[:3, 3]
    return depth[v, u].astype(np.float64)[:, None] * d_cam @ R - R.T @ t


def _pair_scores(depths: np.ndarray, K: np.ndarray, extrinsics: np.ndarray, stride: int) -> np.ndarray:
    """Symmetric MVSNet view-selection scores [V, V]: sum over shared points of G(triangulation angle)."""
    num_views, height, width = depths.shape
    centres = np.stack([-E[:3, :3].T @ E[:3, 3] for E in extrinsics])
    scores = np.zeros((num_views, num_views))
    for i in range(num_views):
        sub = np.zeros_like(depths[i])
        sub[::stride, ::stride] = depths[i][::stride, ::stride]
        X = backproject(sub, K, extrinsics[i])
        for j in range(num_views):
            if j == i:
                continue
            x = X @ extrinsics[j][:3, :3].T + extrinsics[j][:3, 3]
            z = x[:, 2]
            u = np.rint(K[0, 0] * x[:, 0] / z + K[0, 2]).astype(np.int64)
            v = np.rint(K[1, 1] * x[:, 1] / z + K[1, 2]).astype(np.int64)
            inside = (z > 0) & (u >= 0) & (u < width) & (v >= 0) & (v < height)
            d_j = np.zeros_like(z)
            d_j[inside] = depths[j][v[inside], u[inside]]
            seen = inside & (np.abs(d_j - z) < 0.01 * z)
            a, b = centres[i] - X[seen], centres[j] - X[seen]
            cos = np.sum(a * b, 1) / np.linalg.norm(a, axis=1) / np.linalg.norm(b, axis=1)
            theta = np.rad2deg(np.arccos(np.clip(cos, -1.0, 1.0)))
            sigma = np.where(theta <= 5.0, 1.0, 10.0)  # MVSNet: theta0 = 5, sigma1 = 1, sigma2 = 10
            scores[i, j] = np.exp(-((theta - 5.0) ** 2) / (2 * sigma**2)).sum()
    return scores + scores.T


def _voxel_dedup(points: np.ndarray, voxel: float) -> np.ndarray:
    """One point per voxel (the first in input order), returned sorted by voxel key."""
    cells = np.floor(points / voxel).astype(np.int64)
    cells -= cells.min(0)
    dims = cells.max(0) + 1
    keys = (cells[:, 0] * dims[1] + cells[:, 1]) * dims[2] + cells[:, 2]
    _, first = np.unique(keys, return_index=True)
    return points[first]


def _obs_mask(points: np.ndarray) -> dict:
    """DTU ObsMask fields: voxels (centre BB_min + i Res) within OBS_MARGIN_MM of a GT point."""
    res = OBS_RES_MM
    lo = np.floor(points.min(0) - OBS_MARGIN_MM - res)
    dims = np.ceil((points.max(0) + OBS_MARGIN_MM + res - lo) / res).astype(np.int64) + 1
    occupied = np.zeros(dims, bool)
    occupied[tuple(np.rint((points - lo) / res).astype(np.int64).T)] = True
    mask = ndimage.distance_transform_edt(~occupied, sampling=res) <= OBS_MARGIN_MM
    return {"ObsMask": mask, "BB": np.stack([lo, lo + (dims - 1) * res]), "Res": np.array([[res]])}


def _write_mat(path: Path, fields: dict) -> None:
    buf = io.BytesIO()
    scipy.io.savemat(buf, fields, do_compression=True)
    data = bytearray(buf.getvalue())
    # The 116-byte header text carries a creation time; a fixed text keeps the file reproducible.
    data[:116] = b"MATLAB 5.0 MAT-file, written by monomvsnet.data.synthetic".ljust(116)
    path.write_bytes(bytes(data))


def _write_grey_png(path: Path, mask: np.ndarray) -> None:
    if not cv2.imwrite(str(path), np.where(mask, 255, 0).astype(np.uint8)):
        raise OSError(f"could not write {path}")


def _write_ply(path: Path, vertices: np.ndarray, triangles: np.ndarray | None = None, labels=None) -> None:
    vert = np.empty(len(vertices), [("x", "<f4"), ("y", "<f4"), ("z", "<f4")])
    vert["x"], vert["y"], vert["z"] = vertices.T
    elements = [plyfile.PlyElement.describe(vert, "vertex")]
    if triangles is not None:
        face = np.empty(len(triangles), [("vertex_indices", "<i4", (3,)), ("object", "u1")])
        face["vertex_indices"], face["object"] = triangles, labels
        elements.append(plyfile.PlyElement.describe(face, "face", len_types={"vertex_indices": "u1"}))
    plyfile.PlyData(elements, text=False, byte_order="<").write(str(path))


def _mkdirs(root: Path, *names: str) -> None:
    for name in names:
        (root / name).mkdir(parents=True, exist_ok=True)


def render_scene(out_dir, seed: int = 0, num_views: int = 16, width: int = 640, height: int = 512) -> dict:
    """Render the scene and write every layout of the module docstring under ``out_dir``.

    Args:
        out_dir: output folder (created; existing files with the same names are overwritten).
        seed: texture / colour / placement seed.
        num_views: number of cameras V (>= 2).
        width, height: image size W x H; W and H must be divisible by 4 (DTU training cams are for W/4).

    Returns:
        The contents of ``scene.json``: seed, sizes, intrinsics (image and raw), extrinsics, per-view
        depth ranges ``[depth_min, depth_interval, 192, depth_max]``, pairs, objects, number of GT
        points and ``files`` = {relative path: sha256}.
    """
    if num_views < 2 or width % 4 or height % 4:
        raise ValueError(f"need >= 2 views and W, H divisible by 4, got {num_views}, {width}x{height}")
    start = time.perf_counter()
    root = Path(out_dir)
    objects = build_scene(seed)
    rng = np.random.default_rng([seed, 1])
    lattices = [(np.linalg.qr(rng.normal(size=(3, 3)))[0], rng.uniform(0, 100, 3)) for _ in _CELL_SIZES_MM]
    scene_data = {
        "objects": objects,
        "rays": raycasting_scene(objects),
        "normals": np.concatenate([o.normals for o in objects]),
        "normal_offsets": np.cumsum([0] + [len(o.triangles) for o in objects]),
        "lattices": lattices,
        "seed": seed,
    }
    K, extrinsics = make_cameras(num_views, width, height)
    K_train = K.copy()
    K_train[:2] /= 4.0
    views = [render_view(scene_data, K, E, width, height) for E in extrinsics]
    depths = np.stack([view["depth"] for view in views])

    ranges = []
    for depth in depths:
        d_min = float(np.floor(0.95 * depth[depth > 0].min()))
        d_max = float(np.ceil(1.05 * depth[depth > 0].max()))
        ranges.append([d_min, (d_max - d_min) / (NUM_DEPTH - 1), NUM_DEPTH, d_max])
    scores = _pair_scores(depths, K, extrinsics, stride=max(1, width // 80))
    num_src = min(10, num_views - 1)
    pairs, pair_scores = [], []
    for i in range(num_views):
        order = [j for j in np.argsort(-scores[i], kind="stable") if j != i][:num_src]
        pairs.append((i, [int(j) for j in order]))
        pair_scores.append([round(float(scores[i, j]), 3) for j in order])

    gen, test, train = root / "generic", root / "dtu_test" / "scan1", root / "dtu_training"
    _mkdirs(gen, "images", "cams", "depths", "masks")
    _mkdirs(test, "images", "cams")
    _mkdirs(train, "Cameras/train", "Rectified/scan1_train", "Depths_raw/scan1")
    _mkdirs(root / "dtu_eval", "Points/stl", "ObsMask")
    for path in (gen / "pair.txt", test / "pair.txt", train / "Cameras" / "pair.txt"):
        write_pair_file(path, pairs, pair_scores)
    for vid, (view, E, depth_range) in enumerate(zip(views, extrinsics, ranges)):
        for path, K_file in ((gen / "cams", K), (test / "cams", K), (train / "Cameras/train", K_train)):
            write_cam_file(path / f"{vid:08d}_cam.txt", E, K_file, *depth_range)
        image = _to_uint8(view["radiance"])
        write_image(gen / "images" / f"{vid:08d}.png", image)
        write_image(test / "images" / f"{vid:08d}.jpg", image)
        write_pfm(gen / "depths" / f"{vid:08d}.pfm", view["depth"])
        _write_grey_png(gen / "masks" / f"{vid:08d}.png", view["depth"] > 0)
        for light, gain in enumerate(LIGHT_GAINS):
            out = image if light == TEST_LIGHT else _to_uint8(view["radiance"], gain)
            write_image(train / "Rectified/scan1_train" / f"rect_{vid + 1:03d}_{light}_r5000.png", out)
        write_pfm(train / "Depths_raw/scan1" / f"depth_map_{vid:04d}.pfm", view["depth_raw"])
        _write_grey_png(train / "Depths_raw/scan1" / f"depth_visual_{vid:04d}.png", view["depth_raw"] > 0)

    gt = _voxel_dedup(np.concatenate([backproject(d, K, E) for d, E in zip(depths, extrinsics)]), GT_VOXEL_MM)
    _write_ply(root / "dtu_eval/Points/stl/stl001_total.ply", gt)
    _write_mat(root / "dtu_eval/ObsMask/ObsMask1_10.mat", _obs_mask(gt))
    _write_mat(root / "dtu_eval/ObsMask/Plane1.mat", {"P": np.array(PLANE).reshape(4, 1)})
    mesh = scene_mesh(objects)
    labels = np.concatenate([np.full(len(o.triangles), i) for i, o in enumerate(objects)])
    _write_ply(root / "mesh.ply", np.asarray(mesh.vertices), np.asarray(mesh.triangles), labels)

    files = sorted(p for p in root.rglob("*") if p.is_file() and p.name != "scene.json")
    info = {
        "seed": seed,
        "num_views": num_views,
        "width": width,
        "height": height,
        "raw_width": 2 * (width + 2 * CROP_X),
        "raw_height": 2 * (height + 2 * CROP_Y),
        "crop_offset_xy": [CROP_X, CROP_Y],
        "intrinsics": K.tolist(),
        "intrinsics_raw": raw_intrinsics(K).tolist(),
        "intrinsics_train": K_train.tolist(),
        "extrinsics": extrinsics.tolist(),
        "depth_ranges": ranges,
        "pairs": [src for _, src in pairs],
        "light_gains": list(LIGHT_GAINS),
        "objects": [o.name for o in objects],
        "gt_voxel_mm": GT_VOXEL_MM,
        "num_gt_points": len(gt),
        "files": {p.relative_to(root).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest() for p in files},
    }
    (root / "scene.json").write_text(json.dumps(info, indent=1, sort_keys=True) + "\n")
    logger.info("rendered %d views %dx%d into %s in %.1f s", num_views, width, height, root,
                time.perf_counter() - start)
    return info


def main(argv: list[str] | None = None) -> None:
    """Command line: ``python -m monomvsnet.data.synthetic --out DIR [--seed N] [--views V] [--size WxH]``."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--out", required=True, help="output folder")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--views", type=int, default=16)
    parser.add_argument("--size", default="640x512", help="image size WxH (both divisible by 4)")
    args = parser.parse_args(argv)
    width, height = (int(s) for s in args.size.lower().split("x"))
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    render_scene(args.out, seed=args.seed, num_views=args.views, width=width, height=height)


if __name__ == "__main__":
    main()
