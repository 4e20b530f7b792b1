"""Synthetic DTU-scale multi-view-stereo scene, ray cast with Open3D on the CPU, deterministic per seed.

Run ``python -m monomvsnet.data.synthetic --out DIR [--seed 0] [--views 16] [--size 160x128]
[--layouts generic,dtu_test,dtu_training,dtu_eval] [--lights 7] [--gt-voxel MM]`` or call
:func:`render_scene`.

Defaults: 16 views of 160x128 pixels (DTU's training-cam size, the DTU crop geometry at 1/4 scale), all
four layouts, all 7 training lights: 264 files, 14.95 MB. The network needs W and H divisible by 64: use
``--size 320x256`` for it (the demo does, with only ``--layouts generic,dtu_eval``: 12.0 MB) and
``--size 640x512`` for DTU's full size (rendering times in the README). Output sizes (MB = 10^6 bytes)
of 16 views with all 7 lights:

                     160x128  320x256  640x512
  generic/images        0.54     2.12     8.05   PNG, zlib level 9 (fine texture: ~1.6 B/pixel)
  generic/depths        1.32     5.25    21.0    float32 PFM, 4 B/pixel
  dtu_test              0.19     0.66     2.39   JPEG
  dtu_training/Rect.    3.74    14.7     56.0    7 lights; ``lights=N`` writes N/7 of this
  dtu_training/Depths   7.70    30.8    123.0    float32 PFM of the raw grid, 23.4 B per image pixel
  dtu_eval              1.12     4.29    17.2    GT cloud of 89 k / 354 k / 1.43 M points, ObsMask
  mesh.ply              0.34     0.34     0.34
  total                14.95    58.2    228.0    ~ 44 B x V x W x H + 0.34 MB, 1.6 B x V x W x H less
                                                 per light left out

The raw DTU-training depth is fixed by the DTU format (float32 PFM, twice the cropped size) and makes half
of every total; leave ``dtu_training`` out where it is not needed.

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
margins (mx, my) = (80, 44) * (W / 640, H / 512), rounded (:func:`crop_margins`); raw size
2 (W + 2 mx) x 2 (H + 2 my), i.e. 1600x1200 for 640x512 (exactly DTU) and 400x300 for 160x128, with
    K_raw = [[2 fx, 0, 2 (cx + mx)], [0, 2 fy, 2 (cy + my)], [0, 0, 1]],
so raw pixel (2 (u + mx), 2 (v + my)) carries the ray of image pixel (u, v) and
    depth_image = depth_raw[2 my::2, 2 mx::2][:H, :W].
That is the DTU training loader's "nearest downsample by 2 (top-left pixel of each 2x2 block), then
centre crop H x W" (rows 44..555, cols 80..719 of the 800x600 map for 640x512). Colours are shaded on
the raw grid and filtered with the 3x3 tent [1, 2, 1]^T [1, 2, 1] / 16 centred on those even raw pixels,
which anti-aliases and keeps the pixel-centre convention.

Outputs under DIR (V views, vid = 0..V-1):
  generic/                        MVSNet scene layout
    images/{vid:08d}.png          RGB, light 3 (gain 1.0)
    cams/{vid:08d}_cam.txt        E, K (full image), "depth_min depth_interval N depth_max", N = CAM_NUM_DEPTH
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
                                  (the ``lights`` argument: a count N writes 0..N-1, default all 7)
    Depths_raw/scan1/depth_map_{vid:04d}.pfm       raw-grid depth, see above
    Depths_raw/scan1/depth_visual_{vid:04d}.png    greyscale, 255 where raw depth > 0
  dtu_eval/                       DTU evaluation layout (SampleSet "MVS Data")
    Points/stl/stl001_total.ply   visible-surface GT: all views' back-projected GT depth, one point per
                                  gt_voxel cube (float32 x, y, z; points lie exactly on the mesh); the
                                  voxel is 0.4 mm x 640 / W by default (0.4 / 0.8 / 1.6 mm at W = 640 /
                                  320 / 160, about the pixel footprint on the surface)
    ObsMask/ObsMask1_10.mat       ObsMask (bool [X, Y, Z]: voxels within 10 mm of a GT point), BB (2x3,
                                  voxel-centre min/max xyz), Res (voxel size, 2 mm)
    ObsMask/Plane1.mat            P = [0, 0, 1, -0.5]^T (4x1): completeness ignores the ground
  mesh.ply                        the scene mesh (float32 vertices, faces with an "object" index),
                                  written with dtu_eval
  scene.json                      seed, sizes, cameras, depth ranges, objects, layouts, lights, sha256 of
                                  every file this render wrote (always written)

``layouts`` picks the folders to write; the rendering and every file's bytes are the same whichever are
chosen. PNGs are written with zlib level 9 (the images are fine texture and compress little: ~1.6 B/px).

Depth ranges: per view, depth_min = floor(0.95 min GT), depth_max = ceil(1.05 max GT) and
depth_interval = (depth_max - depth_min) / (N - 1), so the N hypotheses d_min + k interval end at depth_max
(N = :data:`~monomvsnet.data.io.CAM_NUM_DEPTH`, MVSNet's 192).
"""

