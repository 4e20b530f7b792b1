site_name: MonoMVSNet
site_description: "MonoMVSNet (ICCV 2025): monocular-prior-guided multi-view stereo, as usable software"
docs_dir: docs
site_dir: site
theme:
  name: material
  features:
    - navigation.sections
    - content.code.copy
markdown_extensions:
  - tables
  - toc:
      permalink: true
  - admonition
  - pymdownx.superfences
# Strict mode (mkdocs build --strict) turns every warning into an error; these make a link to a missing
# page or a missing heading a warning, so a broken link fails the build.
validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn
# The per-dataset pages are datasets/<name>/README.md of the checkout, added to the site by the hook.
hooks:
  - scripts/mkdocs_hooks.py
nav:
  - Home: index.md
  - Configuration: configuration.md
  - Data and formats:
      - data.md
      - DTU: datasets/dtu.md
      - BlendedMVS: datasets/blendedmvs.md
      - Tanks and Temples: datasets/tnt.md
      - ETH3D: datasets/eth3d.md
  - Training: training.md
  - Inference and fusion: inference-and-fusion.md
  - Evaluation: evaluation.md
  - Looking at the results: results.md
  - Your own photos: own-photos.md
  - ONNX export: export.md
  - Failure behaviour: failure-behaviour.md
  - Architecture: architecture.md
  - Performance: performance.md
  - Many views: many-views.md
  - GPU check: gpu.md
