"""The source enhancer (CVPE, attention, pathway) one source view at a time: inference without autograd.

:func:`enhance_per_source` gives the values of :meth:`SourceEnhancer.forward` in eval mode bit for bit,
holding per source only its features (docs/many-views.md). The forward takes it where the execution
policy says ``per_source`` (:func:`monomvsnet.models.execution.decide`: CPU, eval, no autograd, no
export, the FPN decoded one image at a time), so its warps are the eager ones.

Two steps have numbers that depend on the batch size and stay batched over all sources: the small matrix
products of the CVPE camera MLP, and the normaliser einsum of the linear attention (``nlhd,nhd->nlh``).
Everything else (the CVPE warps and convolutions, the attention's projections, key-value products,
LayerNorms and feed-forward layers, the pathway's convolutions) gives an item the same values in a batch
of one, so it runs one source at a time.

:class:`StreamedSources` keeps per source only its enhanced stage-1 map and makes its features of each
stage again when the stage needs them (the execution policy's ``stream``).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from ..geometry import plane_sweep_warp, projection_matrix, relative_projection
from ..sampling import inverse_hypotheses
from .cvpe import (
    AttentionLayer,
    CameraEncoder,
    CVPETransformer,
    SourceEnhancer,
    _tokens,
    image_to_world,
    sinusoidal_position_encoding,
)


def enhance_per_source(
    enhancer: SourceEnhancer,
    ref: torch.Tensor,
    src: list[list[torch.Tensor]],
    K1: torch.Tensor,
    extrinsics: torch.Tensor,
    depth_range: torch.Tensor,
) -> list[list[torch.Tensor]]:
    """``enhancer.forward`` in eval mode without autograd, one source at a time; the same values.

    Each source's FPN maps are released (set to None in ``src``) once they are used: the stage-1 map when
    the attention inputs are made, a finer stage's map once the source's enhanced map of that stage exists.

    Args:
        enhancer: the model's ``transformer``.
        ref: ``[B, 64, h, w]`` reference stage-1 feature.
        src: per source, per stage ``[B, C_s, H_s, W_s]``; emptied as described.
        K1: ``[B, V, 3, 3]`` stage-1 intrinsics.
        extrinsics: ``[B, V, 4, 4]``.
        depth_range: ``[B, 2]``.

    Returns:
        Per stage, the enhanced features as a list over sources of ``[B, C_s, H_s, W_s]``.
    """
    src1 = [torch.stack([views[0] for views in src], dim=1)]  # B,S,C,h,w
    for views in src:
        views[0] = None
    coarse = enhance_stage1(enhancer, ref, src1, K1, extrinsics, depth_range)
    out = [[coarse[:, n] for n in range(len(src))]] + [[] for _ in src[0][1:]]
    del coarse
    for n, views in enumerate(src):
        prev = out[0][n]
        for k in range(1, len(views)):
            prev = pathway_step(enhancer, k, prev, views[k])
            views[k] = None  # this source's FPN map of stage k is no longer needed
            out[k].append(prev)
    return out


def enhance_stage1(
    enhancer: SourceEnhancer,
    ref: torch.Tensor,
    src1: list[torch.Tensor],
    K1: torch.Tensor,
    extrinsics: torch.Tensor,
    depth_range: torch.Tensor,
) -> torch.Tensor:
    """The enhanced stage-1 maps of all sources (CVPE and attention) of :meth:`SourceEnhancer.forward`.

    Args:
        src1: one ``[B, S, 64, h, w]`` tensor of the sources' stage-1 FPN maps, owned by this call (it is
            added to in place) and taken out of the list, so that it is freed once its tokens are used.
        The others: as :func:`enhance_per_source`.

    Returns:
        ``[B, S, 64, h, w]``.
    """
    src1 = src1.pop()
    B, S, C, h, w = src1.shape
    pe = sinusoidal_position_encoding(C, h, w, ref.device).to(ref.dtype)
    ref_in = ref.unsqueeze(1).expand(B, S, C, h, w) + pe  # B,S,C,h,w
    encoder = enhancer.FMT_with_CVPE.cam_encode
    if encoder is None:
        src1.add_(pe)
    else:
        cvpe = _cvpe_per_source(
            encoder, enhancer.planes, enhancer.camera_mode, ref, src1, K1, extrinsics, depth_range
        )
        for n, cvpe_ref, cvpe_src in cvpe:
            # Source n's own warp is made: its encodings go onto its feature now (in place, as forward's
            # src1 + pe + cvpe_ref).
            src1[:, n].add_(pe).add_(cvpe_ref)
            ref_in[:, n].add_(cvpe_src)
            del cvpe_ref, cvpe_src
    tokens = [_tokens(src1.view(B * S, C, h, w)), _tokens(ref_in.view(B * S, C, h, w))]
    del src1, ref_in
    tokens = transformer_per_item(enhancer.FMT_with_CVPE, tokens)
    return tokens.transpose(1, 2).reshape(B, S, C, h, w)


def pathway_step(enhancer: SourceEnhancer, k: int, prev: torch.Tensor, fine: torch.Tensor) -> torch.Tensor:
    """One source's enhanced map of stage ``k + 1`` (0-based ``k`` >= 1) from its enhanced map ``prev`` of
    the stage before and its FPN map ``fine`` of this stage (reduce, upsample, add, smooth)."""
    reduced = getattr(enhancer, f"dim_reduction_{k}")(prev)
    up = F.interpolate(reduced, size=fine.shape[-2:], mode="bilinear", align_corners=False)
    del reduced
    return getattr(enhancer, f"smooth_{k}")(up.add_(fine))


class StreamedSources:
    """The source features of each stage, made again at that stage one source at a time.

    Kept per source between the stages: its enhanced stage-1 map (``[B, 64, h, w]``, 1/15 of its features
    at the four stages) and nothing else. At stage ``s`` each source's FPN is run again on its image (the
    encoder and the decoder down to stage ``s``), its enhanced maps follow by the pathway from the kept
    stage-1 map, and the stage-``s`` map is handed to the cost volume, which adds it and lets it go before
    the next source's is made. The FPN gives a view the same values at every run, and the pathway is the
    per-source one of :func:`enhance_per_source`: the same values as that path, bit for bit.

    Args:
        features: ``features(n, levels)``: source ``n``'s (0-based) FPN maps of the first ``levels`` stages,
            as the model's per-view FPN makes them.
        sources: the number of source views S.
        enhancer: the model's ``transformer`` (None: the FPN maps are the source features).
        ref1: ``[B, 64, h, w]`` reference stage-1 feature; K1, extrinsics, depth_range: as
            :func:`enhance_per_source`.
    """

    def __init__(self, features, sources: int, enhancer, ref1, K1, extrinsics, depth_range) -> None:
        self.features = features
        self.sources = sources
        self.enhancer = enhancer
        self.coarse = None  # B,S,64,h,w: the enhanced stage-1 maps
        if enhancer is not None:
            src1 = None
            for n in range(sources):
                (first,) = features(n, 1)
                if src1 is None:
                    src1 = first.new_empty((first.shape[0], sources, *first.shape[1:]))
                src1[:, n] = first  # the values of torch.stack over the sources
                del first
            src1 = [src1]  # enhance_stage1 takes it out of the list and frees it once its tokens are used
            self.coarse = enhance_stage1(enhancer, ref1, src1, K1, extrinsics, depth_range)

    def stage(self, s: int):
        """Yields the S source features ``[B, C_s, H_s, W_s]`` of stage ``s`` (0-based), each made when
        asked for; drop one before asking for the next."""
        for n in range(self.sources):
            if self.enhancer is None:
                yield self.features(n, s + 1)[s]
                continue
            prev = self.coarse[:, n]
            if s > 0:
                maps = self.features(n, s + 1)
                for k in range(1, s + 1):
                    prev = pathway_step(self.enhancer, k, prev, maps[k])
                    maps[k] = None
                del maps
            yield prev
            del prev


def _cvpe_per_source(
    encoder: CameraEncoder,
    planes: int,
    camera_mode: str,
    ref: torch.Tensor,
    src: torch.Tensor,
    K1: torch.Tensor,
    extrinsics: torch.Tensor,
    depth_range: torch.Tensor,
):
    """The eval-mode CVPE of ``SourceEnhancer._cvpe`` with one source's two warped volumes at a time.

    The camera gates of all ``2 B S`` cameras come from one call; the feature path is per image.

    Args:
        ref: ``[B, C, h, w]``; src: ``[B, S, C, h, w]`` stage-1 features (source n is read before ``n``
            is yielded).

    Yields:
        Per source ``(n, cvpe_ref, cvpe_src)``, each ``[B, C, h, w]``: the reference warped onto source n
        (``cvpe_ref`` of ``_cvpe``), and source n warped onto the reference (``cvpe_src``).
    """
    B, S, _, h, w = src.shape
    V = S + 1
    P = projection_matrix(K1, extrinsics)  # B,V,4,4
    i2w = image_to_world(K1.reshape(B * V, 3, 3), extrinsics.reshape(B * V, 4, 4), (h, w), camera_mode)
    i2w = i2w.view(B, V, 4, 4)
    cameras = torch.cat([i2w[:, 1:].reshape(B * S, 4, 4), i2w[:, :1].expand(B, S, 4, 4).reshape(B * S, 4, 4)])
    gates = encoder.camera_gate(cameras)
    gates = gates.view(2, B, S, *gates.shape[1:])  # direction, batch element, source
    ones = torch.ones(B, h, w, device=ref.device, dtype=ref.dtype)
    depths = 1.0 / inverse_hypotheses(
        ones / depth_range[:, 1, None, None], ones / depth_range[:, 0, None, None], planes
    )
    for n in range(S):
        P_src = P[:, n + 1]
        volumes = torch.cat(
            [
                plane_sweep_warp(ref, relative_projection(P[:, 0], P_src), depths),
                plane_sweep_warp(src[:, n], relative_projection(P_src, P[:, 0]), depths),
            ]
        )  # 2B,C,P,h,w
        both = encoder.apply_gate(volumes, gates[:, :, n].flatten(0, 1))
        del volumes
        yield n, both[:B], both[B:]
        del both


def transformer_per_item(transformer: CVPETransformer, tokens: list[torch.Tensor]) -> torch.Tensor:
    """``transformer.forward`` without autograd, each layer by :func:`attention_layer_per_item`.

    ``tokens`` is ``[src, ref]`` and is emptied. The cross layers read the reference tokens only through
    their key-value products and key sums, which depend on those tokens and the layer's weights alone:
    they are made for all cross layers first (``[h, d, d]`` and ``[h, d]`` per item and layer), so that
    the reference tokens are freed before the first layer runs.
    """
    src, ref = tokens
    tokens.clear()
    layers = list(zip(transformer.layer_names, transformer.layers))
    cross = {
        i: keys_values(layer.attention, ref) for i, (name, layer) in enumerate(layers) if name == "cross"
    }
    del ref
    for i, layer in enumerate(transformer.layers):
        # From the second layer on, src is the previous layer's output (contiguous, ours): overwritten.
        src = attention_layer_per_item(layer, src, src, out=src if i else None, kv=cross.pop(i, None))
    return src


def keys_values(att, source: torch.Tensor) -> tuple[list[torch.Tensor], list[torch.Tensor]]:
    """Per item of ``source`` ``[N, S, C]``: the key-value product ``[1, h, d, d]`` and the key sum
    ``[1, h, d]`` of the linear attention ``att``, one item at a time."""
    N, _, C = source.shape
    h = att.heads
    kv, k_sum = [], []
    for n in range(N):
        k = F.elu(att.key_projection(source[n : n + 1]).view(1, -1, h, C // h)) + 1
        v = att.value_projection(source[n : n + 1]).view(1, -1, h, C // h)
        kv.append(torch.einsum("nshd,nshm->nhmd", k, v))
        k_sum.append(k.sum(dim=1))
        del k, v
    return kv, k_sum


def attention_layer_per_item(
    layer: AttentionLayer,
    x: torch.Tensor,
    source: torch.Tensor,
    out: torch.Tensor | None = None,
    kv: tuple[list[torch.Tensor], list[torch.Tensor]] | None = None,
) -> torch.Tensor:
    """``layer(x, source)`` without autograd, one of the N items at a time; the same values.

    Only the attention normaliser ``z`` is computed on all N items at once; the queries are made for it
    and made again for each item's turn (the same values), so the token-sized temporaries exist for one
    item instead of N.

    Args:
        x: ``[N, L, C]`` queries; source ``[N, S, C]`` keys/values (may be ``x``).
        out: where to write the result; may be ``x`` (each item is written after its last read).
        kv: :func:`keys_values` of ``source``, made already (then ``source`` is not read).

    Returns:
        ``[N, L, C]``: ``out``, or a new tensor.
    """
    att = layer.attention
    N, L, C = x.shape
    h = att.heads
    kv, k_sum = keys_values(att, source) if kv is None else kv
    # The queries of all items, made per item, in the N,h,L,d order that the normaliser einsum's batched
    # matrix product reads (so that it needs no reordered copy of them; the same values).
    q = x.new_empty((N, h, L, C // h))
    for n in range(N):
        q[n] = (F.elu(att.query_projection(x[n : n + 1]).view(L, h, C // h)) + 1).transpose(0, 1)
    z = 1.0 / (torch.einsum("nlhd,nhd->nlh", q.permute(0, 2, 1, 3), torch.cat(k_sum)) + 1e-6)
    del q
    for n in range(N):
        q = F.elu(att.query_projection(x[n : n + 1]).view(1, L, h, C // h)) + 1
        a = torch.einsum("nlhd,nhmd,nlh->nlhm", q, kv[n], z[n : n + 1])
        del q
        y = layer.norm1(x[n : n + 1] + att.out_projection(a.reshape(1, L, C)))
        del a
        y = layer.norm2(y + layer.linear2(F.relu(layer.linear1(y))))
        if out is None:
            out = y.new_empty((N, L, C))
        out[n] = y[0]  # with out=x: item n of x has been read for the last time
    return out
