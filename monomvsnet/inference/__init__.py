"""Depth inference over a test set: the library behind ``test.py`` and ``monomvsnet-test``.

    python test.py --config configs/dtu_test.yaml dataset.root=/path/to/dtu_test \\
        weights.checkpoint=/path/to/dtu_best.ckpt output_dir=outputs/dtu
    monomvsnet-test --config dtu_test dataset.root=/path/to/dtu_test ...   # installed package

Output layout under ``output_dir`` (what depth-map fusion reads; fusion needs nothing else): one folder
per scan in the layout of :mod:`monomvsnet.data.outputs` (depth, confidence, cams and images per reference
view, the scan's pair file), and::

    config.yaml                        the resolved run config, with the model config actually built
    timing.json                        seconds per view, peak memory, device

Confidence: "final" = the stage-4 probability (DTU); "product" = the product c1*c2*c3*c4 of the four
stage confidences, each bilinearly upsampled (align_corners=False) to full size (the authors' Tanks and
Temples scripts); scenes in ``confidence_final_scenes`` use "final" (their Lighthouse exception).

A run is all or nothing: it is written into the sibling folder ``.{output_dir name}.incomplete`` and
moved to ``output_dir`` only when every view is done (config.yaml and timing.json are written last), so
``output_dir`` always holds one complete run, never a mix. An ``output_dir`` that exists and is not empty
(an earlier run) is refused unless ``overwrite=true``; then it is replaced as a whole after the new run
has succeeded, and a run that fails or is killed leaves it untouched. A staging folder left by a killed
run is deleted when the next run into the same ``output_dir`` starts. Two runs into one ``output_dir`` at
the same time are not supported.

Under ``torchrun`` rank r of W takes samples r, r + W, ... of the dataset (one GPU per process on
CUDA, gloo on CPU) and writes its own files into the same staging folder (its name follows from
``output_dir``, so every rank knows it); rank 0 prepares it before and moves it into place after a
barrier, so the output equals a single-process run. Floating-point
results depend, at the last bit, on the CPU thread count and on the batch composition (the kernels
split their reductions differently); give ``compute.threads`` to compare runs bit for bit.

The modules: :mod:`.config` (the run config, :class:`InferenceConfig`, and the test set it names),
:mod:`.runner` (a run, start to end) with its parts :mod:`.staging` (the checks of ``output_dir``, the
staging folder and the swap), :mod:`.runtime` (the PyTorch network or the ONNX Runtime session of
:mod:`.onnx_network`), :mod:`.loop` (the views, batched and written) and :mod:`.timing` (timing.json);
:mod:`.cli` (``test.py`` / ``monomvsnet-test``) and :mod:`.layout` (the per-scan files, also read by
fusion and evaluation, which sit below inference: importing it loads none of the others).

The checkpoint's path goes one way: the command line -> :class:`InferenceConfig` (``weights.checkpoint``
and the ``model`` fields set over the checkpoint's config) -> :func:`run_inference` -> :func:`build_runner`
-> :func:`monomvsnet.models.checkpoint.build_model`, which reads the checkpoint.
"""

__all__ = ["InferenceConfig", "build_runner", "cli_main", "load_inference_config", "run_inference"]


def __getattr__(name: str):
    # Imported on first use, so that ``import monomvsnet.data.outputs`` (fusion, evaluation) does not
    # load the runner, torch or the loaders with this package.
    if name in ("InferenceConfig", "load_inference_config"):
        from . import config

        return getattr(config, name)
    if name == "build_runner":
        from .runtime import build_runner

        return build_runner
    if name == "run_inference":
        from .runner import run_inference

        return run_inference
    if name == "cli_main":
        from .cli import cli_main

        return cli_main
    raise AttributeError(f"module 'monomvsnet.inference' has no attribute {name!r}")
