# DTU dynamic fusion as the authors' test_dtu_dypcd.py (JianfeiJ/MonoMVSNet), D2HC-RMVSNet style. The
# values below are the FusionConfig defaults, written out so that the protocol can be read here.
#   python fusion.py --config configs/fusion_dtu.yaml --input /path/to/outputs
#   (pair.txt from the DTU test set instead of the copy in the outputs: pair_dir=/path/to/dtu_test)
method: dynamic
ply_name: "mvsnet{scan_number:03d}_l3.ply"  # what the DTU MATLAB / Python evaluators look for
dynamic:
  conf: 0.55            # photometric mask: stage-4 confidence > 0.55
  conf_override: 0.75   # confidence > 0.75: keep the reference's own depth instead of the average
  threshold_law: log    # level i: dist < i * dist_base, rel < log10(max(i, 1.05)) * rel_base
  dist_base: 0.5
  rel_base: 0.001
  level_start: 1        # levels i = 1 .. 10; consistent if >= i sources pass level i for some i
  fusion_view: 11
