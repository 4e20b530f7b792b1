"""Tanks and Temples: leaderboard submission packager and offline evaluator for the training scenes.

    python -m monomvsnet.eval.tanks package --input FUSED_DIR --split intermediate --out submission/ \\
        [--logs /path/to/tankandtemples/intermediate]
    python -m monomvsnet.eval.tanks evaluate --ply Barn.ply --gt-dir /path/to/trainingdata/Barn \\
        --scene Barn [--log Barn.log] [--out-dir eval/Barn]

**Submission.** The leaderboard takes, per scene of a group, ``<Scene>.ply`` (the fused cloud, in the frame
of its cameras) and ``<Scene>.log`` (the camera trajectory). Pipelines on MVSNet's preprocessed cameras,
like this one, submit the ``<Scene>.log`` that ships with that data (same cameras). ``package`` finds
both files for every scene of the split (scene names from ``datasets/tnt/{split}.txt``; a file is taken
from ``DIR/<Scene>.ext`` or ``DIR/<Scene>/<Scene>.ext``), checks that the PLY has vertices and the log
parses, copies them into ``--out`` and writes ``md5_check.txt`` as the official ``upload_t2_results.py``
does; run that script (with your credentials) inside ``--out``.

**Evaluation** (port of the official ``python_toolbox/evaluation`` to ``open3d.pipelines.registration``).
``--gt-dir`` holds the toolbox's files for the scene: ``<Scene>.ply`` (GT points), ``<Scene>.json`` (crop
volume), ``<Scene>_trans.txt`` (reference COLMAP frame -> GT frame) and, with ``--log``,
``<Scene>_COLMAP_SfM.log`` (and ``<Scene>_mapping_reference.txt`` for logs of more than 1600 frames).

1. Initial alignment: with ``--log`` (the reconstruction's trajectory), a similarity fitted by RANSAC to
   the camera centres of the log and of the reference COLMAP log mapped by ``_trans.txt`` (index-to-index
   correspondences, 0.2 max distance, 6 points, point-to-point with scaling); without it the
   reconstruction is taken to be in the reference COLMAP frame and ``_trans.txt`` is the alignment.
2. Refinement, three rounds of point-to-point ICP with scaling on the cropped clouds: voxel tau with max
   distance 80 tau, voxel tau/2 with 20 tau, then (at most 4 M points, uniform subsampling) 2 tau.
3. Metric: reconstruction transformed, both clouds cropped and voxel-downsampled to tau/2; precision =
   fraction of reconstruction points within tau of the GT, recall = fraction of GT points within tau of
   the reconstruction, F = 2PR / (P + R).

The toolbox calls ``ICPConvergenceCriteria(1e-6, max_itr)`` positionally, which in the open3d API (0.9,
as today) sets ``relative_rmse = max_itr = 20`` and leaves ``max_iteration`` at 30: a round stops as soon
as the inlier fraction changes by less than 1e-6, i.e. after an iteration or two in the first two rounds,
where every point is an inlier. We pass those effective values by keyword (``--icp toolbox``, the
default, so numbers match the toolbox's); ``--icp converged`` runs the 20 iterations per round it meant.
"""
