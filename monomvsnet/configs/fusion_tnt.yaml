# Tanks and Temples dynamic fusion as the authors' test_dypcd_tnt_{inter,adv}.py (JianfeiJ/MonoMVSNet).
# Linear threshold law: level i = s .. fusion_view - 1 passes if dist < i * dist_base and
# rel < i * rel_base; consistent if >= i sources pass level i for some i; no confidence override.
# The authors note that their final tuned values were lost; this is the table their scripts ship.
# The confidence map is whatever test.py wrote (TnT: the product of the four stage confidences;
# Lighthouse in the intermediate set: the last stage only).
#   python fusion.py --config configs/fusion_tnt.yaml --input /path/to/outputs
# test.py copies each scene's pair file (the loader's pair_name, e.g. new_pair.txt) to
# outputs/<Scene>/pair.txt, which is read by default; to read it from the data set instead, add
#   pair_dir=/path/to/tankandtemples/intermediate pair_name=new_pair.txt
method: dynamic
ply_name: "{scan}.ply"          # the leaderboard's <Scene>.ply
dynamic:                        # scenes not in the table below (your own data): a middle setting
  conf: 0.3
  conf_override: null
  threshold_law: linear
  dist_base: 0.25
  rel_base: 0.0006666666666666666   # 1/1500
  level_start: 2
  fusion_view: 11
scenes:                         # rel_base = 1/1000, 1/1300, 1/1500, 1/1600 as exact float64 values
  # intermediate
  Family:     {level_start: 2, conf: 0.35, dist_base: 0.125, rel_base: 0.0006666666666666666, fusion_view: 11}
  Francis:    {level_start: 4, conf: 0.5,  dist_base: 0.25,  rel_base: 0.0006666666666666666, fusion_view: 11}
  Horse:      {level_start: 2, conf: 0.2,  dist_base: 0.5,   rel_base: 0.001,                 fusion_view: 11}
  Lighthouse: {level_start: 3, conf: 0.8,  dist_base: 0.25,  rel_base: 0.001,                 fusion_view: 11}
  M60:        {level_start: 2, conf: 0.4,  dist_base: 0.25,  rel_base: 0.000625,              fusion_view: 11}
  Panther:    {level_start: 2, conf: 0.3,  dist_base: 0.25,  rel_base: 0.0006666666666666666, fusion_view: 11}
  Playground: {level_start: 3, conf: 0.3,  dist_base: 0.25,  rel_base: 0.000625,              fusion_view: 11}
  Train:      {level_start: 3, conf: 0.5,  dist_base: 0.25,  rel_base: 0.000625,              fusion_view: 11}
  # advanced
  Auditorium: {level_start: 1, conf: 0.1,  dist_base: 0.5,   rel_base: 0.001,                 fusion_view: 16}
  Ballroom:   {level_start: 2, conf: 0.15, dist_base: 0.25,  rel_base: 0.0007692307692307692, fusion_view: 16}
  Courtroom:  {level_start: 1, conf: 0.15, dist_base: 0.5,   rel_base: 0.001,                 fusion_view: 16}
  Museum:     {level_start: 1, conf: 0.25, dist_base: 0.25,  rel_base: 0.0006666666666666666, fusion_view: 11}
  Palace:     {level_start: 1, conf: 0.2,  dist_base: 0.25,  rel_base: 0.0006666666666666666, fusion_view: 11}
  Temple:     {level_start: 1, conf: 0.05, dist_base: 0.25,  rel_base: 0.0006666666666666666, fusion_view: 11}
