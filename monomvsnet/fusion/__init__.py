"""Depth-map fusion, the stage after inference: consistent reference depths lifted into one cloud per scan.

A separate stage after inference, re-runnable on its outputs (``python fusion.py --config
configs/fusion_dtu.yaml --input OUT_DIR [KEY=VALUE ...]``). Input: the scan folders ``OUT_DIR/{scan}`` that
test.py writes (:mod:`monomvsnet.data.outputs`: per view the final depth and its confidence at the
processed resolution, E (world-to-camera) and K of that resolution, the reference image for the point
colours), and per scan ``OUT_DIR/{scan}/pair.txt`` or ``{pair_dir}/{scan}/{pair_name}``.

Output: ``{output}/{ply_name}`` per scan (binary PLY, float32 xyz + uint8 rgb, vertices in pair-file
order of the references and row-major within a view) and, with ``save_masks``,
``{output}/{scan}/mask/{id:08d}_{photo,geo,final}.png``. A scan where no point survives gets a
warning naming it and no PLY. Next to each PLY ``{stem}.ply`` (also when no point survived), the fusion
record: ``{stem}.fusion.json`` (the scan folder, the rule, the resolved config and per view the pixels
with depth, passing the photometric test and kept) and ``{stem}.kept.npz`` (each view's kept-pixel
mask, bit-packed), which ``python -m monomvsnet.report`` shows.

Re-running (other thresholds) replaces the PLYs: every file is written to a temporary next to it and
renamed into place (:mod:`monomvsnet.utils.atomic`), so a PLY is always the complete result of one run, and a
failing or killed run leaves the earlier PLY as it was. A scan where no point survives must not keep an
earlier run's PLY (it would pass for this run's result): that file is deleted, with a warning naming it,
only once the whole run has succeeded. Out-of-range settings (``dynamic.conf=5``) are rejected when the
config is loaded, before any file is touched. Temporaries of the PLYs and masks that a killed run left
are removed when the next run of the same scan starts.

Per reference view and source (the consistency check of the authors' fusion scripts): back-project each
reference pixel with its depth, project into the source (:func:`geometry.plane_sweep_grid`), sample the
source depth there (bilinear, zeros outside, as :func:`geometry.sample_at_pixels`), lift that sample and
project it back into the reference: reprojected depth ``d'`` = its z, ``dist`` = pixel distance to the
start pixel, ``rel = |d' - D_ref| / D_ref``. A :class:`ConsistencyRule` holds strict thresholds per
level l; a source passes level l if ``dist < dist_l`` and ``rel < rel_l``; the pixel is geometrically
consistent if for some l at least ``min_count_l`` sources pass; the fused depth averages the reference
depth with the ``d'`` of the sources passing the last (loosest) level; the final mask is that and
``confidence > conf``. ``dynamic`` (DTU, as the authors' ``test_dtu_dypcd.py``): levels i = s..e-1 with
``dist_i = i dist_base`` and ``rel_i = log10(max(i, 1.05)) rel_base`` (law "log"; TnT's law "linear":
``i rel_base``), ``min_count_i = i``, and the fused depth replaced by the own depth where ``confidence >
conf_override``. The reference also accepts ``count_last >= e``; that is implied by ``count_last >= e -
1`` and left out. ``normal`` (``test_dtu_pcd.py``): one level, ``dist < 0.25``, ``rel < 0.001``, at
least 2.

Implementation: the cameras of a scan are read once; a depth map is read when a reference needs it and
at most ``cached_depths`` are held (:class:`~monomvsnet.fusion.stream.DepthCache`, which drops the map
needed last); each reference's points go to disk as they are made and are copied into the PLY at the end
(:class:`~monomvsnet.fusion.stream.PlyStream`), so that the memory does not grow with the number of views.
For each reference its sources (``source_chunk`` at a time) go through one batched torch pass, on the GPU
when there is one.
Camera matrices are combined in float64, per-pixel work runs in the depth maps' float32. Only pixels
with depth > 0 that pass the photometric test are checked (all pixels with depth > 0 when masks are
saved), which gives the same points. Per source and pixel the kernel keeps one number, the first level
it passes (:class:`LevelIndex`: arithmetic or a table lookup instead of L comparisons); per pixel, packed
integer fields count the sources at or below every level and test all the ``min_count`` at once
(:class:`LevelCounter`). ``scripts/benchmark_fusion.py`` times it (figures in docs/performance.md).

Known, intended deviations from the reference (NumPy + cv2.remap):
* cv2.remap (OpenCV 4.x) rounds the sub-pixel position to 1/32 pixel before the bilinear weights;
  ``grid_sample(align_corners=True)`` does not, so sampled depths differ by up to 1/64 pixel times the
  depth gradient. Both sample bilinearly with zeros outside the image (cv2's BORDER_CONSTANT).
* Per-pixel float32 (the reference: float32 cameras, float64 pixel maths): the masks equal a float64
  evaluation except where a value lies within float32 rounding of a threshold (about 1e-4 of pixels).
* A reprojected z of exactly 0 is not replaced by 1e-5 before the division: inf/NaN fail every
  threshold, as the guarded huge coordinates do in the reference.
* Colours are decoded with OpenCV (the reference uses PIL); JPEG decoders may differ by a grey level.
* NaN depths are read as 0 (invalid). An infinite or negative depth, a NaN or infinite confidence, a
  camera file that is no camera or a truncated image is an MVSFormatError naming the file
  (:func:`~monomvsnet.data.io.check_depth_values`, :func:`~monomvsnet.data.cams.read_cam_file`).
"""

# Nothing is imported here: monomvsnet.fusion.cli sets OMP_WAIT_POLICY before torch loads.
