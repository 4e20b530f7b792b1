"""MVSNet view-selection files (``pair.txt``): read, check and write. A malformed file raises
:class:`~monomvsnet.data.io.MVSFormatError` naming the file and the 1-based line.
"""

from __future__ import annotations

from collections.abc import Sequence

from ..utils.atomic import atomic_write_text
from .cams import NumberedLines, format_number
from .io import MVSFormatError, PathLike


def _describe_views(views: Sequence[int]) -> str:
    ordered = sorted(views)
    if not ordered:
        return "none"
    if ordered == list(range(ordered[0], ordered[-1] + 1)):
        return f"{ordered[0]}..{ordered[-1]}"
    shown = ", ".join(str(v) for v in ordered[:10])
    return shown + (", ..." if len(ordered) > 10 else "")


def read_pair_file(path: PathLike, num_views: int | None = None) -> list[tuple[int, list[int]]]:
    """Read a ``pair.txt`` view-selection file.

    Layout: the number of views N, then per view a line with the reference id and a line
    ``n id_1 score_1 ... id_n score_n``. Scores may be floats and are checked but not returned.

    Args:
        path: the pair file.
        num_views: if given, ids must be < num_views; otherwise every source id must itself be listed
            as a reference view in the file.

    Returns:
        [(ref_id, [src_id, ...]), ...] in file order, sources in file order (best first by convention).

    Raises:
        MVSFormatError: naming the file, the line and what is wrong (also: a view among its own sources,
            a source listed twice, a source id that is not a view of the scene).
    """
    if num_views is not None and num_views < 0:
        raise ValueError(f"num_views must be non-negative, got {num_views}")
    lines = NumberedLines(path)
    lineno, tokens = lines.next("the number of views")
    if len(tokens) != 1:
        raise MVSFormatError(
            path, f"expected 1 integer (the number of views), found {len(tokens)} values", lineno
        )
    count = lines.integer(lineno, tokens[0], "number of views")

    pairs: list[tuple[int, list[int]]] = []
    src_lines: list[int] = []
    ref_lines: dict[int, int] = {}
    for block in range(count):
        if lines.done():
            raise MVSFormatError(path, f"expected {count} view blocks, found {block}", lines.end_line)
        lineno, tokens = lines.next("a reference view id")
        if len(tokens) != 1:
            raise MVSFormatError(
                path, f"expected 1 integer (reference view id), found {len(tokens)} values", lineno
            )
        ref = lines.integer(lineno, tokens[0], "reference view id")
        if num_views is not None and ref >= num_views:
            raise MVSFormatError(
                path, f"reference view {ref} does not exist (views are 0..{num_views - 1})", lineno
            )
        if ref in ref_lines:
            raise MVSFormatError(
                path, f"reference view {ref} listed twice (first at line {ref_lines[ref]})", lineno
            )
        ref_lines[ref] = lineno

        lineno, tokens = lines.next(
            f"the source list of reference view {ref} (view block {block + 1} of {count})"
        )
        n_src = lines.integer(lineno, tokens[0], "number of source views")
        if len(tokens) != 1 + 2 * n_src:
            raise MVSFormatError(
                path,
                f"expected {1 + 2 * n_src} entries ({n_src} source views as id/score pairs after the count), "
                f"found {len(tokens)}",
                lineno,
            )
        srcs = [lines.integer(lineno, tok, "source view id") for tok in tokens[1::2]]
        if ref in srcs:
            raise MVSFormatError(
                path,
                f"reference view {ref} lists itself as a source view: a view cannot check its own depth",
                lineno,
            )
        repeated = sorted({s for s in srcs if srcs.count(s) > 1})
        if repeated:
            raise MVSFormatError(
                path, f"reference view {ref} lists source view {repeated[0]} more than once", lineno
            )
        lines.numbers(lineno, tokens[2::2], None, "source view score")
        pairs.append((ref, srcs))
        src_lines.append(lineno)

    if not lines.done():
        lineno, tokens = lines.next("the end of the file")
        raise MVSFormatError(
            path, f"unexpected content after the {count} view blocks: {' '.join(tokens)[:60]!r}", lineno
        )

    if num_views is not None:
        valid, described = set(range(num_views)), _describe_views(range(num_views))
    else:
        valid, described = set(ref_lines), _describe_views(list(ref_lines))
    for (_, srcs), lineno in zip(pairs, src_lines):
        for src in srcs:
            if src not in valid:
                raise MVSFormatError(
                    path, f"source view {src} does not exist (views are {described})", lineno
                )
    return pairs


def write_pair_file(
    path: PathLike,
    pairs: Sequence[tuple[int, Sequence[int]]],
    scores: Sequence[Sequence[float]] | None = None,
) -> None:
    """Write a ``pair.txt`` file.

    Args:
        path: the file to create or overwrite.
        pairs: [(ref_id, [src_id, ...]), ...], written in this order.
        scores: per pair, one score per source; defaults to 0.0 everywhere, because the readers here
            use only the ids and their order.

    Raises:
        ValueError: negative ids, or scores that do not match the source lists.
    """
    if scores is not None and len(scores) != len(pairs):
        raise ValueError(f"write_pair_file: {len(scores)} score lists for {len(pairs)} pairs")
    out = [str(len(pairs))]
    for i, (ref, srcs) in enumerate(pairs):
        view_scores = [0.0] * len(srcs) if scores is None else list(scores[i])
        if len(view_scores) != len(srcs):
            raise ValueError(
                f"write_pair_file: view {ref} has {len(srcs)} sources but {len(view_scores)} scores"
            )
        if int(ref) < 0 or any(int(s) < 0 for s in srcs):
            raise ValueError(f"write_pair_file: negative view id in pair of view {ref}")
        out.append(str(int(ref)))
        out.append(
            " ".join([str(len(srcs))] + [f"{int(s)} {format_number(c)}" for s, c in zip(srcs, view_scores)])
        )
    atomic_write_text(path, "\n".join(out) + "\n", encoding="ascii")
