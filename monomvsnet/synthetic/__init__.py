"""Synthetic DTU-scale multi-view-stereo scene, ray cast with Open3D on the CPU, deterministic per seed.

Run ``python -m monomvsnet.synthetic --out DIR [--seed 0] [--views 16] [--size 160x128]
[--layouts generic,dtu_test,dtu_training,dtu_eval] [--lights 7] [--gt-voxel MM]`` or call
:func:`render_scene`.

Defaults: 16 views of 160x128 pixels (DTU's training-cam size, the DTU crop geometry at 1/4 scale), all
four layouts, all 7 training lights: 264 files, 14.95 MB. The network needs W and H divisible by 64: use
``--size 320x256`` for it (the demo does, with only ``--layouts generic,dtu_eval``: 12.0 MB) and
``--size 640x512`` for DTU's full size (rendering times in docs/performance.md). Output sizes (MB =
10^6 bytes) of 16 views with all 7 lights:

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
(N = :data:`~monomvsnet.data.cams.CAM_NUM_DEPTH`, MVSNet's 192).
"""

from .cli import main
from .dataset_folders import DEFAULT_SIZE, LAYOUTS, render_scene
from .render import backproject, cast_depth, render_view
from .scene import Scene, build_scene, make_cameras, make_scene, scene_mesh

__all__ = [
    "DEFAULT_SIZE",
    "LAYOUTS",
    "Scene",
    "backproject",
    "build_scene",
    "cast_depth",
    "main",
    "make_cameras",
    "make_scene",
    "render_scene",
    "render_view",
    "scene_mesh",
]
