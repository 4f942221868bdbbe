"""One run's networks scored on another run's rendered split (docs/status.md, "Training targets").

    .venv/bin/python benchmarks/bench_cross_eval.py --nets runs/before/small --data runs/s24/small \
        --out runs/cross/before-on-s24 [--split val] [--threads 2] [KEY=VALUE ...]

Two runs whose data differ in one generator change (say, the procedural cameras) each score
on their own val split; which of the two differences, the training data or the val shapes,
moves the accuracy is told apart only by scoring each run's networks on the other's split.
This builds ``OUT`` as a run folder of links (``data`` to ``--data``'s; ``prior``,
``completion``, ``deformation``, ``registration``, ``segment`` when present and
``inference.json`` to ``--nets``'s) and runs the ``evaluate`` stage's body there
(pipelines/stages/evaluate.py, unchanged) with ``--nets``'s config and GT masks
(``evaluate.masks=gt`` unless overridden). ``OUT/evaluate`` gets the stage's files
(``predictions.jsonl``, ``metrics.json``, ``report.md``); the headline rows, the legacy
10°5cm per category, the camera rotation errors split by lens visibility
(benchmarks/bench_targets.py) and the machine line are printed. An ``OUT/evaluate`` that has
its ``metrics.json`` is not evaluated again, only reported. The two runs are meant to share
their categories and camera; the figures are only comparable when they do.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import torch  # noqa: E402

from benchmarks.readme import machine_line  # noqa: E402

LINKED = ("prior", "completion", "deformation", "registration", "segment", "inference.json")


def link_run(nets: Path, data: Path, out: Path) -> None:
    """``out/data`` -> ``data/data``; each of :data:`LINKED` present in ``nets`` -> there."""
    out.mkdir(parents=True, exist_ok=True)
    pairs = [("data", data / "data")] + [(n, nets / n) for n in LINKED if (nets / n).exists()]
    for name, target in pairs:
        link = out / name
        if link.is_symlink() or link.exists():
            if link.is_symlink() and Path(os.readlink(link)) == target.resolve():
                continue
            sys.exit(f"{link}: exists and is not a link to {target}; use a fresh --out")
        link.symlink_to(target.resolve(), target_is_directory=target.is_dir())


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--nets", required=True, type=Path, help="the run whose networks are scored")
    ap.add_argument("--data", required=True, type=Path, help="the run whose rendered split they are scored on")
    ap.add_argument("--out", required=True, type=Path)
    ap.add_argument("--split", default="val")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--device", default="cpu", help="cpu | cuda[:N]")
    ap.add_argument("overrides", nargs="*", help="KEY=VALUE overrides of --nets's config.yaml")
    args = ap.parse_args(argv)

    from pipelines.config import load_pipeline_config
    from pipelines.runner import JsonlLogger, StageContext
    from pipelines.stages import evaluate

    for what, run in (("--nets", args.nets), ("--data", args.data)):
        if not (run / "config.yaml").is_file():
            sys.exit(f"{what} {run}: not a run folder (no config.yaml)")
    overrides = [f"evaluate.split={args.split}", *args.overrides]
    if not any(o.startswith("evaluate.masks=") for o in overrides):
        overrides.append("evaluate.masks=gt")
    cfg = load_pipeline_config(args.nets / "config.yaml", overrides)
    link_run(args.nets, args.data, args.out)
    stage_dir = args.out / "evaluate"
    stage_dir.mkdir(parents=True, exist_ok=True)
    torch.set_num_threads(args.threads)
    print(machine_line())
    print(f"networks of {args.nets}, split '{args.split}' of {args.data}")
    if not (stage_dir / "metrics.json").is_file():
        log = JsonlLogger(stage_dir / "log.jsonl", stage="evaluate")
        ctx = StageContext(stage="evaluate", run_dir=args.out, stage_dir=stage_dir, cfg=cfg,
                           device=torch.device(args.device), log=log, inputs={})
        evaluate.run(ctx, progress=False)
    report(stage_dir)
    return 0


def report(eval_dir: Path) -> None:
    """Print an evaluate folder's mean rows, legacy 10°5cm per category and camera lens split."""
    from benchmarks.bench_targets import camera_errors, category_scores

    metrics = json.loads((eval_dir / "metrics.json").read_text())
    for conv in ("legacy", "correct"):
        row = metrics["mean"][conv]
        print(f"{conv:>8}: " + "  ".join(f"{k} {v:.1f}" for k, v in row.items() if v is not None))
    print("legacy 10deg5cm: " + ", ".join(f"{c} {v['10deg5cm']:.1f}" for c, v in category_scores(eval_dir).items()))
    lens = camera_errors(eval_dir)
    print("camera, lens facing / away: " + " / ".join(
        f"n {v['n']}, median {v['median_deg']:.1f} deg, within 10 deg {v['within_10deg']:.1f} %"
        for k, v in lens.items() if k in ("lens_facing", "lens_away")))
    print(f"files: {eval_dir}")


if __name__ == "__main__":
    raise SystemExit(main())
