"""The 3D viewer (monomvsnet-view): its inputs, the back-projection it shows, and the page drawn in a real
headless browser (Debian's chromium driven by selenium; no browser is downloaded).

The browser test starts the viewer on the demo's synthetic scene (its size and views), fused from the GT
depth, loads the page, waits until the scene is drawn, and measures what the cloud and the frusta put on
the canvas by hiding them from the server and taking the pixels that change.
"""

import shutil
import socket
import time

import cv2
import numpy as np
import pytest

from monomvsnet.config.resources import shipped_preset
from monomvsnet.data.io import read_image, read_pfm, write_image
from monomvsnet.data.outputs import ScanOutputs, write_maps
from monomvsnet.data.ply import write_ply
from monomvsnet.fusion.config import load_fusion_config
from monomvsnet.fusion.scan import fuse_scan
from monomvsnet.viewer import CameraView, backproject_view, cameras_from_outputs, main

CHROMIUM, CHROMEDRIVER = shutil.which("chromium"), shutil.which("chromedriver")
BROWSER_FLAGS = (
    "--headless=new --no-sandbox --use-angle=swiftshader --enable-unsafe-swiftshader "
    "--disable-background-networking --disable-component-update --disable-sync --no-first-run "
    "--window-size=800,600"
).split()
# The browser draws with SwiftShader on the CPU, which takes seconds per frame for the demo's whole cloud
# (about 650,000 points) and then misses the driver's screenshot deadline: the viewer shows a random
# 100,000 of them, which cover the same area.
BROWSER_POINTS = 100_000
# The cloud covers at least this share of the canvas in the initial view, and the frusta at least this one.
MIN_CLOUD_SHARE, MIN_FRUSTA_SHARE = 0.08, 0.03


def one_error_line(capsys) -> str:
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("monomvsnet-view: error: ") and "Traceback" not in err[0]
    return err[0]


def test_bad_inputs_get_one_line_errors(tmp_path, capsys):
    """A PLY without vertices, a folder that is no test.py output, a missing PLY: exit 2, one line (before
    viser is needed)."""
    empty = tmp_path / "empty.ply"
    write_ply(empty, np.zeros((0, 3), np.float32))
    assert main([str(empty)]) == 2
    assert "has no vertices" in one_error_line(capsys)
    cloud = tmp_path / "cloud.ply"
    write_ply(cloud, np.ones((5, 3), np.float32))
    (tmp_path / "photos").mkdir()
    assert main([str(cloud), "--outputs", str(tmp_path / "photos")]) == 2
    assert "not a test.py output folder" in one_error_line(capsys)
    assert main([str(cloud), "--scene", str(tmp_path / "photos")]) == 2
    assert "no cams/" in one_error_line(capsys)
    assert main([str(tmp_path / "missing.ply")]) == 2
    assert "missing.ply" in one_error_line(capsys)
    (tmp_path / "text.ply").write_text("not a point cloud\n")
    assert main([str(tmp_path / "text.ply")]) == 2
    assert "text.ply: not a PLY file" in one_error_line(capsys)
    assert main([str(cloud), "--max-points", "-1"]) == 2
    assert "--max-points -1" in one_error_line(capsys)


def test_a_missing_view_file_gets_a_one_line_error(demo_cloud, tmp_path, capsys):
    """An output folder where view 3 has its depth map but lost its camera file: exit 2, one line naming that
    file."""
    out, ply = demo_cloud
    broken = tmp_path / "outputs"
    shutil.copytree(out / "generic", broken / "generic")
    (broken / "generic" / "cams" / "00000003_cam.txt").unlink()
    assert main([str(ply), "--outputs", str(broken)]) == 2
    assert f"{broken / 'generic' / 'cams' / '00000003_cam.txt'}: No such file" in one_error_line(capsys)


def test_backprojection_of_a_plane_is_the_plane():
    """A fronto-parallel plane at 500 mm seen by a camera at world (10, 0, -100) with identity rotation:
    every point has world z = 400 and x = (u - cx) 500 / f + 10 (known answer); confidences come along."""
    H, W, f = 8, 12, 20.0
    K = np.array([[f, 0, (W - 1) / 2], [0, f, (H - 1) / 2], [0, 0, 1]])
    E = np.eye(4)
    E[:3, 3] = [-10.0, 0.0, 100.0]  # world-to-camera: t = -C
    depth = np.full((H, W), 500.0, np.float32)
    depth[0, 0] = 0.0
    conf = np.linspace(0, 1, H * W, dtype=np.float32).reshape(H, W)
    view = CameraView("v", K, E, np.zeros((H, W, 3), np.uint8), depth, conf)
    xyz, rgb, c = backproject_view(view, stride=1)
    assert len(xyz) == H * W - 1 and rgb.shape == (H * W - 1, 3)
    np.testing.assert_allclose(xyz[:, 2], 400.0, rtol=1e-6)
    u = np.tile(np.arange(W), H)[1:]
    np.testing.assert_allclose(xyz[:, 0], (u - K[0, 2]) * 500 / f + 10.0, rtol=1e-5)
    np.testing.assert_array_equal(c, conf.reshape(-1)[1:])


