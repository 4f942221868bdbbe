"""Human-readable evaluation report (report.md) and the Chamfer-distance table.

Columns follow the paper: 3D25 3D50 3D75 5°2cm 5°5cm 10°2cm 10°5cm, one row per category
and a mean row, one table per IoU convention. :func:`failures_markdown` is the section that
links the failure overlays (``vis/``, :mod:`drpose.eval.failures`).
"""
from __future__ import annotations

from typing import Any, Mapping, Sequence

import numpy as np

from drpose.eval.protocol import METRICS

_CONVENTION_TITLES = {
    "legacy": "legacy IoU — comparable with published tables",
    "correct": "correct IoU — true axis-aligned bounds",
    "oriented": "oriented IoU — exact box overlap",
}

CONVENTION_NOTE = (
    "Two 3D-IoU conventions are reported. **legacy** reproduces the published NOCS/SPD/DR-Pose "
    "evaluator: it takes the box bounds across x/y/z *per corner* of the 3x8 corner array (the "
    "axis-0 quirk) instead of per axis, which inflates IoU for objects about 1 m from the camera "
    "(two 0.2x0.3x0.2 m boxes 2 cm apart at 1 m: legacy 0.92, true 0.82). Use it only to compare "
    "with published numbers. **correct** uses the true per-axis bounds of the transformed corners. "
    "Pose columns (n°m cm) are computed among each convention's own IoU > 0.1 matches, so they can "
    "differ slightly between conventions too."
)


def _fmt(v: Any) -> str:
    return "n/a" if v is None or (isinstance(v, float) and not np.isfinite(v)) else f"{v:.1f}"


def metrics_table(metrics: Mapping[str, Any], convention: str) -> str:
    """Markdown table of one convention: per-class rows and the mean row."""
    head = "| category | " + " | ".join(m[1] for m in METRICS) + " |"
    sep = "|---|" + "---:|" * len(METRICS)
    rows = [head, sep]
    for c in metrics["categories"]:
        vals = metrics["per_class"][c][convention]
        rows.append(f"| {c} | " + " | ".join(_fmt(vals[m[0]]) for m in METRICS) + " |")
    mean = metrics["mean"][convention]
    rows.append("| **mean** | " + " | ".join(f"**{_fmt(mean[m[0]])}**" for m in METRICS) + " |")
    return "\n".join(rows)


def render_report(metrics: Mapping[str, Any], source: str | None = None,
                  chamfer: Mapping[str, Any] | None = None) -> str:
    """report.md text from a metrics.json object (and optionally a :func:`chamfer_table`)."""
    cats = metrics["categories"]
    sym = metrics.get("symmetric", [])
    hsym = metrics.get("handle_symmetric", [])
    lines = ["# Evaluation report (NOCS protocol)", ""]
    if source:
        lines.append(f"Predictions: `{source}`  ")
    lines.append(f"Frames: {metrics.get('num_frames', 'n/a')}  ")
    lines.append(f"Categories: {', '.join(cats)}  ")
    sym_txt = ", ".join(sym) if sym else "none"
    if hsym:
        sym_txt += f"; {', '.join(hsym)} when the GT handle is not visible"
    lines += [f"Symmetric about y: {sym_txt}", "",
              "AP in percent (VOC all-points, pooled over frames); the mean is over categories "
              "with ground truth; n/a = no ground truth of that category.", "", CONVENTION_NOTE, ""]
    for conv in metrics.get("iou_conventions", list(metrics["mean"])):
        lines += [f"## {_CONVENTION_TITLES.get(conv, conv)}", "", metrics_table(metrics, conv), ""]
    counts = metrics.get("counts")
    if counts:
        convs = metrics.get("iou_conventions", list(metrics["mean"]))
        lines += ["## Counts", "",
                  "| category | GT | predictions | " + " | ".join(f"GT matched IoU>0.1 ({c})" for c in convs) + " |",
                  "|---|---:|---:|" + "---:|" * len(convs)]
        for c in cats:
            k = counts[c]
            lines.append(f"| {c} | {k['gt']} | {k['pred']} | "
                         + " | ".join(str(k.get(f"gt_matched_iou0.1_{cv}", "")) for cv in convs) + " |")
        lines.append("")
    if chamfer:
        lines += ["## Deformation quality", "", render_chamfer_markdown(chamfer), ""]
    return "\n".join(lines)


