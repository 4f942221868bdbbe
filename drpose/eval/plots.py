"""AP curves as PNG, in the layout of the NOCS/SPD mAP plots.

One figure per IoU convention with three panels: AP vs 3D-IoU threshold, AP vs rotation
threshold (degrees, translation unconstrained at 100 cm) and AP vs translation threshold
(cm, rotation unconstrained at 360°); one line per category plus a dashed mean.
Reads the ``curves`` block of a metrics.json object, so plots can be redrawn from a file.

:func:`plot_error_histograms` draws the per-category error histograms of the failure page
(``vis/errors.png``, :mod:`drpose.eval.failures`).
"""
from __future__ import annotations

from pathlib import Path
from typing import Any, Mapping

import numpy as np

from drpose.utils.io import atomic_path


def _series(values: list) -> np.ndarray:
    return np.array([np.nan if v is None else v for v in values], dtype=np.float64)


def plot_ap_curves(metrics: Mapping[str, Any], out_dir: str | Path, prefix: str = "ap_curves",
                   dpi: int = 120) -> list[Path]:
    """Write ``{prefix}_{convention}.png`` for each convention; returns the paths."""
    # Figure objects draw with the Agg canvas without touching pyplot's global backend.
    from matplotlib import colormaps
    from matplotlib.figure import Figure

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    curves = metrics["curves"]
    cats = list(metrics["categories"])
    iou_x = 100 * np.asarray(curves["iou_thresholds"])
    deg_x = np.asarray(curves["degree_thresholds"])
    sh_x = np.asarray(curves["shift_thresholds"])
    cmap = colormaps["tab10"]
    paths = []
    for conv in metrics.get("iou_conventions", [k for k in curves if isinstance(curves[k], dict)]):
        cv = curves[conv]
        fig = Figure(figsize=(10, 3.6))
        axes = fig.subplots(1, 3)
        panels = ((axes[0], "iou", iou_x, "3D IoU (%)", (0, 100), [0, 25, 50, 75, 100]),
                  (axes[1], "degree", deg_x, "Rotation error (°)", (0, 60), [0, 20, 40, 60]),
                  (axes[2], "shift", sh_x, "Translation error (cm)", (0, 10), [0, 5, 10]))
        for ax, key, x, xlabel, xlim, ticks in panels:
            for i, c in enumerate(cats):
                ax.plot(x, _series(cv[key][c]), color=cmap(i % 10), lw=1.4, label=c)
            ax.plot(x, _series(cv[key]["mean"]), color="black", ls="--", lw=1.8, label="mean")
            ax.set_xlim(*xlim)
            ax.set_ylim(0, 100)
            ax.set_xticks(ticks)
            ax.set_xlabel(xlabel)
            ax.grid(alpha=0.4)
        axes[0].set_ylabel("Average precision (%)")
        axes[0].set_title("3D IoU", fontsize=10)
        axes[1].set_title("Rotation (at 100 cm)", fontsize=10)
        axes[2].set_title("Translation (at 360°)", fontsize=10)
        axes[2].legend(loc="lower right", fontsize="small")
        fig.suptitle(f"AP curves — {conv} IoU convention", fontsize=11)
        fig.tight_layout()
        path = out_dir / f"{prefix}_{conv}.png"
        with atomic_path(path, suffix=".png") as tmp:
            fig.savefig(tmp, dpi=dpi, format="png")
        paths.append(path)
    return paths


# Histogram bins of the failure page: errors beyond the last edge are counted in the last bin.
ROT_BINS = np.arange(0.0, 180.0 + 1e-9, 5.0)
TRANS_BINS = np.arange(0.0, 20.0 + 1e-9, 0.5)
SIZE_BINS = np.arange(0.0, 100.0 + 1e-9, 2.5)


def _clipped_hist(ax, values: np.ndarray, bins: np.ndarray, color) -> None:
    v = np.asarray(values, np.float64)
    v = np.clip(v[np.isfinite(v) | (v == np.inf)], bins[0], bins[-1])  # +inf (degenerate) -> last bin
    counts, _ = np.histogram(v, bins=bins)
    ax.stairs(counts, bins, fill=True, color=color)  # one artist per panel: ax.hist's bars are slow to lay out


def plot_error_histograms(errors: Mapping[str, Mapping[str, np.ndarray]], missed: Mapping[str, int],
                          path: str | Path, dpi: int = 90) -> Path:
    """One PNG of per-category error histograms (docs/evaluation.md, "Failure cases").

    errors: {category: {"deg": (n,), "cm": (n,), "size": (n,) predicted / GT size ratio}} of the
    instances with a prediction; missed: {category: instances without one} (in the row title,
    not in the histograms). Columns: rotation (0-180 degrees, lines at 5 and 10), translation
    (0-20 cm, lines at 2 and 5), size error |ratio - 1| (0-100 %); values beyond the axis are
    counted in its last bin. Written atomically; returns ``path``.
    """
    from matplotlib import colormaps
    from matplotlib.figure import Figure
    from matplotlib.ticker import MaxNLocator

    path = Path(path)
    names = list(errors) or ["(no instances)"]
    height = 0.7 + 1.9 * len(names)
    fig = Figure(figsize=(10, height))
    axes = np.asarray(fig.subplots(len(names), 3, squeeze=False))
    # fixed margins: tight_layout measures every tick label and costs more than the drawing
    fig.subplots_adjust(left=0.06, right=0.98, top=1 - 0.3 / height, bottom=0.5 / height, wspace=0.18,
                        hspace=0.45)
    cmap = colormaps["tab10"]
    for i, name in enumerate(names):
        e = errors.get(name, {})
        col = cmap(i % 10)
        size_err = 100.0 * np.abs(np.asarray(e.get("size", []), np.float64) - 1.0)
        panels = ((e.get("deg", []), ROT_BINS, "rotation error (°)", (5, 10)),
                  (e.get("cm", []), TRANS_BINS, "translation error (cm; last bin ≥ 20)", (2, 5)),
                  (size_err, SIZE_BINS, "size error |pred / GT − 1| (%; last bin ≥ 100)", ()))
        for ax, (vals, bins, label, lines) in zip(axes[i], panels):
            _clipped_hist(ax, vals, bins, col)
            for x in lines:
                ax.axvline(x, color="black", ls="--", lw=0.8)
            ax.set_xlim(bins[0], bins[-1])
            ax.yaxis.set_major_locator(MaxNLocator(integer=True))
            if not len(vals):
                ax.set_ylim(0, 1)
            if i == len(names) - 1:
                ax.set_xlabel(label)
        n = len(e.get("deg", []))
        axes[i, 0].set_ylabel("instances")
        axes[i, 0].set_title(f"{name}: {n} predicted, {missed.get(name, 0)} missed", fontsize=9, loc="left")
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(path, suffix=".png") as tmp:
        fig.savefig(tmp, dpi=dpi, format="png")
    return path
