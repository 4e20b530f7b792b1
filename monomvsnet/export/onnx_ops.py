"""ONNX translations of the operators of the network that ``torch.onnx`` cannot export by itself.

Only the exported graph uses these; the PyTorch model keeps its own operators (and its numbers).

* ``aten.inverse``: the 4x4 inverses of the camera matrices (``torch.inverse`` in
  :func:`monomvsnet.geometry.relative_projection` and the CVPE camera matrix). ONNX has no matrix
  inverse (only ONNX Runtime's contrib ``com.microsoft.Inverse``, which other runtimes lack), so the
  graph computes the adjugate over the determinant, in float64, from standard operators: exact for
  any invertible matrix, unlike an unpivoted elimination, and float64 keeps the rounding of the
  cofactors of a projection matrix (entries up to ~1e3) below the float32 result's.

The functions are onnxscript "traced" functions: ``torch.onnx`` runs the Python once with symbolic
values, so the loops below are unrolled into the graph.
"""

from __future__ import annotations

from onnxscript import ir
from onnxscript import opset18 as op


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


# What :func:`monomvsnet.export.exporter.export_onnx` passes as
# ``torch.onnx.export(custom_translation_table=...)``, keyed by the name of the ATen operator.
TRANSLATIONS = {
    "aten::inverse": inverse,
}
