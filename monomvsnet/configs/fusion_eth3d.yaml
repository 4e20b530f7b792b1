# ETH3D fusion: the fixed-threshold consistency of the MVSNet family's ETH3D runs (PatchmatchNet's
# eval.sh for ETH3D: photo_thres 0.6, geo_mask_thres 2, with its eval.py bounds of 1 pixel and 0.01
# relative depth). One <scene>.ply per scene, in metres in the frame of the scene's calibration, which
# is the frame of dslr_scan_eval/scan_alignment.mlp (what eval.eth3d and the online benchmark read).
#   python fusion.py --config configs/fusion_eth3d.yaml --input outputs/eth3d
method: normal
ply_name: "{scan}.ply"
normal:
  conf: 0.6       # photometric mask: confidence > 0.6
  dist: 1.0       # reprojection distance < 1 pixel
  rel: 0.01       # relative depth difference < 0.01
  min_views: 2    # consistent sources needed
