"""``monomvsnet-view points.ply [--scene SCENE_DIR | --outputs OUT_DIR] [--port N]``: an interactive 3D
viewer of a fused cloud and the cameras that made it, in the web browser.

It shows the cloud, each camera as a frustum with its image as a thumbnail (``--outputs``: the views of a
test.py output folder or the demo's folder; ``--scene``: the cameras of a scene in the generic layout,
``cams/``, ``images/`` and optionally GT ``depths/``), and in its panel: the cloud on or off, one view's
depth map back-projected into the scene, and a confidence threshold on that depth map.

Viewer library: viser, an optional extra (``pip install -e ".[viewer]"``; the core package never imports
it). It is the viewer of vggt; it serves a web client that ships inside its wheel (one HTML file), so the
viewer works offline and needs no display on the machine that runs it (a browser on any machine that
reaches the port will do, e.g. through ``ssh -L 8080:localhost:8080``).

Cameras follow the project's convention (OpenCV: x right, y down, z forward; E is world-to-camera), which
is also the frame of viser's camera frusta.
"""

from __future__ import annotations

import argparse
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from .data.cams import read_cam_file
from .data.io import read_image, read_pfm
from .data.outputs import ScanOutputs, is_scan_dir, read_cam, read_confidence, read_depth, read_view_image
from .data.ply import read_ply_points
from .utils.errors import UserError, run_cli

THUMBNAIL_WIDTH = 160  # pixels of a frustum's image
# The initial view: this many times the cameras' distance from the cloud and their field of view.
INITIAL_BACK, INITIAL_FOV, INITIAL_RAISE = 2.0, 1.6, 0.6
DEPTH_STRIDE = 2  # a back-projected depth map keeps every 2nd pixel in each direction
# The browser receives and draws every point it is sent: a larger cloud is shown as a random subset of this
# many points (the same subset every time), --max-points 0 shows all.
MAX_POINTS = 2_000_000


class ViewerError(UserError, ValueError):
    """A viewer input that is missing or empty, or viser not installed; the message says which."""


@dataclass(eq=False)
class CameraView:
    """One camera: its name, K [3, 3], E [4, 4] world-to-camera, image [H, W, 3] uint8 RGB and, when
    known, depth [H, W] (0 = none) and confidence [H, W]."""

    name: str
    K: np.ndarray
    E: np.ndarray
    image: np.ndarray
    depth: np.ndarray | None = None
    confidence: np.ndarray | None = None


