"""The synthetic scene: textured boxes and spheres on a ground plane, and the camera ring around it."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import open3d as o3d

_CELL_SIZES_MM = (1.2, 3.5, 10.0)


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


def affine(x: np.ndarray, M: np.ndarray, b: np.ndarray | None = None) -> np.ndarray:
    """x @ M.T + b for [..., 3] points, by columns: faster than matmul with a 3-long inner dimension,
    and elementwise float ops round the same on every machine (BLAS kernels need not)."""
    out = np.stack(
        [x[..., 0] * M[k, 0] + x[..., 1] * M[k, 1] + x[..., 2] * M[k, 2] for k in range(len(M))], -1
    )
    return out if b is None else out + b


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
    v = affine(np.concatenate(verts) * np.asarray(size), R, np.asarray(centre, dtype=np.float64))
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