from __future__ import annotations

import argparse
import hashlib
import inspect
import io
import logging
import os
import sys
import time
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import open3d as o3d
import scipy.io
from scipy import ndimage

from monomvsnet.atomic import atomic_write_bytes, atomic_write_json
from monomvsnet.data.common import view_selection_score
from monomvsnet.data.io import (
    CAM_NUM_DEPTH,
    imwrite_atomic,
    write_cam_file,
    write_image,
    write_pair_file,
    write_pfm,
)
from monomvsnet.errors import run_cli
from monomvsnet.eval.pointcloud import write_ply

logger = logging.getLogger(__name__)

DTU_CROP = (80, 44)  # DTU training: columns/rows cut from each side of the /2 raw depth (640x512 images)
# Default image W x H: DTU's training-cam size, keeping all layouts at ~15 MB. The network needs multiples of
# 64 (320x256 is the smallest DTU-shaped size it takes).
DEFAULT_SIZE = (160, 128)
LAYOUTS = ("generic", "dtu_test", "dtu_training", "dtu_eval")
LIGHT_GAINS = (0.70, 0.80, 0.90, 1.00, 1.10, 1.20, 1.30)  # DTU's 7 lights, as brightness variations
TEST_LIGHT = 3  # the light of the generic / dtu_test images (DTU evaluates "l3")
# GT cloud voxel at W = 640 (scaled by 640 / W, see default_gt_voxel): DTU's STL spacing is 0.2 mm, but at
# 640x512 pixels are ~0.45 mm apart on the surface, and 0.4 mm keeps the cloud at ~1.4 M points (17 MB).
GT_VOXEL_MM = 0.4
OBS_RES_MM, OBS_MARGIN_MM = 2.0, 10.0  # ObsMask voxel size; DTU's margin (the "_10" of ObsMask1_10.mat)
PLANE = (0.0, 0.0, 1.0, -0.5)  # Plane1.mat: P . [X, 1] > 0 keeps points above the ground (z > 0.5 mm)
_CELL_SIZES_MM = (1.2, 3.5, 10.0)
_OCTAVE_WEIGHTS = (0.5, 0.3, 0.2)
_LIGHT_DIR = np.array([0.4, -0.6, 1.0]) / np.linalg.norm([0.4, -0.6, 1.0])
_AMBIENT, _DIFFUSE, _EXPOSURE = 0.35, 0.65, 0.95 * 255.0
_PNG_PARAMS = [cv2.IMWRITE_PNG_COMPRESSION, 9, cv2.IMWRITE_PNG_STRATEGY, cv2.IMWRITE_PNG_STRATEGY_FILTERED]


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


def _box(
    name: str, size: tuple, centre: tuple, angle: float, colour: tuple, textured: bool = True
) -> SceneObject:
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
            normals += [sign * R[:, axis]] * 2
    v = _affine(np.concatenate(verts) * np.asarray(size), R, np.asarray(centre, dtype=np.float64))
    return SceneObject(name, v, np.array(tris, np.int32), np.array(normals), np.asarray(colour), textured)


