"""Detected-mask pose accuracy of a trained run under other mask clean-ups (docs/status.md,
"Detected masks and pose").

    .venv/bin/python benchmarks/bench_mask_cleanup.py --run runs/small --out runs/cleanup \
        [--settings 0.004:1,0.004:0,0.004:2] [--split val] [--threads 2]

Before the pose networks take their points, the evaluate stage drops the pixels of each
segmenter mask lower than ``evaluate.detected_mask_min_height`` metres above the frame's table
plane, then erodes it by ``evaluate.detected_mask_erosion`` pixels. Each ``MIN_HEIGHT:EROSION``
of ``--settings`` runs the evaluate stage's body (:func:`pipelines.stages.evaluate.evaluate_split`,
``masks: predicted``, the run's segmenter and pose networks) with those two values into
``OUT/h<MIN_HEIGHT>-e<EROSION>/`` (its ``predictions.jsonl``, ``metrics.json``, ``report.md``),
and the legacy-IoU headline and per-category 10°5cm are printed for all of them. A setting
whose folder has its ``metrics.json`` is only reported. A setting chosen this way is chosen on
the split it is scored on: its figure is optimistic by that selection.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import torch  # noqa: E402

from benchmarks.readme import machine_line  # noqa: E402

HEADLINE = ("10deg5cm", "5deg2cm", "3D50", "3D75")


def parse_settings(text: str) -> list[tuple[float, int]]:
    """``"0.004:1,0:0"`` -> [(0.004, 1), (0.0, 0)]; a clear error for anything else."""
    out = []
    for item in text.split(","):
        try:
            h, e = item.split(":")
            out.append((float(h), int(e)))
        except ValueError:
            raise SystemExit(f"--settings: '{item}' is not MIN_HEIGHT:EROSION (metres:pixels, e.g. 0.004:1)") from None
    return out


def setting_dir(out: Path, min_height: float, erosion: int) -> Path:
    return out / f"h{min_height:g}-e{erosion}"


def evaluate_setting(run: Path, split: str, out: Path, min_height: float, erosion: int) -> dict:
    """metrics.json of the run's detected-mask evaluation under one clean-up (cached in ``out``)."""
    done = out / "metrics.json"
    if done.is_file():
        return json.loads(done.read_text())
    from drpose.estimator import PoseEstimator
    from pipelines.config import load_pipeline_config
    from pipelines.stages.evaluate import evaluate_split, symmetric_categories

    cfg = load_pipeline_config(run / "config.yaml")
    est = PoseEstimator.from_run(run, device="cpu", seed=cfg.seed, size_quantile=cfg.evaluate.size_quantile,
                                 detected_mask_min_height=min_height, detected_mask_erosion=erosion)
    return evaluate_split(est, run / "data" / split, out, masks="predicted",
                          symmetric=symmetric_categories(cfg, est.categories),
                          oracle=False, plots=False)


def _fmt(v: float | None) -> str:
    return "–" if v is None else f"{v:.1f}"  # None: a category without instances in the split


def report(rows: list[tuple[float, int, dict]]) -> str:
    cats = list(rows[0][2]["per_class"]) if rows else []
    lines = [f"Detected-mask pose, legacy IoU; {machine_line()}.", "",
             "| min height (m) | erosion (px) | " + " | ".join(HEADLINE) + " | " + " | ".join(cats) + " |",
             "|---:|---:|" + "---:|" * (len(HEADLINE) + len(cats))]
    for h, e, m in rows:
        mean, pc = m["mean"]["legacy"], m["per_class"]
        lines.append(f"| {h:g} | {e} | " + " | ".join(_fmt(mean[k]) for k in HEADLINE) + " | "
                     + " | ".join(_fmt(pc[c]["legacy"]["10deg5cm"]) for c in cats) + " |")
    return "\n".join(lines) + "\n\n(per category: 10deg5cm)"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--run", type=Path, required=True)
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--settings", default="0.004:1,0.004:0,0.004:2")
    ap.add_argument("--split", default="val")
    ap.add_argument("--threads", type=int, default=2)
    a = ap.parse_args(argv)
    torch.set_num_threads(a.threads)
    for need in ("segment/model.pt", "registration/model.pt", "config.yaml", f"data/{a.split}/dataset.json"):
        if not (a.run / need).is_file():
            print(f"error: {a.run / need}: missing (a trained run with a segmenter is needed)", file=sys.stderr)
            return 2
    rows = []
    for h, e in parse_settings(a.settings):
        m = evaluate_setting(a.run, a.split, setting_dir(a.out, h, e), h, e)
        rows.append((h, e, m))
        print(f"done: min height {h:g} m, erosion {e} px", flush=True)
    print(report(rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())
