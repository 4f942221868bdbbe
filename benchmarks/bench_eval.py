"""Speed of the NOCS-protocol evaluation at CAMERA25 scale (25,000 frames x 5 instances).

    .venv/bin/python benchmarks/bench_eval.py [--frames 25000] [--instances 5] [--runs 3] [--write-readme]

Generates seeded synthetic predictions (noisy detections, misses, false positives, a few
NaN poses), writes predictions.jsonl, and times reading + validating it and computing
both IoU conventions (median of --runs). --write-readme puts the figure between the
<!-- bench:eval --> and <!-- /bench:eval --> markers of README.md.
"""
from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.readme import machine_line, replace_block  # noqa: E402
from drpose.eval.predictions import read_predictions, synthetic_predictions, write_predictions  # noqa: E402
from drpose.eval.protocol import compute_metrics  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=25_000)
    ap.add_argument("--instances", type=int, default=5)
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--write-readme", action="store_true")
    args = ap.parse_args(argv)

    t0 = time.perf_counter()
    recs = synthetic_predictions(args.frames, args.instances, seed=args.seed, nan_prob=0.01)
    t_gen = time.perf_counter() - t0
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "predictions.jsonl"
        write_predictions(path, recs)
        size_mb = path.stat().st_size / 2**20
        reads, computes, totals, cpus = [], [], [], []
        for _ in range(args.runs):
            c0, t0 = time.process_time(), time.perf_counter()
            preds = read_predictions(path, num_categories=6)
            t1 = time.perf_counter()
            res = compute_metrics(preds)
            t2 = time.perf_counter()
            reads.append(t1 - t0)
            computes.append(t2 - t1)
            totals.append(t2 - t0)
            cpus.append(time.process_time() - c0)
    m = res.to_dict()
    n_pred = int(res.n_pred.sum())
    med = statistics.median
    line = (f"Evaluation of {args.frames:,} frames x {args.instances} GT instances ({n_pred:,} predictions, "
            f"legacy + correct IoU, 101 IoU x 87 pose thresholds): **{med(totals):.1f} s** median of {args.runs} "
            f"(read+validate {med(reads):.1f} s, metrics {med(computes):.1f} s; process CPU {med(cpus):.1f} s) "
            f"on {machine_line()}.")
    print(f"generated {args.frames} frames in {t_gen:.1f} s; predictions.jsonl {size_mb:.0f} MiB")
    print(line)
    print(json.dumps({"total_s": totals, "cpu_s": cpus, "read_s": reads, "metrics_s": computes,
                      "mean_legacy": m["mean"]["legacy"], "mean_correct": m["mean"]["correct"]}, indent=1))
    if args.write_readme:
        readme = Path(__file__).resolve().parents[1] / "README.md"
        replace_block(readme, "bench:eval", line)
        print(f"updated {readme}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
