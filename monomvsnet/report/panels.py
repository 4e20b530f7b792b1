"""One PNG row of panels per view: image, depth, confidence, fusion's kept pixels, GT depth and signed error.

Plotting library: matplotlib, drawn on its Agg canvas (``matplotlib.figure.Figure`` with
``FigureCanvasAgg``; pyplot is never imported, so no window, display or global backend is involved).
It gives what the panels need and OpenCV lacks: perceptual colour maps (turbo for depth, a diverging
map for the error), colour bars with ticks in the scene's unit and text layout for the metrics.

Colour scales: depth and GT depth share ONE range per scan (:func:`~monomvsnet.report.inputs.
scan_depth_range`, the depths its cameras searched), so that the same colour is the same depth in every
view; confidence is drawn on [0, 1]; the error ``prediction - GT`` on a symmetric range per scan,
white at zero (red: too far, blue: too near). Pixels without a value (no predicted depth, no GT) are
grey.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from matplotlib.axes import Axes
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.colors import Normalize
from matplotlib.figure import Figure
from matplotlib.image import AxesImage

from .inputs import ViewData

DEPTH_CMAP = "turbo"
CONFIDENCE_CMAP = "magma"
ERROR_CMAP = "RdBu_r"
MISSING_GREY = (0.5, 0.5, 0.5, 1.0)
PANEL_INCHES = 3.2  # width of one panel
DPI = 100


def signed_error(depth: np.ndarray, gt: np.ndarray) -> np.ndarray:
    """``depth - gt`` (float64) where both are valid (GT > 0, finite predicted depth > 0), NaN elsewhere."""
    depth, gt = np.asarray(depth, np.float64), np.asarray(gt, np.float64)
    valid = (gt > 0) & np.isfinite(depth) & (depth > 0)
    return np.where(valid, depth - gt, np.nan)


def scan_error_range(views: list[ViewData]) -> float:
    """The half-range of a scan's error colour scale: the 95th percentile of |error| over its views'
    valid pixels (at least 1e-6 of the depth unit; 1 without any)."""
    errors = [np.abs(signed_error(v.outputs.depth, v.gt)) for v in views if v.gt is not None]
    values = np.concatenate([e[np.isfinite(e)] for e in errors]) if errors else np.zeros(0)
    return max(float(np.percentile(values, 95)), 1e-6) if values.size else 1.0


def metrics_text(m: dict, unit: str) -> str:
    """The per-view metrics written on the error panel (:func:`monomvsnet.eval.depth.depth_metrics`)."""
    if m["missing"] or not m["num_pixels"]:
        return "no valid prediction on GT pixels" if m["missing"] else "no GT pixel"
    thresholds = [k for k in m if k.startswith("e") and k[1:].replace(".", "").isdigit()]
    parts = [f"MAE {m['mae']:.2f} {unit}"] + [f">{k[1:]} {unit}: {m[k]:.1f}%" for k in thresholds]
    return "\n".join([parts[0], "  ".join(parts[1:]), f"no depth: {m['invalid']:.1f}%"])


@dataclass
class PanelRow:
    """A drawn row: its figure and, by panel name, the axes and images (tests read the scales off them).

    Panel names: ``image``, ``depth``, ``confidence``, ``kept`` (fusion ran), ``gt`` and ``error``
    (GT given).
    """

    figure: Figure
    axes: dict[str, Axes]
    images: dict[str, AxesImage]
    error: np.ndarray | None  # the signed error drawn, [H, W] (NaN: not drawn)

    def png(self) -> bytes:
        """The row as PNG bytes."""
        import io

        buf = io.BytesIO()
        FigureCanvasAgg(self.figure).print_png(buf)
        return buf.getvalue()


def _cmap(name: str):
    from matplotlib import colormaps

    return colormaps[name].with_extremes(bad=MISSING_GREY)


def draw_row(
    data: ViewData,
    depth_range: tuple[float, float],
    error_max: float | None = None,
    unit: str = "mm",
    title: str = "",
) -> PanelRow:
    """Draw one view's panels (module docstring).

    Args:
        data: the view's maps (:func:`~monomvsnet.report.inputs.load_view`).
        depth_range: (near, far) of the depth colour bar, the scan's.
        error_max: half-range of the error scale, the scan's (:func:`scan_error_range`); default: this
            view's 95th percentile.
        unit: the depth unit of the colour bars and metrics.
        title: written above the row.
    """
    out = data.outputs
    names = ["image", "depth", "confidence"]
    if data.kept is not None:
        names.append("kept")
    if data.gt is not None:
        names += ["gt", "error"]
    H, W = out.depth.shape
    height = 0.78 * PANEL_INCHES * H / W + 0.75  # the image part of a panel is ~0.78 of its width
    fig = Figure(figsize=(PANEL_INCHES * len(names), height), dpi=DPI, layout="constrained")
    FigureCanvasAgg(fig)
    axes = dict(zip(names, fig.subplots(1, len(names), squeeze=False)[0]))
    images: dict[str, AxesImage] = {}
    depth_norm = Normalize(*depth_range)
    bar = {"shrink": 0.85, "pad": 0.01}

    axes["image"].imshow(out.image, interpolation="nearest")
    axes["image"].set_title(f"view {data.view}")
    depth = np.where(out.depth > 0, out.depth, np.nan)
    images["depth"] = axes["depth"].imshow(
        depth, cmap=_cmap(DEPTH_CMAP), norm=depth_norm, interpolation="nearest"
    )
    fig.colorbar(images["depth"], ax=axes["depth"], label=f"depth ({unit})", **bar)
    axes["depth"].set_title("depth")
    images["confidence"] = axes["confidence"].imshow(
        out.confidence, cmap=_cmap(CONFIDENCE_CMAP), norm=Normalize(0.0, 1.0), interpolation="nearest"
    )
    fig.colorbar(images["confidence"], ax=axes["confidence"], label="confidence", **bar)
    axes["confidence"].set_title("confidence")
    if data.kept is not None:
        images["kept"] = axes["kept"].imshow(data.kept, cmap="gray", vmin=0, vmax=1, interpolation="nearest")
        valid = data.fusion["valid"] if data.fusion else int((out.depth > 0).sum())
        share = data.kept.sum() / valid if valid else 0.0
        axes["kept"].set_title(f"fusion kept {int(data.kept.sum())} px ({100 * share:.1f}%)")
    error = None
    if data.gt is not None:
        gt = np.where(data.gt > 0, data.gt, np.nan)
        images["gt"] = axes["gt"].imshow(gt, cmap=_cmap(DEPTH_CMAP), norm=depth_norm, interpolation="nearest")
        fig.colorbar(images["gt"], ax=axes["gt"], label=f"depth ({unit})", **bar)
        axes["gt"].set_title("GT depth")
        error = signed_error(out.depth, data.gt)
        if error_max is None:
            finite = np.abs(error[np.isfinite(error)])
            error_max = max(float(np.percentile(finite, 95)), 1e-6) if finite.size else 1.0
        images["error"] = axes["error"].imshow(
            error, cmap=_cmap(ERROR_CMAP), norm=Normalize(-error_max, error_max), interpolation="nearest"
        )
        fig.colorbar(images["error"], ax=axes["error"], label=f"depth - GT ({unit})", **bar)
        axes["error"].set_title("error")
        if data.metrics is not None:
            axes["error"].text(
                0.02, 0.02, metrics_text(data.metrics, unit), transform=axes["error"].transAxes,
                fontsize=7, va="bottom", ha="left", bbox={"facecolor": "white", "alpha": 0.8, "lw": 0},
            )  # fmt: skip
    for ax in axes.values():
        ax.set_xticks([])
        ax.set_yticks([])
    if title:
        fig.suptitle(title, fontsize=9)
    return PanelRow(fig, axes, images, error)


def finite_or_none(x: float) -> float | None:
    """``x``, or None for NaN (JSON's null)."""
    return None if x is None or (isinstance(x, float) and math.isnan(x)) else x