def _from_o3d(name: str, mesh: o3d.geometry.TriangleMesh, offset: tuple, colour: np.ndarray) -> SceneObject:
    v = np.asarray(mesh.vertices) + np.asarray(offset)
    t = np.asarray(mesh.triangles).astype(np.int32)
    return SceneObject(name, v, t, _face_normals(v, t), np.asarray(colour))


def build_scene(seed: int = 0) -> list[SceneObject]:
    """The scene's objects (ground, sphere, box, torus, textureless_box, pole), in this order."""
    rng = np.random.default_rng(seed)
    colours = rng.uniform(0.45, 0.95, size=(5, 3))
    jitter = rng.uniform(-6.0, 6.0, size=(6, 2))

    def at(k: int, x: float, y: float, z: float) -> tuple:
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
        _from_o3d(
            "sphere", o3d.geometry.TriangleMesh.create_sphere(38.0, 60), at(1, -65, 35, 38), colours[1]
        ),
        _box("box", (60, 50, 70), at(2, 60, 45, 35), rng.uniform(0.2, 1.2), colours[2]),
        _from_o3d(
            "torus",
            o3d.geometry.TriangleMesh.create_torus(32.0, 11.0, 60, 24),
            at(3, -55, -55, 11),
            colours[3],
        ),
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


@dataclass(frozen=True, eq=False)
class Scene:
    """The objects plus what rendering needs.

    Attributes:
        seed: the seed of :func:`make_scene`.
        objects: see :func:`build_scene`; object i is geometry id i of ``raycaster``.
        raycaster: Open3D ray-casting scene (float32 copies of the vertices).
        normals: [T_total, 3] face normals of all objects, object i's at ``normal_offsets[i]``.
        normal_offsets: [num_objects + 1] int.
        lattices: per texture octave, (rotation [3, 3], offset [3]) of its cell lattice.
    """

    seed: int
    objects: list[SceneObject]
    raycaster: o3d.t.geometry.RaycastingScene
    normals: np.ndarray
    normal_offsets: np.ndarray
    lattices: list[tuple[np.ndarray, np.ndarray]]


def make_scene(seed: int = 0) -> Scene:
    """Build the objects, the ray caster and the texture of one seed."""
    objects = build_scene(seed)
    raycaster = o3d.t.geometry.RaycastingScene()
    for i, obj in enumerate(objects):
        gid = raycaster.add_triangles(
            o3d.core.Tensor(obj.vertices.astype(np.float32)), o3d.core.Tensor(obj.triangles.astype(np.uint32))
        )
        assert gid == i, "Open3D numbers geometries in insertion order"
    rng = np.random.default_rng([seed, 1])
    lattices = [(np.linalg.qr(rng.normal(size=(3, 3)))[0], rng.uniform(0, 100, 3)) for _ in _CELL_SIZES_MM]
    return Scene(
        seed=seed,
        objects=objects,
        raycaster=raycaster,
        normals=np.concatenate([o.normals for o in objects]),
        normal_offsets=np.cumsum([0] + [len(o.triangles) for o in objects]),
        lattices=lattices,
    )


def make_cameras(num_views: int = 16, width: int = 640, height: int = 512) -> tuple[np.ndarray, np.ndarray]:
    """Intrinsics [3, 3] (shared) and world-to-camera extrinsics [V, 4, 4] on two arcs around the scene."""
    K = np.array([[2.25 * width, 0.0, (width - 1) / 2], [0.0, 2.25 * width, (height - 1) / 2], [0, 0, 1.0]])
    target = np.array([0.0, 0.0, 30.0])
    n_low = (num_views + 1) // 2
    rows = [
        (30.0, 670.0, np.linspace(-60, 60, n_low)),
        (45.0, 630.0, np.linspace(52, -52, num_views - n_low)),
    ]
    extrinsics = []
    for elevation, radius, azimuths in rows:  # serpentine order: consecutive ids are neighbours
        el = np.deg2rad(elevation)
        for az in np.deg2rad(azimuths):
            centre = target + radius * np.array(
                [np.cos(el) * np.sin(az), -np.cos(el) * np.cos(az), np.sin(el)]
            )
            forward = (target - centre) / np.linalg.norm(target - centre)
            right = np.cross(forward, [0.0, 0.0, 1.0])
            right /= np.linalg.norm(right)
            R = np.stack([right, np.cross(forward, right), forward])  # rows: camera x (right), y (down), z
            E = np.eye(4)
            E[:3, :3], E[:3, 3] = R, -R @ centre
            extrinsics.append(E)
    return K, np.stack(extrinsics)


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