def chamfer_table(per_instance_cd: Sequence[float] | np.ndarray, class_ids: Sequence[int] | np.ndarray,
                  categories: Sequence[str]) -> dict[str, Any]:
    """Per-category mean Chamfer distance in units of 1e-3 (i.e. CD x 1000).

    per_instance_cd: (N,) CD values already computed (e.g. drpose.geometry.chamfer_distance);
    class_ids: (N,) 1-based into categories. Returns {"unit": "1e-3", "per_class": {name:
    value | None}, "count": {name: n}, "mean": mean over categories with instances | None}.
    """
    cd = np.asarray(per_instance_cd, np.float64).reshape(-1)
    ids = np.asarray(class_ids).reshape(-1)
    if cd.shape != ids.shape:
        raise ValueError(f"chamfer_table: {cd.size} CD values but {ids.size} class ids")
    if not np.isfinite(cd).all() or np.any(cd < 0):
        raise ValueError("chamfer_table: CD values must be finite and >= 0")
    if ids.size and (not np.issubdtype(ids.dtype, np.integer) or ids.min() < 1 or ids.max() > len(categories)):
        raise ValueError(f"chamfer_table: class ids must be integers in 1..{len(categories)}")
    per, count = {}, {}
    for k, name in enumerate(categories, 1):
        sel = cd[ids == k]
        count[name] = int(sel.size)
        per[name] = float(sel.mean() * 1e3) if sel.size else None
    vals = [v for v in per.values() if v is not None]
    return {"unit": "1e-3", "per_class": per, "count": count, "mean": float(np.mean(vals)) if vals else None}


def render_chamfer_markdown(table: Mapping[str, Any]) -> str:
    """Markdown table of :func:`chamfer_table` output: one column per category plus mean."""
    names = list(table["per_class"])
    head = "| Chamfer distance (×10⁻³) | " + " | ".join(names) + " | mean |"
    sep = "|---|" + "---:|" * (len(names) + 1)
    fmt = lambda v: "n/a" if v is None else f"{v:.2f}"  # noqa: E731
    row = "| CD | " + " | ".join(fmt(table["per_class"][n]) for n in names) + f" | {fmt(table['mean'])} |"
    cnt = "| instances | " + " | ".join(str(table["count"][n]) for n in names) + \
        f" | {sum(table['count'].values())} |"
    return "\n".join([head, sep, row, cnt])


def failures_markdown(vis: Mapping[str, Any]) -> str:
    """The report's "Failure cases" section from :func:`drpose.eval.failures.write_failure_vis`'s summary:
    per category the instances with and without a prediction, median errors and the page of the worst."""
    d = vis["dir"]
    fmt = lambda v, p: "n/a" if v is None else f"{v:.{p}f}"  # noqa: E731
    lines = ["## Failure cases", "",
             f"Overlays of the {vis['worst']} worst instances per category by rotation error — the error the "
             "metrics use (for symmetric GTs, and mugs with a hidden handle, the angle between the y axes): GT "
             "box green, predicted box red, the mask the estimator used yellow; rotation, translation, 3D IoU "
             "(correct convention) and the predicted / GT size ratio printed on each. Error histograms per "
             f"category: [{d}/{vis['errors_png']}]({d}/{vis['errors_png']}).", "",
             "| category | GT | predicted | missed | median rotation (°) | median translation (cm) | worst |",
             "|---|---:|---:|---:|---:|---:|---|"]
    for name, c in vis["per_class"].items():
        page = f"[{c['page']}]({d}/{c['page']})" if c["page"] else "–"
        lines.append(f"| {name} | {c['gt']} | {c['predicted']} | {c['missed']} | {fmt(c['median_deg'], 1)} | "
                     f"{fmt(c['median_cm'], 2)} | {page} |")
    lines += ["", f"Missed: {vis['missed']} GT instances without a usable prediction (not detected, or a fit that "
                  "failed: too few points, RANSAC failure). They are misses in the metrics, not drawn here; "
                  f"[{d}/{vis['failures_json']}]({d}/{vis['failures_json']}) lists each with its reason, and the "
                  "drawn ones with their errors."]
    return "\n".join(lines)
