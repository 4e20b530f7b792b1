"""The MonoMVSNet network: composition of the blocks, and the per-stage loop."""

from __future__ import annotations

import logging
from pathlib import Path

import torch
import torch.nn as nn

from ..config.model import IMAGENET_MEAN, IMAGENET_STD, SIZE_MULTIPLE, ModelConfig
from ..config.sections import ComputeSection
from ..geometry import check_shape, projection_matrix, relative_projection, scale_intrinsics
from ..sampling import initial_hypotheses, refined_hypotheses
from ..utils.malloc import release_free_memory
from ..utils.pixels import check_image_dtype, unit_images
from .cvpe import SourceEnhancer
from .edge import TEED, load_teed_weights, prepare_edge_input
from .execution import ExecutionPolicy, RuntimeSettings, decide
from .fpn import FPN4, vit_down
from .mono import DepthAnythingV2, load_depth_anything_weights, mono_prior
from .per_source import StreamedSources, enhance_per_source
from .regularizer import CostRegularizer
from .stage import next_inverse_range, run_stage

logger = logging.getLogger(__name__)


def check_depth_range(depth_range: torch.Tensor) -> None:
    """ValueError unless ``0 < d_min < d_max`` in every row of ``depth_range`` ``[B, 2]``."""
    if not bool((depth_range[:, 0] > 0).all() and (depth_range[:, 1] > depth_range[:, 0]).all()):
        raise ValueError(f"depth_range: need 0 < d_min < d_max per sample, got {depth_range.tolist()}")


