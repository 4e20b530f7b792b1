"""What a run computes with, as ``runtime`` names it: the PyTorch network of the run's weights or an ONNX
Runtime session of an export (:class:`.onnx_network.OnnxNetwork`, the same call and output keys)."""

from __future__ import annotations

from ..config.io import ConfigError
from ..models.checkpoint import build_model
from ..models.monomvsnet import MonoMVSNet
from .config import InferenceConfig
from .onnx_network import OnnxNetwork


def build_runner(cfg: InferenceConfig) -> MonoMVSNet | OnnxNetwork:
    """The network ``cfg.runtime`` names, in eval mode on the CPU.

    "torch": :func:`monomvsnet.models.checkpoint.build_model` with the run's weights and its ``model``
    fields over the checkpoint's stored config (or the released one); "onnxruntime": a session of
    ``cfg.onnx_model`` (CPU only).
    """
    if cfg.runtime == "onnxruntime":
        if cfg.compute.device == "cuda":
            raise ConfigError(
                "runtime=onnxruntime runs on the CPU (ONNX Runtime's CPU provider): set compute.device=cpu",
                "compute.device",
            )
        return OnnxNetwork(cfg.onnx_model, threads=cfg.compute.threads)
    model = build_model(weights=cfg.weights, overrides=cfg.model, seed=cfg.seed, need_checkpoint=True)
    return model.set_runtime(cfg.compute).eval()
