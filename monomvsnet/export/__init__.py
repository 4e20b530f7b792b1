"""Export MonoMVSNet to ONNX: ``monomvsnet-export`` / ``python -m monomvsnet.export``.

    monomvsnet-export --checkpoint /path/to/model.ckpt --views 5 --height 512 --width 640 --out model.onnx
    monomvsnet-export --checkpoint /path/to/dtu_best.ckpt \\
        --mono-weights /path/to/depth_anything_v2_vits.pth --edge-weights /path/to/TEED_model.pth \\
        model.cvpe_camera=legacy --views 10 --out model10.onnx

writes ``model.onnx`` and ``model.json`` (the sidecar: :func:`.exporter.sidecar`). The graph (batch 1):

    inputs   images       [1, V, 3, H, W] float32  RGB in [0, 1], view 0 = reference (normalised inside)
             intrinsics   [1, V, 3, 3]   float32  K of the H x W images
             extrinsics   [1, V, 4, 4]   float32  world-to-camera (OpenCV: x right, y down, z forward)
             depth_range  [1, 2]         float32  (d_min, d_max) of the reference, 0 < d_min < d_max
    outputs  depth        [1, H, W]      final (stage-4) winner-take-all depth, unit of the translations
             confidence   [1, H, W]      its probability (inference's confidence "final")
             confidence_product [1, H, W]  product of the four stage confidences ("product")
             mono_depth   [1, H, W]      min-max normalised relative inverse depth (1 = nearest)

V, H and W are fixed per export (see :func:`.exporter.export_onnx` for why); the sidecar names them.
``test.py ... runtime=onnxruntime onnx_model=model.onnx`` runs the exported model
(:mod:`monomvsnet.inference.onnx_network`, an inference backend). Needs the ``onnx`` extra:
``pip install "monomvsnet[onnx]"``.

The modules: :mod:`.exporter` (the graph and the sidecar), :mod:`.onnx_ops` (the translations of the
operators ``torch.onnx`` lacks), :mod:`.cli` (``monomvsnet-export``) and :mod:`.check` (``python -m
monomvsnet.export.check``: the export's agreement with the PyTorch network). Importing :mod:`.exporter`
(the ONNX Runtime backend of inference reads its sidecar format) loads neither the command lines nor the
agreement check.
"""

__all__ = ["cli_main", "export_onnx"]


def __getattr__(name: str):
    # Imported on first use: inference's ONNX Runtime backend imports .exporter and nothing above it.
    if name == "export_onnx":
        from .exporter import export_onnx

        return export_onnx
    if name == "cli_main":
        from .cli import cli_main

        return cli_main
    raise AttributeError(f"module 'monomvsnet.export' has no attribute {name!r}")