@pytest.fixture(scope="module")
def demo_cloud(tmp_path_factory, synthetic_scene, one_torch_thread):
    """The demo's scene (size and views) in test.py's layout from its GT depth, confidence a left-to-right
    ramp, fused: (output folder, PLY)."""
    from monomvsnet.demo import SCENE_SIZE, SCENE_VIEWS

    root = tmp_path_factory.mktemp("viewer")
    rendered = synthetic_scene(
        num_views=SCENE_VIEWS, width=SCENE_SIZE[0], height=SCENE_SIZE[1], layouts=("generic",)
    )
    scene = rendered / "generic"
    out = ScanOutputs(root / "outputs" / "generic")
    out.make_dirs()
    for v in range(SCENE_VIEWS):
        gt = read_pfm(scene / "depths" / f"{v:08d}.pfm")
        ramp = np.broadcast_to(np.linspace(0.6, 1.0, gt.shape[1], dtype=np.float32), gt.shape).copy()
        write_maps(out, v, gt, ramp)
        shutil.copy(scene / "cams" / f"{v:08d}_cam.txt", out.cam(v))
        write_image(out.image(v), read_image(scene / "images" / f"{v:08d}.png"))
    shutil.copy(scene / "pair.txt", out.pair)
    cfg = load_fusion_config(shipped_preset("fusion_dtu"), ["ply_name=points.ply"], str(root / "outputs"))
    result = fuse_scan(cfg, "generic")
    return root / "outputs", result.ply


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture
def viewer(demo_cloud):
    pytest.importorskip("viser", reason="the viewer extra is not installed: pip install -e '.[viewer]'")
    from monomvsnet.viewer import Viewer, load_cloud

    out, ply = demo_cloud
    xyz, rgb = load_cloud(ply)
    v = Viewer(xyz, rgb, cameras_from_outputs(out), port=free_port(), max_points=BROWSER_POINTS)
    assert v.num_points == BROWSER_POINTS < len(xyz)
    yield v
    v.stop()


def test_depth_map_toggle_and_confidence_threshold(viewer):
    """One view's depth map is shown with the pixels at or above the threshold: all of them at 0, fewer
    at 0.8 (the ramp), none above 1; "none" hides it."""
    everything = viewer.show_depth("00000003", 0.0)
    assert everything > 1000 and viewer.depth is not None
    some = viewer.show_depth("00000003", 0.8)
    assert 0.3 * everything < some < 0.7 * everything
    assert viewer.show_depth("00000003", 1.01) == 0 and viewer.depth is None
    viewer.show_depth("00000003", 0.0)
    assert viewer.show_depth("none", 0.0) == 0 and viewer.depth is None


def _frame(driver) -> np.ndarray:
    return cv2.imdecode(np.frombuffer(driver.get_screenshot_as_png(), np.uint8), cv2.IMREAD_COLOR)


def stable_frame(driver, condition=lambda f: True, timeout: float = 120.0) -> np.ndarray:
    """The first screenshot that meets ``condition`` and equals the one 1.5 s later (rendering done)."""
    deadline, last = time.monotonic() + timeout, None
    while time.monotonic() < deadline:
        frame = _frame(driver)
        if last is not None and np.array_equal(frame, last) and condition(frame):
            return frame
        last = frame
        time.sleep(1.5)
    raise AssertionError("the page did not settle on a drawn scene in time")


def changed(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.abs(a.astype(int) - b.astype(int)).max(axis=2) > 24


@pytest.mark.slow
@pytest.mark.skipif(
    CHROMIUM is None or CHROMEDRIVER is None,
    reason="no browser: Debian's chromium and chromium-driver are not installed "
    "(apt-get install chromium chromium-driver)",
)
def test_viewer_draws_the_cloud_and_frusta_in_a_headless_browser(viewer):
    """In Debian's chromium (software WebGL): the page connects and draws; hiding the cloud changes at least
    MIN_CLOUD_SHARE of the canvas, hiding the frusta at least MIN_FRUSTA_SHARE, showing a depth map changes
    it again."""
    webdriver = pytest.importorskip(
        "selenium.webdriver", reason="selenium is not installed (the dev extra has it)"
    )
    from selenium.webdriver.chrome.service import Service

    options = webdriver.ChromeOptions()
    options.binary_location = CHROMIUM
    for flag in BROWSER_FLAGS:
        options.add_argument(flag)
    # With the driver's path given, selenium skips Selenium Manager (which would look up and download one).
    driver = webdriver.Chrome(service=Service(CHROMEDRIVER), options=options)
    try:
        driver.get(viewer.url)
        deadline = time.monotonic() + 60
        while not viewer.server.get_clients() and time.monotonic() < deadline:
            time.sleep(0.5)
        assert viewer.server.get_clients(), "the page never connected to the viewer"
        blank = None
        viewer.cloud.visible = False
        for f in viewer.frusta:
            f.visible = False
        blank = stable_frame(driver, lambda f: "fused cloud" in driver.page_source)
        for f in viewer.frusta:
            f.visible = True
        frusta = stable_frame(driver, lambda f: changed(f, blank).any())
        viewer.cloud.visible = True
        full = stable_frame(driver, lambda f: not np.array_equal(f, frusta))
        canvas = driver.find_element("tag name", "canvas").size
        area = canvas["width"] * canvas["height"]
        cloud_share = changed(full, frusta).sum() / area
        frusta_share = changed(frusta, blank).sum() / area
        assert cloud_share >= MIN_CLOUD_SHARE, cloud_share
        assert frusta_share >= MIN_FRUSTA_SHARE, frusta_share
        # The frusta are drawn in their colour (230, 60, 40): red pixels where they appeared.
        b, g, r = (frusta[changed(frusta, blank)].astype(int)).T
        assert np.mean((r > 150) & (g < 120) & (b < 110)) > 0.2
        viewer.cloud.visible = False
        viewer.show_depth("00000003", 0.0)
        depth = stable_frame(driver, lambda f: not np.array_equal(f, full))
        assert changed(depth, frusta).sum() / area >= MIN_CLOUD_SHARE / 4
    finally:
        driver.quit()