def _affine(x: np.ndarray, M: np.ndarray, b: np.ndarray | None = None) -> np.ndarray:
    """x @ M.T + b for [..., 3] points, by columns: faster than matmul with a 3-long inner dimension,
    and elementwise float ops round the same on every machine (BLAS kernels need not)."""
    out = np.stack(
        [x[..., 0] * M[k, 0] + x[..., 1] * M[k, 1] + x[..., 2] * M[k, 2] for k in range(len(M))], -1
    )
    return out if b is None else out + b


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


def _to_uint8(radiance: np.ndarray, gain: float = 1.0) -> np.ndarray:
    return np.clip(np.rint(radiance * gain), 0, 255).astype(np.uint8)


def backproject(depth: np.ndarray, K: np.ndarray, E: np.ndarray) -> np.ndarray:
    """World points [N, 3] of the pixels with depth > 0 (row-major order), pixel-centre convention."""
    v, u = np.nonzero(depth > 0)
    d_cam = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones(len(u))], -1)
    R, t = E[:3, :3], E[:3, 3]
    return depth[v, u].astype(np.float64)[:, None] * _affine(d_cam, R.T) - R.T @ t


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
            x = _affine(X, extrinsics[j][:3, :3], extrinsics[j][:3, 3])
            z = x[:, 2]
            u = np.rint(K[0, 0] * x[:, 0] / z + K[0, 2]).astype(np.int64)
            v = np.rint(K[1, 1] * x[:, 1] / z + K[1, 2]).astype(np.int64)
            inside = (z > 0) & (u >= 0) & (u < width) & (v >= 0) & (v < height)
            d_j = np.zeros_like(z)
            d_j[inside] = depths[j][v[inside], u[inside]]
            seen = inside & (np.abs(d_j - z) < 0.01 * z)
            scores[i, j] = view_selection_score(X[seen], centres[i], centres[j]).sum()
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
    atomic_write_bytes(path, bytes(data))


def _write_png(path: Path, image: np.ndarray) -> None:
    """Write an RGB uint8 [H, W, 3] image, or a bool [H, W] mask as greyscale 0 / 255, as a PNG compressed
    with zlib level 9 and the "filtered" strategy (about 5% smaller than OpenCV's default, level 1)."""
    if image.dtype == bool:
        pixels = np.where(image, 255, 0).astype(np.uint8)
    else:
        pixels = cv2.cvtColor(np.ascontiguousarray(image), cv2.COLOR_RGB2BGR)
    imwrite_atomic(path, pixels, _PNG_PARAMS)


def _depth_range(depth: np.ndarray) -> list:
    d_min = float(np.floor(0.95 * depth[depth > 0].min()))
    d_max = float(np.ceil(1.05 * depth[depth > 0].max()))
    return [d_min, (d_max - d_min) / (CAM_NUM_DEPTH - 1), CAM_NUM_DEPTH, d_max]