class MonoMVSNet(nn.Module):
    """Monocular-prior-guided cascade MVS network (random weights; no file I/O here).

    Attribute names (``feature``, ``mono``, ``vit_down``, ``edge``, ``transformer``, ``reg``)
    match the authors' checkpoint, so their state dict loads without renaming. ``mono``
    (Depth Anything V2) and ``edge`` (TEED) are frozen and stay in eval mode.

    How the forward runs (never what it computes) is one execution policy per call
    (:mod:`monomvsnet.models.execution`), decided at its start from ``self.runtime`` (``RuntimeSettings``,
    set from a run config's ``compute`` section by :meth:`set_runtime`; not part of the checkpoint) and
    torch's grad mode and tracing state, and passed to the blocks.

    Memory: without autograd (``torch.inference_mode()`` / ``torch.no_grad()``) the forward takes the lean
    path by itself: the FPN decoder runs one image at a time (``compute.fpn_decode_chunk=0``,
    automatic), large intermediates are freed as soon as they are used, and sums go in place; the outputs
    equal the autograd path's bit for bit. At those sizes on the CPU each view's FPN runs alone and the
    sources are enhanced one at a time (:mod:`monomvsnet.models.per_source`), so each extra source view
    adds 1.0x to 1.1x its own features to the peak, and the heap's free pages go back to the system after
    each stage (docs/many-views.md); with ``compute.stream_sources``
    each source's features are made again at every stage instead of kept (the same outputs, more time),
    and a source keeps only its enhanced stage-1 map between stages. What the model cannot do is
    choose glibc's malloc policy, which is process-wide: under glibc's default (a moving mmap threshold)
    the heap fragments and the peak RSS of repeated 1152x832 forwards creeps (1.72 to 1.98 GB over four
    views). A process that runs many forwards should call
    ``monomvsnet.utils.malloc.fixed_mmap_threshold()`` once at start-up, as ``test.py`` and
    ``scripts/benchmark.py`` do, and on CPU ``monomvsnet.utils.malloc.huge_pages()`` before the model is
    built (large tensors on transparent huge pages: fewer page faults, a faster forward with the same
    outputs).

    Training: in train mode the FPN runs once per view and the CVPE camera encoder once per source
    view and direction, so that BatchNorm sees the authors' per-view batches
    (``ModelConfig.train_bn_per_view``). With autograd, the largest activations (the FPN
    decoder's finest levels, each source's cost volume, the CVPE attention layers) are recomputed in the
    backward instead of stored, above sizes set in ``self.runtime``: the same numbers, less memory.
    """

    def __init__(self, config: ModelConfig | None = None) -> None:
        super().__init__()
        cfg = self.config = config or ModelConfig()
        self.runtime = RuntimeSettings()
        self.feature = FPN4(cfg.fpn_base_channels)
        self.mono = DepthAnythingV2(cfg.mono_encoder) if cfg.needs_mono else None
        self.vit_down = vit_down(self.mono.embed_dim, cfg.stage_channels[0]) if cfg.use_mono_feature else None
        self.edge = TEED() if cfg.needs_edge else None
        self.transformer = (
            SourceEnhancer(
                cfg.stage_channels[0],
                cfg.cvpe_heads,
                cfg.cvpe_layers,
                cfg.cvpe_planes,
                cfg.use_cvpe,
                cfg.cvpe_camera,
                cfg.train_bn_per_view,
            )
            if cfg.use_attention
            else None
        )
        self.reg = nn.ModuleList(CostRegularizer(g, cfg.reg_base_channels) for g in cfg.group_channels)
        for frozen in self.frozen_modules():
            frozen.requires_grad_(False)
            frozen.eval()
        self.register_buffer("pixel_mean", torch.tensor(IMAGENET_MEAN).view(1, 1, 3, 1, 1), persistent=False)
        self.register_buffer("pixel_std", torch.tensor(IMAGENET_STD).view(1, 1, 3, 1, 1), persistent=False)

    # ------------------------------------------------------------------ forward
    def forward(
        self,
        images: torch.Tensor,
        intrinsics: torch.Tensor,
        extrinsics: torch.Tensor,
        depth_range: torch.Tensor,
        edge_images: torch.Tensor | None = None,
        policy: ExecutionPolicy | None = None,
    ) -> dict:
        """Predict the reference depth.

        Args:
            images: ``[B, V, 3, H, W]`` RGB, floats in [0, 1] or uint8 pixels (converted where a view is
                read, as :mod:`monomvsnet.utils.pixels` says: the same outputs); view 0 is the reference.
                H, W multiples of 64.
            intrinsics: ``[B, V, 3, 3]`` of the full-resolution images.
            extrinsics: ``[B, V, 4, 4]`` camera-from-world.
            depth_range: ``[B, 2]`` (d_min, d_max) of the reference.
            edge_images: optional ``[B, 3, H, W]`` un-augmented reference image (as ``images``) for the edge
                network (training feeds the colour-jittered image elsewhere); default ``images[:, 0]``.
            policy: how to run it; default: :func:`~monomvsnet.models.execution.decide` from
                ``self.runtime`` and torch's state (a given one must have ``lean`` only without autograd).

        Returns:
            dict with ``depth`` ``[B, H, W]`` (final WTA depth), ``confidence`` ``[B, H, W]`` (its
            probability), ``depth_expectation`` ``[B, H, W]``, ``mono_depth`` ``[B, H, W]`` (min-max
            normalised relative inverse depth, 1 = nearest; None when no monocular model is built),
            ``edge`` ``[B, H, W]`` edge probability (or None), and ``stages``: a list of 4 dicts with
            ``depth``, ``depth_expectation``, ``confidence`` ``[B, h, w]``, ``hypotheses`` and
            ``prob_volume`` ``[B, D, h, w]``, coarse to fine.
        """
        cfg = self.config
        self._check_shapes(images, intrinsics, extrinsics, depth_range)
        if edge_images is not None:
            check_image_dtype(edge_images, "edge_images")
        if policy is None:
            policy = self.execution_policy(images)  # the one place this call's execution is decided
        if not policy.export:  # a value check cannot be traced; the ONNX runner checks the range on the host
            check_depth_range(depth_range)
        if not policy.per_source:
            # One conversion of all views; the per-source path converts a view where it reads it, so that
            # the caller's uint8 images are the only copy of the views that is kept.
            images = unit_images(images)
        B, V, _, H, W = images.shape
        mono_depth = tokens = None
        if self.mono is not None:
            all_views = cfg.use_mono_feature and cfg.mono_feature_views == "all"
            mono_in = self._normalise(unit_images(images.flatten(0, 1) if all_views else images[:, 0]))
            mono_depth, tokens = mono_prior(self.mono, mono_in)
            del mono_in
            mono_depth = mono_depth.view(B, -1, 1, H, W)[:, 0]  # B,1,H,W of the reference

        # Before the features exist: TEED's full-resolution temporaries (0.45 GiB at 1152x832) then add to
        # a process that holds the inputs only, not to every view's features (docs/many-views.md).
        edge_prob = self._edge(images, edge_images)
        stage_K = [scale_intrinsics(intrinsics, 0.5 ** (3 - s)) for s in range(cfg.num_stages)]
        if policy.stream:
            # The per-source path, streamed: only the reference's features are kept whole; each source's
            # are made again at each stage (models/per_source.py, StreamedSources; the same values).
            mono_feat = self.vit_down(tokens) if self.vit_down is not None else None
            del tokens

            def source_features(n: int, levels: int) -> list[torch.Tensor]:
                return self._view_features(images, n + 1, mono_feat, policy, levels)

            ref_feats = self._view_features(images, 0, mono_feat, policy)
            streamed = StreamedSources(
                source_features, V - 1, self.transformer, ref_feats[0], stage_K[0], extrinsics, depth_range
            )
            src_feats = [streamed.stage(s) for s in range(cfg.num_stages)]  # generators, run per stage
        elif policy.per_source:
            # Without autograd at the sizes where the FPN decodes one image at a time: each view's features
            # are separate tensors, and each source's FPN maps are released as soon as its enhanced maps
            # exist (see many_views in the docs); the same values as the batched path below.
            views = self._features_per_view(images, tokens, policy)
            del tokens
            ref_feats = views[0]
            sources = views[1:]
            del views
            if self.transformer is not None:
                src_feats = enhance_per_source(
                    self.transformer, ref_feats[0], sources, stage_K[0], extrinsics, depth_range
                )
            else:
                src_feats = [[v[s] for v in sources] for s in range(cfg.num_stages)]
            del sources
        else:
            feats = self._features(images, tokens, policy)  # per stage B,V,C,h,w
            del tokens
            ref_feats = [f[:, 0] for f in feats]
            src_feats = [f[:, 1:] for f in feats]
            if self.transformer is not None:
                src_feats = self.transformer(
                    ref_feats[0], src_feats, stage_K[0], extrinsics, depth_range, policy
                )
                if policy.lean:
                    # Without autograd nothing else holds the FPN maps of the sources: a copy of the reference
                    # slices lets them go (4/5 of the feature memory with 5 views; same values).
                    ref_feats = [f.clone() for f in ref_feats]
            del feats

        mono_guide = mono_depth if cfg.mono_sampling else None
        stages: list[dict] = []
        inv_near = inv_far = None  # per-pixel inverse bounds handed from one stage to the next
        for s in range(cfg.num_stages):
            h, w = ref_feats[s].shape[-2:]
            if s == 0:
                hyp = initial_hypotheses(
                    depth_range,
                    cfg.ndepths[0],
                    (h, w),
                    mono_guide,
                    edge_prob,
                    cfg.edge_threshold,
                    cfg.mono_range_from_first_sample,
                )
            else:
                prev = stages[-1]
                hyp = refined_hypotheses(
                    prev["depth"].detach(),
                    inv_near,
                    inv_far,
                    cfg.ndepths[s],
                    mono_guide,
                    prev["confidence"],
                    edge_prob,
                    cfg.edge_threshold,
                    cfg.mono_align_top_p,
                )
            P = projection_matrix(stage_K[s], extrinsics)
            src_P_ref = relative_projection(P[:, 1:], P[:, :1])
            out = run_stage(
                self.reg[s],
                ref_feats[s],
                src_feats[s],
                src_P_ref,
                hyp,
                cfg.group_channels[s],
                cfg.attn_temp,
                policy,
            )
            inv_near, inv_far = next_inverse_range(out["depth"], hyp, cfg.depth_interval_ratio[s])
            stages.append(out)
            ref_feats[s] = src_feats[s] = None  # done with this stage's features
            if policy.per_source:
                # The stage's per-source maps lie below the mmap threshold, on the heap, and the next
                # stages' large temporaries cannot reuse them: their pages go back to the system, so that
                # the heap's free memory does not rise with the number of views (docs/many-views.md).
                release_free_memory()

        last = stages[-1]
        return {
            "depth": last["depth"],
            "confidence": last["confidence"],
            "depth_expectation": last["depth_expectation"],
            "mono_depth": None if mono_depth is None else mono_depth[:, 0],
            "edge": None if edge_prob is None else edge_prob[:, 0],
            "stages": stages,
        }

    def _edge(self, images: torch.Tensor, edge_images: torch.Tensor | None) -> torch.Tensor | None:
        """TEED edge probability ``[B, 1, H, W]`` of the reference (None without an edge network)."""
        if self.edge is None:
            return None
        with torch.no_grad():
            raw = unit_images(images[:, 0] if edge_images is None else edge_images)
            return torch.sigmoid(self.edge(prepare_edge_input(raw, self.config.edge_input)))

    def set_runtime(self, compute: ComputeSection) -> MonoMVSNet:
        """Take how to run (``fast_kernels``, ``fpn_decode_chunk``, ``stream_sources``) from a run config's
        ``compute`` section; the size thresholds keep their defaults. Returns the model."""
        self.runtime = RuntimeSettings.from_compute(compute)
        return self

    def execution_policy(self, images: torch.Tensor) -> ExecutionPolicy:
        """The policy that :meth:`forward` takes for ``images`` in the current grad mode and tracing state."""
        return decide(self.runtime, images, self.training)

    def _features_per_view(
        self, images: torch.Tensor, tokens: torch.Tensor | None, policy: ExecutionPolicy
    ) -> list[list[torch.Tensor]]:
        """The features of :meth:`_features`, one FPN call per view (reference first), each decoded in
        chunks of ``policy.fpn_chunk`` images.

        Training uses it for the authors' per-view BatchNorm statistics; eval without autograd for its
        memory: only one view's encoder maps exist at once. The FPN's convolutions give each image the same
        values in a batch of B as in a batch of B x V (oneDNN splits them per image), so the features
        equal the batched ones bit for bit; a test compares the two.

        Returns:
            Per view (reference first), per stage coarse to fine, ``[B, C_s, h_s, w_s]``.
        """
        mono_feat = self.vit_down(tokens) if self.vit_down is not None else None
        return [self._view_features(images, v, mono_feat, policy) for v in range(images.shape[1])]

    def _view_features(
        self,
        images: torch.Tensor,
        v: int,
        mono_feat: torch.Tensor | None,
        policy: ExecutionPolicy,
        levels: int = 4,
    ) -> list[torch.Tensor]:
        """View ``v``'s FPN features of the first ``levels`` stages, ``[B, C_s, h_s, w_s]`` coarse to fine,
        with the monocular feature ``mono_feat`` (``vit_down`` of the tokens, or None) added to its
        coarsest encoder map where the config says so."""
        cfg = self.config
        B, V = images.shape[:2]
        enc = self.feature.encode(self._normalise(unit_images(images[:, v])), policy)
        if mono_feat is not None and cfg.mono_feature_views == "all":
            enc[3] = enc[3] + mono_feat.view(B, V, *mono_feat.shape[1:])[:, v]
        elif mono_feat is not None and v == 0:
            enc[3] = enc[3] + mono_feat
        return self.feature.decode(enc, policy, levels)

    def _features(
        self, images: torch.Tensor, tokens: torch.Tensor | None, policy: ExecutionPolicy
    ) -> list[torch.Tensor]:
        """FPN features of all views, with the monocular feature added to the coarsest encoder map.

        Args:
            images: ``[B, V, 3, H, W]`` in [0, 1] (normalised here, per call).
            tokens: Depth Anything tokens ``[B or B*V, C, H/8, W/8]`` (None without the RMF feature).

        Returns:
            Per stage, coarse to fine, ``[B, V, C_s, h_s, w_s]``.
        """
        cfg = self.config
        B, V = images.shape[:2]
        if self.feature.training and cfg.train_bn_per_view:
            # The authors' loop: one FPN call per view (reference first, then the sources in order) on
            # a batch of B images, so that each BatchNorm normalises with one view's batch statistics
            # and updates its running statistics once per view.
            views = self._features_per_view(images, tokens, policy)
            return [torch.stack(level, dim=1) for level in zip(*views)]

        enc = self.feature.encode(self._normalise(images.flatten(0, 1)), policy)
        if self.vit_down is not None:
            mono_feat = self.vit_down(tokens)
            coarse = enc[3].view(B, V, *enc[3].shape[1:])
            if cfg.mono_feature_views == "all":
                coarse = coarse + mono_feat.view_as(coarse)
            else:
                coarse = torch.cat([coarse[:, :1] + mono_feat.unsqueeze(1), coarse[:, 1:]], dim=1)
            enc[3] = coarse.flatten(0, 1)
            del mono_feat, coarse
        decoded = self.feature.decode(enc, policy)
        del enc  # the encoder maps are as large as the decoded ones (inference frees them here)
        return [f.view(B, V, *f.shape[1:]) for f in decoded]

    def _normalise(self, images: torch.Tensor) -> torch.Tensor:
        """``[..., 3, H, W]`` in [0, 1] -> what the network sees (ImageNet statistics or as is)."""
        if self.config.input_norm != "imagenet":
            return images
        return (images - self.pixel_mean.view(3, 1, 1)) / self.pixel_std.view(3, 1, 1)

    def _check_shapes(self, images, intrinsics, extrinsics, depth_range) -> None:
        check_shape(images, ["B", "V", 3, "H", "W"], "images")
        check_image_dtype(images)
        B, V, _, H, W = images.shape
        if V < 2:
            raise ValueError(f"images: need a reference and at least one source view, got V={V}")
        m = SIZE_MULTIPLE
        if H % m or W % m:
            raise ValueError(
                f"images: H and W must be multiples of {SIZE_MULTIPLE}, got {H}x{W} "
                f"(resize or crop, e.g. to {H // m * m}x{W // m * m})"
            )
        check_shape(intrinsics, [B, V, 3, 3], "intrinsics")
        check_shape(extrinsics, [B, V, 4, 4], "extrinsics")
        check_shape(depth_range, [B, 2], "depth_range")

    # ------------------------------------------------------------------ freezing
    def frozen_modules(self) -> list[nn.Module]:
        """The pre-trained, frozen parts (Depth Anything V2, TEED)."""
        return [m for m in (self.mono, self.edge) if m is not None]

    def train(self, mode: bool = True) -> MonoMVSNet:
        super().train(mode)
        for frozen in self.frozen_modules():
            frozen.eval()
        return self

    def trainable_parameters(self) -> list[nn.Parameter]:
        """The parameters an optimiser should hold (everything but the frozen backbones)."""
        return [p for p in self.parameters() if p.requires_grad]

    # ------------------------------------------------------------------ weights
    def load_mono_weights(self, path: str | Path) -> None:
        """Load the official ``depth_anything_v2_vit{s,b,l}.pth`` into ``self.mono``."""
        if self.mono is None:
            raise ValueError("this configuration builds no monocular model; nothing to load")
        load_depth_anything_weights(self.mono, path)

    def load_edge_weights(self, path: str | Path) -> None:
        """Load the official ``TEED_model.pth`` into ``self.edge``."""
        if self.edge is None:
            raise ValueError("this configuration builds no edge network (mono_sampling/edge_guide off)")
        load_teed_weights(self.edge, path)