def load_cloud(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """A PLY's vertices [N, 3] float32 and colours [N, 3] uint8 (grey without colours).

    Raises:
        ViewerError: the PLY has no vertices.
        MVSFormatError: not a PLY point cloud (named).
    """
    import plyfile

    xyz = read_ply_points(path).astype(np.float32)
    if len(xyz) == 0:
        raise ViewerError(f"{path}: the PLY has no vertices (nothing to show)")
    vertex = plyfile.PlyData.read(str(path))["vertex"].data
    names = vertex.dtype.names or ()
    if all(c in names for c in ("red", "green", "blue")):
        rgb = np.stack([vertex["red"], vertex["green"], vertex["blue"]], 1).astype(np.uint8)
    else:
        rgb = np.full((len(xyz), 3), 160, np.uint8)
    return xyz, rgb


def cameras_from_outputs(folder: str | Path) -> list[CameraView]:
    """The views of a test.py output folder (every scan), of one scan folder or of the demo's folder.

    Raises:
        ViewerError: no scan folder there.
    """
    folder = Path(folder)
    root = folder / "depth" if (folder / "metrics.json").is_file() and (folder / "depth").is_dir() else folder
    scans = [root] if is_scan_dir(root) else sorted(p for p in root.iterdir() if is_scan_dir(p))
    if not scans:
        raise ViewerError(f"{folder}: not a test.py output folder (no scan folder with a depth_est/ folder)")
    views = []
    for scan_dir in scans:
        scan = ScanOutputs(scan_dir)
        for v in scan.view_ids():
            name = f"{scan_dir.name}/{v:08d}" if len(scans) > 1 else f"{v:08d}"
            cam = read_cam(scan, v)
            views.append(
                CameraView(
                    name,
                    cam.intrinsic,
                    cam.extrinsic,
                    read_view_image(scan, v),
                    read_depth(scan, v),
                    read_confidence(scan, v),
                )
            )
    return views


def cameras_from_scene(folder: str | Path) -> list[CameraView]:
    """The cameras of a scene in the generic layout: ``cams/{id:08d}_cam.txt``, ``images/{id:08d}.*`` and,
    if present, the GT depth ``depths/{id:08d}.pfm`` (confidence 1).

    Raises:
        ViewerError: no camera file, or a camera without its image.
    """
    folder = Path(folder)
    cams = sorted((folder / "cams").glob("*_cam.txt")) if (folder / "cams").is_dir() else []
    if not cams:
        raise ViewerError(f"{folder}: no cams/*_cam.txt (a scene in the generic layout has them)")
    views = []
    for path in cams:
        stem = path.name[: -len("_cam.txt")]
        images = sorted((folder / "images").glob(f"{stem}.*"))
        if not images:
            raise ViewerError(f"{folder / 'images'}: no image of camera {path.name}")
        cam = read_cam_file(path)
        depth_path = folder / "depths" / f"{stem}.pfm"
        depth = read_pfm(depth_path) if depth_path.is_file() else None
        conf = np.ones_like(depth) if depth is not None else None
        views.append(CameraView(stem, cam.intrinsic, cam.extrinsic, read_image(images[0]), depth, conf))
    return views


def backproject_view(view: CameraView, stride: int = DEPTH_STRIDE) -> tuple[np.ndarray, ...]:
    """A view's depth map lifted into the world: points [N, 3] float32, colours [N, 3] uint8 and
    confidences [N] of every ``stride``-th pixel with depth > 0."""
    depth = view.depth[::stride, ::stride]
    v, u = np.nonzero(depth > 0)
    z = depth[v, u].astype(np.float64)
    u_full, v_full = u * stride, v * stride
    rays = np.linalg.inv(view.K) @ np.stack([u_full, v_full, np.ones_like(u_full)]).astype(np.float64)
    R, t = view.E[:3, :3], view.E[:3, 3]
    world = (R.T @ (rays * z - t[:, None])).T
    conf = view.confidence[v_full, u_full] if view.confidence is not None else np.ones(len(z))
    return world.astype(np.float32), view.image[v_full, u_full], conf.astype(np.float32)


def _wxyz(R: np.ndarray) -> np.ndarray:
    """The unit quaternion (w, x, y, z) of a rotation matrix."""
    from scipy.spatial.transform import Rotation

    x, y, z, w = Rotation.from_matrix(R).as_quat()
    return np.array([w, x, y, z])


class Viewer:
    """The viser server with the cloud, the frusta and the panel (module docstring).

    Attributes:
        server: the ``viser.ViserServer``.
        num_points: the number of the cloud's points shown (at most ``max_points``, 0 = no limit).
        cloud: the cloud's scene handle; ``frusta``: one handle per camera; ``depth``: the handle of the
            back-projected depth map shown (None when none is).
    """

    def __init__(
        self,
        xyz: np.ndarray,
        rgb: np.ndarray,
        views: list[CameraView],
        host: str = "127.0.0.1",
        port: int = 8080,
        max_points: int = MAX_POINTS,
    ) -> None:
        try:
            import viser
        except ImportError as exc:
            raise ViewerError(f'the viewer needs viser: pip install -e ".[viewer]" ({exc})') from exc
        self.views = {v.name: v for v in views}
        if 0 < max_points < len(xyz):
            keep = np.sort(np.random.default_rng(0).choice(len(xyz), max_points, replace=False))
            xyz, rgb = xyz[keep], rgb[keep]
        self.num_points = len(xyz)
        self.server = viser.ViserServer(host=host, port=port, verbose=False)
        centre = np.median(xyz, axis=0)
        extent = float(np.linalg.norm(np.percentile(xyz, 95, axis=0) - np.percentile(xyz, 5, axis=0)))
        self.extent = max(extent, 1e-6)
        self.point_size = self.extent / 250
        scene = self.server.scene
        self.cloud = scene.add_point_cloud(
            "/cloud", xyz, rgb, point_size=self.point_size, point_shape="circle"
        )
        self.frusta = []
        for v in views:
            H, W = v.image.shape[:2]
            R, t = v.E[:3, :3], v.E[:3, 3]
            thumb = cv2.resize(v.image, (THUMBNAIL_WIDTH, max(1, round(THUMBNAIL_WIDTH * H / W))))
            self.frusta.append(
                scene.add_camera_frustum(
                    f"/cameras/{v.name}",
                    fov=float(2 * np.arctan2(H / 2, v.K[1, 1])),
                    aspect=W / H,
                    scale=0.08 * self.extent,
                    thickness=0.004 * self.extent,
                    color=(230, 60, 40),
                    image=thumb,
                    wxyz=_wxyz(R.T),
                    position=-R.T @ t,
                )
            )
        self.depth = None
        gui = self.server.gui
        self.show_cloud = gui.add_checkbox("fused cloud", initial_value=True)
        with_depth = [name for name, v in self.views.items() if v.depth is not None]
        self.depth_view = gui.add_dropdown("depth map of view", ["none", *with_depth], initial_value="none")
        self.threshold = gui.add_slider("confidence >=", min=0.0, max=1.0, step=0.01, initial_value=0.0)
        self.show_cloud.on_update(lambda _: setattr(self.cloud, "visible", self.show_cloud.value))
        self.depth_view.on_update(lambda _: self.show_depth(self.depth_view.value, self.threshold.value))
        self.threshold.on_update(lambda _: self.show_depth(self.depth_view.value, self.threshold.value))
        if views:
            self._initial_camera(views, centre)

    def _initial_camera(self, views: list[CameraView], centre: np.ndarray) -> None:
        """Look at the cloud from the direction of the cameras' mean position (above the cloud for cameras
        around it) raised by INITIAL_RAISE along their mean up direction, INITIAL_BACK x as far as the
        cameras and with INITIAL_FOV x their field of view (the cloud fills the view about as in the
        images, frusta in sight)."""
        positions = np.stack([-v.E[:3, :3].T @ v.E[:3, 3] for v in views])
        distance = float(np.median(np.linalg.norm(positions - centre, axis=1)))
        direction = positions.mean(0) - centre
        if np.linalg.norm(direction) < 0.1 * distance:  # cameras all around: behind the first one
            direction = positions[0] - centre
        up = np.mean([-v.E[:3, :3].T[:, 1] for v in views], axis=0)
        up /= max(np.linalg.norm(up), 1e-12)
        # Raised along the up direction, so that the frusta nearest that line do not hide the cloud.
        direction = direction / np.linalg.norm(direction) + INITIAL_RAISE * up
        H = views[0].image.shape[0]
        fov = float(2 * np.arctan2(H / 2, views[0].K[1, 1]))
        camera = self.server.initial_camera
        camera.position = centre + INITIAL_BACK * distance * direction / np.linalg.norm(direction)
        camera.look_at = centre
        camera.up = up
        camera.near, camera.far = 0.01 * distance, 20.0 * INITIAL_BACK * distance  # any scene unit
        camera.fov = min(INITIAL_FOV * fov, np.radians(100.0))

    def show_depth(self, name: str, threshold: float) -> int:
        """Show view ``name``'s back-projected depth map where its confidence >= ``threshold`` ("none":
        hide it); the number of points shown."""
        if self.depth is not None:
            self.depth.remove()
            self.depth = None
        if name == "none":
            return 0
        xyz, rgb, conf = backproject_view(self.views[name])
        keep = conf >= threshold
        if keep.any():
            self.depth = self.server.scene.add_point_cloud(
                "/depth_map", xyz[keep], rgb[keep], point_size=self.point_size, point_shape="circle"
            )
        return int(keep.sum())

    @property
    def url(self) -> str:
        return f"http://localhost:{self.server.get_port()}"

    def stop(self) -> None:
        self.server.stop()


def main(argv: list[str] | None = None) -> int:
    """``monomvsnet-view``: the exit status (2 with ``error: ...`` for a user error)."""
    return run_cli(_main, argv, prog="monomvsnet-view")


def _main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="monomvsnet-view", description=__doc__.split("\n\n")[0])
    parser.add_argument("ply", type=Path, help="the fused cloud (PLY)")
    group = parser.add_mutually_exclusive_group()
    group.add_argument("--scene", type=Path, help="a scene in the generic layout (its cameras, GT depth)")
    group.add_argument("--outputs", type=Path, help="test.py's output folder or the demo's folder")
    parser.add_argument("--port", type=int, default=8080, help="the port to serve on (default 8080)")
    parser.add_argument("--host", default="127.0.0.1", help="the address to serve on (0.0.0.0: all)")
    parser.add_argument(
        "--max-points",
        type=int,
        default=MAX_POINTS,
        help=f"show a random subset of this many points of a larger cloud (default {MAX_POINTS}; 0: all)",
    )
    args = parser.parse_args(argv)
    if args.max_points < 0:
        raise ViewerError(f"--max-points {args.max_points}: give a number of points >= 0 (0: all)")
    xyz, rgb = load_cloud(args.ply)
    views = []
    if args.outputs is not None:
        views = cameras_from_outputs(args.outputs)
    elif args.scene is not None:
        views = cameras_from_scene(args.scene)
    viewer = Viewer(xyz, rgb, views, args.host, args.port, args.max_points)
    shown = f"{viewer.num_points} of {len(xyz)}" if viewer.num_points < len(xyz) else f"{len(xyz)}"
    sys.stdout.write(f"viewer: {viewer.url} ({shown} points, {len(views)} cameras; Ctrl-C stops it)\n")
    sys.stdout.flush()
    try:
        while True:
            time.sleep(1.0)
    except KeyboardInterrupt:
        viewer.stop()
    return 0


if __name__ == "__main__":
    sys.exit(main())