def _select_pairs(depths: np.ndarray, K: np.ndarray, extrinsics: np.ndarray) -> tuple[list, list]:
    num_views, _, width = depths.shape
    scores = _pair_scores(depths, K, extrinsics, stride=max(1, width // 80))
    pairs, pair_scores = [], []
    for i in range(num_views):
        order = [int(j) for j in np.argsort(-scores[i], kind="stable") if j != i][: min(10, num_views - 1)]
        pairs.append((i, order))
        pair_scores.append([round(float(scores[i, j]), 3) for j in order])
    return pairs, pair_scores


def _check_size(num_views: int, width: int, height: int) -> None:
    if num_views < 2 or width % 4 or height % 4 or width <= 0 or height <= 0:
        raise ValueError(f"need >= 2 views and W, H divisible by 4, got {num_views} views, {width}x{height}")


def check_layouts(layouts: Sequence[str]) -> tuple[str, ...]:
    """The distinct names of ``layouts`` in :data:`LAYOUTS` order; a clear error for anything else."""
    if isinstance(layouts, str):
        raise TypeError(
            f"layouts must be a sequence of names, e.g. ('generic', 'dtu_eval'), not the string {layouts!r}"
        )
    names = list(layouts)
    unknown = [n for n in names if n not in LAYOUTS]
    if unknown or not names:
        what = f"unknown layout(s) {', '.join(map(repr, unknown))}" if unknown else "no layout given"
        raise ValueError(f"{what}; valid layouts: {', '.join(LAYOUTS)}")
    return tuple(n for n in LAYOUTS if n in names)


def check_lights(lights: int | Sequence[int]) -> tuple[int, ...]:
    """Light indices to write: an int N means lights 0..N-1; a sequence names indices in 0..6."""
    count = len(LIGHT_GAINS)
    if isinstance(lights, (int, np.integer)):
        if not 1 <= lights <= count:
            raise ValueError(
                f"lights must be 1..{count} (a count) or light indices 0..{count - 1}, got {lights}"
            )
        return tuple(range(int(lights)))
    indices = sorted({int(k) for k in lights})
    if not indices or indices[0] < 0 or indices[-1] >= count:
        raise ValueError(f"light indices must be in 0..{count - 1} (at least one), got {list(lights)}")
    return tuple(indices)


def default_gt_voxel(width: int) -> float:
    """GT cloud voxel (mm) for W pixel wide images: GT_VOXEL_MM at W = 640, scaled like the pixel size."""
    return round(GT_VOXEL_MM * 640 / width, 6)


def render_scene(
    out_dir: str | os.PathLike,
    seed: int = 0,
    num_views: int = 16,
    width: int = DEFAULT_SIZE[0],
    height: int = DEFAULT_SIZE[1],
    *,
    layouts: Sequence[str] = LAYOUTS,
    lights: int | Sequence[int] = 7,
    gt_voxel_mm: float | None = None,
) -> dict:
    """Render the scene and write the chosen layouts of the module docstring under ``out_dir``.

    Args:
        out_dir: output folder (created; existing files with the same names are overwritten, other files
            are left alone and are not listed in scene.json).
        seed: texture / colour / placement seed.
        num_views: number of cameras V (>= 2).
        width, height: image size W x H, both divisible by 4 (DTU training cams are for W/4 x H/4);
            the network needs multiples of 64.
        layouts: which of :data:`LAYOUTS` to write ("generic", "dtu_test", "dtu_training", "dtu_eval");
            mesh.ply comes with "dtu_eval", scene.json always. The rendering does not depend on the choice:
            a file is byte-identical whichever layouts are written with it.
        lights: the DTU-training lights to write, a count N (lights 0..N-1) or indices in 0..6.
        gt_voxel_mm: GT cloud voxel, default :func:`default_gt_voxel` (1.6 / 0.8 / 0.4 mm at W = 160 /
            320 / 640).

    Returns:
        The contents of ``scene.json``: seed, sizes (image, raw), intrinsics (image, raw, training),
        extrinsics [V][4][4], per-view ``depth_ranges`` [depth_min, depth_interval, CAM_NUM_DEPTH, depth_max],
        ``pairs`` (source ids per view), objects, ``layouts``, ``lights``, ``gt_voxel_mm``,
        ``num_gt_points`` (None without "dtu_eval") and ``files`` = {path: sha256} of the files written.

    Raises:
        ValueError, TypeError: bad sizes, layouts or lights.
    """
    _check_size(num_views, width, height)
    layouts = check_layouts(layouts)
    light_ids = check_lights(lights)
    gt_voxel = default_gt_voxel(width) if gt_voxel_mm is None else float(gt_voxel_mm)
    if not gt_voxel > 0:
        raise ValueError(f"gt_voxel_mm must be > 0, got {gt_voxel_mm}")
    start = time.perf_counter()
    root = Path(out_dir)
    scene = make_scene(seed)
    K, extrinsics = make_cameras(num_views, width, height)
    K_train = K.copy()
    K_train[:2] /= 4.0
    gen, test, train = root / "generic", root / "dtu_test" / "scan1", root / "dtu_training"
    folders = {
        "generic": (gen / "images", gen / "cams", gen / "depths", gen / "masks"),
        "dtu_test": (test / "images", test / "cams"),
        "dtu_training": (
            train / "Cameras/train",
            train / "Rectified/scan1_train",
            train / "Depths_raw/scan1",
        ),
        "dtu_eval": (root / "dtu_eval/Points/stl", root / "dtu_eval/ObsMask"),
    }
    root.mkdir(parents=True, exist_ok=True)
    for layout in layouts:
        for folder in folders[layout]:
            folder.mkdir(parents=True, exist_ok=True)
    written: list[Path] = []

    def out(path: Path) -> Path:
        written.append(path)
        return path

    cam_folders = [(gen / "cams", K)] if "generic" in layouts else []
    cam_folders += [(test / "cams", K)] if "dtu_test" in layouts else []
    cam_folders += [(train / "Cameras/train", K_train)] if "dtu_training" in layouts else []
    shade = bool({"generic", "dtu_test", "dtu_training"} & set(layouts))
    depths, ranges = [], []
    # NumPy and Open3D release the GIL in the heavy loops; map() keeps the view order.
    with ThreadPoolExecutor(max_workers=min(4, os.cpu_count() or 1)) as pool:
        rendered = pool.map(lambda E: render_view(scene, K, E, width, height, shade=shade), extrinsics)
        for vid, (view, E) in enumerate(zip(rendered, extrinsics)):
            depths.append(view["depth"])
            ranges.append(_depth_range(view["depth"]))
            for folder, K_file in cam_folders:
                write_cam_file(out(folder / f"{vid:08d}_cam.txt"), E, K_file, *ranges[-1])
            image = _to_uint8(view["radiance"]) if shade else None
            if "generic" in layouts:
                _write_png(out(gen / "images" / f"{vid:08d}.png"), image)
                write_pfm(out(gen / "depths" / f"{vid:08d}.pfm"), view["depth"])
                _write_png(out(gen / "masks" / f"{vid:08d}.png"), view["depth"] > 0)
            if "dtu_test" in layouts:
                write_image(out(test / "images" / f"{vid:08d}.jpg"), image)
            if "dtu_training" in layouts:
                raw_dir, rect_dir = train / "Depths_raw/scan1", train / "Rectified/scan1_train"
                for light in light_ids:
                    rgb = image if light == TEST_LIGHT else _to_uint8(view["radiance"], LIGHT_GAINS[light])
                    _write_png(out(rect_dir / f"rect_{vid + 1:03d}_{light}_r5000.png"), rgb)
                write_pfm(out(raw_dir / f"depth_map_{vid:04d}.pfm"), view["depth_raw"])
                _write_png(out(raw_dir / f"depth_visual_{vid:04d}.png"), view["depth_raw"] > 0)
    depths = np.stack(depths)

    pairs, pair_scores = _select_pairs(depths, K, extrinsics)
    pair_files = {
        "generic": gen / "pair.txt",
        "dtu_test": test / "pair.txt",
        "dtu_training": train / "Cameras/pair.txt",
    }
    for layout in layouts:
        if layout in pair_files:
            write_pair_file(out(pair_files[layout]), pairs, pair_scores)
    num_gt_points = None
    if "dtu_eval" in layouts:
        points = np.concatenate([backproject(d, K, E) for d, E in zip(depths, extrinsics)])
        gt = _voxel_dedup(points, gt_voxel)
        num_gt_points = len(gt)
        write_ply(out(root / "dtu_eval/Points/stl/stl001_total.ply"), gt)
        _write_mat(out(root / "dtu_eval/ObsMask/ObsMask1_10.mat"), _obs_mask(gt))
        _write_mat(out(root / "dtu_eval/ObsMask/Plane1.mat"), {"P": np.array(PLANE).reshape(4, 1)})
        mesh = scene_mesh(scene.objects)
        labels = np.concatenate([np.full(len(o.triangles), i) for i, o in enumerate(scene.objects)])
        write_ply(
            out(root / "mesh.ply"),
            np.asarray(mesh.vertices),
            faces=np.asarray(mesh.triangles),
            face_labels=labels,
        )

    K_raw, raw_width, raw_height = raw_camera(K, width, height)
    info = {
        "seed": seed,
        "num_views": num_views,
        "width": width,
        "height": height,
        "raw_width": raw_width,
        "raw_height": raw_height,
        "crop_margins_xy": list(crop_margins(width, height)),
        "intrinsics": K.tolist(),
        "intrinsics_raw": K_raw.tolist(),
        "intrinsics_train": K_train.tolist(),
        "extrinsics": extrinsics.tolist(),
        "depth_ranges": ranges,
        "pairs": [src for _, src in pairs],
        "layouts": list(layouts),
        "lights": list(light_ids),
        "light_gains": list(LIGHT_GAINS),
        "objects": [o.name for o in scene.objects],
        "gt_voxel_mm": gt_voxel,
        "num_gt_points": num_gt_points,
        "files": {
            p.relative_to(root).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(set(written))
        },
    }
    atomic_write_json(root / "scene.json", info, indent=1, sort_keys=True)
    total = sum(p.stat().st_size for p in set(written)) + (root / "scene.json").stat().st_size
    logger.info(
        "rendered %d views %dx%d (%s) into %s in %.1f s: %d files, %.2f MB",
        num_views,
        width,
        height,
        ", ".join(layouts),
        root,
        time.perf_counter() - start,
        len(info["files"]) + 1,
        total / 1e6,
    )
    return info


def _parse_size(text: str) -> tuple[int, int]:
    try:
        width, height = (int(s) for s in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"size must be WxH, e.g. 320x256, got {text!r}") from None
    return width, height


def main(argv: list[str] | None = None) -> int:
    """Command line, see the module docstring: the exit status (2 with ``error: ...`` for a user error)."""
    return run_cli(_main, argv, prog="monomvsnet.data.synthetic")


def _main(argv: list[str]) -> None:
    defaults = {name: p.default for name, p in inspect.signature(render_scene).parameters.items()}
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--out", required=True, help="output folder")
    parser.add_argument("--seed", type=int, default=defaults["seed"])
    parser.add_argument("--views", type=int, default=defaults["num_views"])
    default_size = "{}x{}".format(defaults["width"], defaults["height"])
    size_help = f"image size WxH, both divisible by 4 (by 64 for the network), default {default_size}"
    parser.add_argument(
        "--size", type=_parse_size, default=(defaults["width"], defaults["height"]), help=size_help
    )
    parser.add_argument(
        "--layouts",
        default=",".join(defaults["layouts"]),
        help=f"comma-separated layouts to write, from {','.join(LAYOUTS)} (default: all)",
    )
    parser.add_argument(
        "--lights", type=int, default=defaults["lights"], help="DTU-training lights 0..N-1 to write (1..7)"
    )
    parser.add_argument(
        "--gt-voxel",
        type=float,
        default=defaults["gt_voxel_mm"],
        help="GT cloud voxel, mm (default 0.4 * 640 / W)",
    )
    args = parser.parse_args(argv)
    try:
        layouts = check_layouts([name.strip() for name in args.layouts.split(",") if name.strip()])
        check_lights(args.lights)
        _check_size(args.views, *args.size)
        if args.gt_voxel is not None and not args.gt_voxel > 0:
            raise ValueError(f"--gt-voxel must be > 0, got {args.gt_voxel}")
    except ValueError as exc:
        parser.error(str(exc))
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    width, height = args.size
    render_scene(
        args.out,
        seed=args.seed,
        num_views=args.views,
        width=width,
        height=height,
        layouts=layouts,
        lights=args.lights,
        gt_voxel_mm=args.gt_voxel,
    )


if __name__ == "__main__":
    sys.exit(main())
