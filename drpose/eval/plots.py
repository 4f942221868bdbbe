"""AP curves as PNG, in the layout of the NOCS/SPD mAP plots.

One figure per IoU convention with three panels: AP vs 3D-IoU threshold, AP vs rotation
threshold (degrees, translation unconstrained at 100 cm) and AP vs translation threshold
(cm, rotation unconstrained at 360°); one line per category plus a dashed mean.
Reads the ``curves`` block of a metrics.json object, so plots can be redrawn from a file.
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
