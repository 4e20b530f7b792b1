# DTU "normal" fusion as the authors' test_dtu_pcd.py (JianfeiJ/MonoMVSNet), used for the ablation of
# MonoMVSNet (ICCV 2025), Table 3: one fixed test per source, at least 2 consistent sources, no
# confidence override.
#   python fusion.py --config configs/fusion_dtu_normal.yaml --input /path/to/outputs
method: normal
ply_name: "mvsnet{scan_number:03d}_l3.ply"
normal:
  conf: 0.6        # confidence > 0.6
  dist: 0.25       # reprojection distance < 0.25 px
  rel: 0.001       # relative depth difference < 0.001
  min_views: 2     # consistent sources >= 2
