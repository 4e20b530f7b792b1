"""ONNX translations of the operators of the network that ``torch.onnx`` cannot export by itself.

Only the exported graph uses these; the PyTorch model keeps its own operators (and its numbers).

* ``aten.inverse``: the 4x4 inverses of the camera matrices (``torch.inverse`` in
  :func:`monomvsnet.geometry.relative_projection` and the CVPE camera matrix). ONNX has no matrix
  inverse (only ONNX Runtime's contrib ``com.microsoft.Inverse``, which other runtimes lack), so the
  graph computes the adjugate over the determinant, in float64, from standard operators: exact for
  any invertible matrix, unlike an unpivoted elimination, and float64 keeps the rounding of the
  cofactors of a projection matrix (entries up to ~1e3) below the float32 result's.

* ``aten.scaled_dot_product_attention``: the attention of Depth Anything V2's ViT. ONNX's own
  operators (``MatMul``, ``Softmax``; opset 23's ``Attention`` alike in ONNX Runtime 1.32) hold the whole
  ``[B, heads, N, N]`` score matrix and its softmax, 536 MiB each at 1152x832 (4839 tokens); ONNX
  Runtime's contrib ``com.microsoft.MultiHeadAttention`` streams over blocks of keys (its CPU kernel
  is a flash attention, as PyTorch's is). Measured alone at 4839 tokens, 6 heads of 64, 2 threads: 85
  against 115 ms, peak RSS 350 against 940 MB, the outputs within 1e-7. ``export_onnx(...,
  standard_ops=True)`` (``monomvsnet-export --standard-ops``) leaves this one out, for a graph of ONNX's
  own operators only (other runtimes than ONNX Runtime).

The functions are onnxscript "traced" functions: ``torch.onnx`` runs the Python once with symbolic
values, so the loops below are unrolled into the graph.
"""

from __future__ import annotations

from onnx.defs import OpSchema
from onnxscript import ir
from onnxscript import opset18 as op
from onnxscript.values import Op, Opset


def _contrib_schema() -> OpSchema:
    """The part of ONNX Runtime's ``com.microsoft.MultiHeadAttention`` schema used here (query, key and
    value ``[B, N, heads * d]`` in, ``[B, N, heads * d]`` out; the runtime's schema has more optional
    inputs and outputs). The onnx package registers no schemas of ONNX Runtime's contrib domain."""
    param = OpSchema.FormalParameter
    return OpSchema(
        "MultiHeadAttention",
        "com.microsoft",
        1,
        inputs=[param("query", "T"), param("key", "T"), param("value", "T")],
        outputs=[param("output", "T")],
        type_constraints=[("T", ["tensor(float)"], "float32")],
        attributes=[
            OpSchema.Attribute("num_heads", OpSchema.AttrType.INT, "the number of heads", required=True)
        ],
    )


_multi_head_attention = Op(Opset("com.microsoft", 1), "MultiHeadAttention", _contrib_schema())


def _entry(a, i: int, j: int):
    """``a[..., i:i+1, j:j+1]`` (kept as ``[..., 1, 1]`` so that rows and columns concatenate back)."""
    starts = op.Constant(value_ints=[i, j])
    ends = op.Constant(value_ints=[i + 1, j + 1])
    return op.Slice(a, starts, ends, op.Constant(value_ints=[-2, -1]))


def inverse(A):
    """``torch.inverse`` of a batch of 4x4 matrices ``[..., 4, 4]`` (a singular one gives inf/NaN)."""
    shape = getattr(A, "shape", None)
    if shape is not None and [int(d) if isinstance(d, int) else d for d in shape][-2:] != [4, 4]:
        raise NotImplementedError(f"inverse: only 4x4 matrices are exported, got shape {shape}")
    a = op.Cast(A, to=ir.DataType.DOUBLE)
    m = [[_entry(a, i, j) for j in range(4)] for i in range(4)]

    def cofactor(i: int, j: int):
        """Cofactor ``C_ij``: the signed determinant of ``a`` without row i and column j."""
        rows = [r for r in range(4) if r != i]
        cols = [c for c in range(4) if c != j]
        # 3x3 determinant of (rows x cols), expanded along its first row.
        total = None
        for k, c in enumerate(cols):
            rest = tuple(x for x in cols if x != c)
            sub = op.Sub(
                op.Mul(m[rows[1]][rest[0]], m[rows[2]][rest[1]]),
                op.Mul(m[rows[2]][rest[0]], m[rows[1]][rest[1]]),
            )
            term = op.Mul(m[rows[0]][c], sub)
            total = term if total is None else (op.Sub(total, term) if k % 2 else op.Add(total, term))
        return total if (i + j) % 2 == 0 else op.Neg(total)

    cof = [[cofactor(i, j) for j in range(4)] for i in range(4)]
    det = op.Add(
        op.Add(op.Mul(m[0][0], cof[0][0]), op.Mul(m[0][1], cof[0][1])),
        op.Add(op.Mul(m[0][2], cof[0][2]), op.Mul(m[0][3], cof[0][3])),
    )
    # inverse[i][j] = C_ji / det (the adjugate is the transposed cofactor matrix).
    rows = [op.Concat(*[cof[j][i] for j in range(4)], axis=-1) for i in range(4)]
    return op.CastLike(op.Div(op.Concat(*rows, axis=-2), det), A)


def attention(
    query, key, value, attn_mask=None, dropout_p=0.0, is_causal=False, scale=None, enable_gqa=False
):
    """``F.scaled_dot_product_attention(q, k, v)`` of ``[B, heads, N, head_dim]`` tensors (no mask, no
    dropout, the default scale ``head_dim ** -0.5``) as ``com.microsoft.MultiHeadAttention`` over
    ``[B, N, heads * head_dim]``."""
    if attn_mask is not None or dropout_p or is_causal or scale is not None or enable_gqa:
        raise NotImplementedError("attention: only the unmasked default form of scaled_dot_product_attention")
    b, heads, n, dim = (int(d) for d in query.shape)

    def tokens(x):  # [B, heads, N, d] -> [B, N, heads * d]
        return op.Reshape(op.Transpose(x, perm=[0, 2, 1, 3]), op.Constant(value_ints=[b, n, heads * dim]))

    out = _multi_head_attention(tokens(query), tokens(key), tokens(value), num_heads=heads)
    return op.Transpose(op.Reshape(out, op.Constant(value_ints=[b, n, heads, dim])), perm=[0, 2, 1, 3])


# What :func:`monomvsnet.export.exporter.export_onnx` passes as
# ``torch.onnx.export(custom_translation_table=...)``, keyed by the name of the ATen operator.
TRANSLATIONS = {
    "aten::inverse": inverse,
    "aten::scaled_dot_product_attention": attention,
}
# The translations of ``standard_ops=True``: into ONNX's own operators only.
STANDARD_TRANSLATIONS = {"aten::inverse": inverse}
