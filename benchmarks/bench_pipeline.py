"""Training pipeline end to end: wall time per stage, accuracy on held-out instances, ablations.

    .venv/bin/python benchmarks/bench_pipeline.py [--configs ci,small] [--runs-root runs/bench]
        [--no-ablate] [--no-run] [--max-minutes M] [--dry-run] [--write-readme] [--note TEXT]

For each config (``configs/<name>.yaml``) it runs ``drpose-pipeline all`` (a fresh process; a
finished run is reused, a partial one resumes) and, unless ``--no-ablate``, ``drpose-pipeline
ablate``. It reports the wall time of every stage (from the stages' DONE markers), the
10deg5cm / 5deg2cm / 3D50 / 3D75 accuracies under both IoU conventions on the ``val`` split (mesh
instances never seen in training) with GT masks and, where the run has a segmenter, with its
detected masks; the GT-NOCS oracle (the same pose fitting fed ground-truth coordinates: ~100
means the fitting is right), the mean Chamfer distance, and the ablation table.

``small`` takes 1.5 to 3 h on 2 CPU cores (per machine: docs/status.md). ``--max-minutes``
stops a config after that long (the run resumes next time); ``--no-ablate`` reports the last
study of ``runs/<name>-ablate`` if there is one, naming the rows the current config would
re-train; ``--no-run`` runs nothing and reports the runs as they are (with the wall clock of
a run's last timed ``all``, kept in ``<run>/logs/bench_all.json``, while no stage has finished
since). ``--dry-run`` runs
``ci`` and only the first stage of the others, and writes nothing to the README. ``--write-readme`` puts the result between the ``<!-- bench:pipeline -->``
markers of README.md and copies each non-``ci`` run's evaluation (predictions and metrics, GT-
and detected-mask) to ``benchmarks/results/<name>/`` (:func:`publish_results`).
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Optional

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchmarks.readme import machine_line, replace_block  # noqa: E402
from pipelines.config import load_pipeline_config  # noqa: E402
from pipelines.runner import STAGES, read_marker, stage_status  # noqa: E402

HEADLINE = ("10deg5cm", "5deg2cm", "3D50", "3D75")
PER_CLASS = ("10deg5cm", "5deg2cm", "3D50")
GZIP_OVER = 5 * 2**20  # committed result files larger than this are gzipped


def _cli() -> list[str]:
    script = Path(sys.executable).parent / "drpose-pipeline"
    return [str(script)] if script.exists() else [sys.executable, "-m", "pipelines.cli"]


def _invoke(args: list[str], deadline: Optional[float]) -> tuple[int, float, bool]:
    """Run the CLI; returns (exit code, seconds, timed out). A timed-out run is killed and resumes later."""
    t0 = time.perf_counter()
    timeout = None if deadline is None else max(deadline - time.perf_counter(), 1.0)
    print("$ drpose-pipeline " + " ".join(args), flush=True)
    try:
        rc = subprocess.run(_cli() + args, cwd=ROOT, timeout=timeout, env=dict(os.environ)).returncode
        return rc, time.perf_counter() - t0, False
    except subprocess.TimeoutExpired:
        return -1, time.perf_counter() - t0, True


def _json(path: Path) -> Optional[dict]:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


WALL_FILE = "logs/bench_all.json"  # a run's last timed `all`: the wall clock a later --no-run reports


def record_wall(run_dir: Path, rc: int, secs: float, timed_out: bool, parallel: int) -> None:
    """Keep a timed ``all``'s wall clock in ``run_dir/`` :data:`WALL_FILE`."""
    from drpose.utils.io import write_json_atomic

    write_json_atomic(run_dir / WALL_FILE, {"wall_s": round(secs, 1), "parallel": parallel, "exit_code": rc,
                                            "timed_out": timed_out,
                                            "finished_at": datetime.now(timezone.utc).isoformat(timespec="seconds")})


def done_stamps(run_dir: Path) -> dict[str, Optional[str]]:
    """Each stage's DONE.json ``finished_at`` (None: not done): an ``all`` that runs a stage changes them."""
    return {s: (read_marker(run_dir / s / "DONE.json") or {}).get("finished_at") for s in STAGES}


def recorded_wall(run_dir: Path) -> Optional[dict[str, Any]]:
    """The last timed ``all`` of ``run_dir`` (:func:`record_wall`) when it ran every stage to the
    end and no stage has finished since (else the run is no longer the one timed); None otherwise."""
    rec = _json(run_dir / WALL_FILE)
    if not rec or rec.get("exit_code") != 0 or rec.get("timed_out"):
        return None
    end = datetime.fromisoformat(rec["finished_at"])
    for s in STAGES:
        m = read_marker(run_dir / s / "DONE.json")
        if m is None or datetime.fromisoformat(m["finished_at"]) > end:
            return None
    return rec


def run_config(name: str, runs_root: Path, *, ablate: bool, max_minutes: Optional[float], dry_run: bool,
               workers: int, run: bool = True, parallel: int = 1) -> dict[str, Any]:
    """Run (or resume) one config and collect its figures; ``run=False`` only collects them."""
    cfg_path = ROOT / "configs" / f"{name}.yaml"
    cfg = load_pipeline_config(cfg_path)
    run_dir = runs_root / cfg.name
    deadline = None if max_minutes is None else time.perf_counter() + 60 * max_minutes
    first_only = dry_run and name != "ci"
    common = ["--config", str(cfg_path), "--runs-root", str(runs_root), "--no-progress"]
    if not run:
        rc, secs, timed_out = 0, 0.0, False
        rec = recorded_wall(run_dir)  # the run's own timed `all`, if it is still the run timed
        if rec is not None:
            secs, parallel = rec["wall_s"], rec.get("parallel", 1)
    elif first_only:
        rc, secs, timed_out = _invoke(["data", *common, "-j", str(workers)], deadline)
    else:
        before = done_stamps(run_dir)
        rc, secs, timed_out = _invoke(["all", *common, "-j", str(workers), "--parallel", str(parallel)], deadline)
        if rc != 0 or timed_out or done_stamps(run_dir) != before:  # an `all` with nothing to do keeps the last record
            record_wall(run_dir, rc, secs, timed_out, parallel)
        elif (rec := recorded_wall(run_dir)) is not None:
            secs, parallel = rec["wall_s"], rec.get("parallel", 1)
    out: dict[str, Any] = {"config": name, "run_dir": str(run_dir), "exit_code": rc, "wall_s": secs, "parallel": parallel,
                           "timed_out": timed_out, "status": stage_status(run_dir, cfg)}
    done = {s: read_marker(run_dir / s / "DONE.json") or {} for s in STAGES}
    # every invocation of a stage that was killed (deadline) and resumed counts
    out["stage_s"] = {s: d.get("seconds_total", d.get("seconds")) for s, d in done.items()}
    out["stage_threads"] = {s: d.get("threads") for s, d in done.items()}
    # a stage that took its network from an earlier run of it (segment, when only its classifier
    # changed) timed only the rest
    out["stage_reused"] = [s for s, d in done.items() if (d.get("summary") or {}).get("network_reused")]
    out.update(accuracy(run_dir / "evaluate"))
    abl = runs_root / f"{cfg.name}-ablate"
    if ablate and run and not first_only and rc == 0:
        arc, asecs, atimed = _invoke(["ablate", "--config", str(cfg_path), "--runs-root", str(runs_root),
                                      "--no-progress", "-j", str(workers)], deadline)
        out["ablation_wall_s"], out["ablation_timed_out"] = asecs, atimed
        out["ablation_train_s"] = ablation_seconds(abl)
        if arc == 0:
            out["ablation_md"] = (abl / "ablation.md").read_text()
    elif not ablate and (abl / "ablation.md").is_file():  # report the last study, saying if it is out of date
        out["ablation_train_s"] = ablation_seconds(abl)
        out["ablation_md"] = (abl / "ablation.md").read_text()
        out["ablation_stale"] = stale_ablation_rows(cfg, runs_root)
    return out


def _means(m: dict[str, Any]) -> dict[str, dict[str, float]]:
    return {conv: {k: m["mean"][conv][k] for k in HEADLINE} for conv in m["iou_conventions"]}


def _per_class(m: dict[str, Any]) -> dict[str, dict[str, dict[str, float]]]:
    return {c: {conv: {k: v[conv][k] for k in PER_CLASS} for conv in v} for c, v in (m.get("per_class") or {}).items()}


def accuracy(eval_dir: Path) -> dict[str, Any]:
    """The figures of an evaluate folder: ``metrics`` / ``per_class`` with GT masks, and with
    detected masks (``metrics_detected``, ``per_class_detected``, ``mask_ap``) when the stage ran
    with ``evaluate.masks: predicted`` (its top level is then the detected-mask evaluation and
    ``gt_masks/metrics.json`` the GT-mask one); the GT-NOCS ``oracle``, the GT-instance
    ``chamfer_mean``. {} without a metrics.json."""
    from pipelines.stages.evaluate import gt_mask_dir

    m = _json(eval_dir / "metrics.json")
    if m is None:
        return {}
    gdir = gt_mask_dir(eval_dir)
    gm = m if gdir == eval_dir else _json(gdir / "metrics.json")
    if gm is None or ("gt_masks" in m and gm is m):
        raise FileNotFoundError(f"{gdir / 'metrics.json'}: missing or unreadable beside a detected-mask evaluation")
    out: dict[str, Any] = {
        "metrics": _means(gm), "per_class": _per_class(gm),
        "oracle": {conv: {k: v[k] for k in HEADLINE} for conv, v in ((m.get("oracle") or {}).get("mean") or {}).items()},
        "chamfer_mean": (m.get("chamfer") or {}).get("mean"),
        "instances": (gm.get("estimator") or {}).get("instances")}
    if gm is not m:
        out["metrics_detected"], out["per_class_detected"] = _means(m), _per_class(m)
        seg = m.get("segmentation") or {}
        out["mask_ap"] = {k: seg.get(k) for k in ("AP", "AP50", "AP75")}
    return out


def publish_results(run_dir: Path, dest: Path) -> list[Path]:
    """Copy the evaluation's predictions and metrics (and, with detected masks, the COCO
    detections and GT it scored) to ``dest``, so the README's accuracy can be re-scored by any
    NOCS-protocol evaluator without re-training. Files over 5 MB are gzipped (``.gz``; the plain
    twin is removed, and the other way round); a listed file the evaluation no longer has is
    removed from ``dest`` (a GT-mask evaluation leaves no detections of an earlier one). Returns
    the written paths."""
    import gzip

    ev = run_dir / "evaluate"
    names = ["predictions.jsonl", "metrics.json", "report.md", "detections.json", "gt_instances.json",
             "gt_masks/predictions.jsonl", "gt_masks/metrics.json", "gt_masks/report.md"]
    written = []
    for name in names:
        src, target = ev / name, dest / name
        if not src.is_file():
            target.unlink(missing_ok=True)
            target.with_name(target.name + ".gz").unlink(missing_ok=True)
            continue
        data = src.read_bytes()
        target.parent.mkdir(parents=True, exist_ok=True)
        gz = len(data) > GZIP_OVER
        path, other = (target.with_name(target.name + ".gz"), target) if gz else (target, target.with_name(target.name + ".gz"))
        tmp = path.with_name(path.name + ".tmp")
        tmp.write_bytes(gzip.compress(data, mtime=0) if gz else data)
        tmp.replace(path)
        other.unlink(missing_ok=True)
        written.append(path)
    return written


def stale_ablation_rows(cfg: Any, runs_root: Path) -> dict[str, str]:
    """Rows of ``cfg``'s study under ``runs_root`` that the current ``cfg`` would train: 'stale'
    (a stage the row runs, :func:`pipelines.ablate.study_stages`, done under other inputs) or
    'missing' (such a stage not run, or not to its end: e.g. a seed the study was stopped in). A row
    scored with GT masks does not go stale when only the segmenter changed."""
    from pipelines import ablate

    out: dict[str, str] = {}
    for seed in ablate.study_seeds(cfg):
        tag = "" if seed == cfg.seed else f" (seed {seed})"
        for r in ablate.study_rows(cfg, runs_root, seed=seed):
            status = stage_status(r.run_dir, r.cfg) if r.run_dir.is_dir() else {}
            own = [status.get(s, "missing") for s in ablate.study_stages(r.cfg)]
            if any(st != "done" for st in own):
                out[r.name + tag] = "stale" if "stale" in own else "missing"  # missing or partly run
    return out


def ablation_seconds(abl_dir: Path) -> float:
    """Seconds the ablation's own stages took (DONE markers of real, not linked, stage folders),
    so a re-run that only collects results still reports what the study cost."""
    total = 0.0
    rows = sorted(p for p in abl_dir.iterdir() if p.is_dir()) if abl_dir.is_dir() else []
    # another seed's rows live one level down (<name>-ablate/seed<s>/<row>/)
    rows = [r for p in rows for r in ([p] if (p / "data").exists() else sorted(q for q in p.iterdir() if q.is_dir()))]
    for run in rows:
        for s in STAGES:
            d = run / s
            if d.is_dir() and not d.is_symlink():
                m = read_marker(d / "DONE.json") or {}
                total += float(m.get("seconds_total", m.get("seconds")) or 0.0)
    return total


def _fmt(v: Any, nd: int = 1) -> str:
    return "n/a" if v is None else f"{v:.{nd}f}"


def render(results: list[dict[str, Any]], note: str = "") -> str:
    lines = [f"Machine: {machine_line()}; these figures compare only with figures from the same CPU model."
             + (f" {note}" if note else ""), ""]
    names = [r["config"] for r in results]
    lines += ["| stage | " + " | ".join(f"`{n}` (s)" for n in names) + " |", "|---|" + "---:|" * len(names)]
    for s in STAGES:
        lines.append(f"| {s} | " + " | ".join(_fmt(r["stage_s"].get(s)) + (" (network reused, not timed)" if s in
                                                  r.get("stage_reused", ()) else "") for r in results) + " |")
    def total(r: dict[str, Any]) -> str:
        vals = [v for v in r["stage_s"].values() if v is not None]
        done = len(vals) == len(STAGES)
        return _fmt(sum(vals)) + ("" if done else f" ({len(vals)} of {len(STAGES)} stages"
                                  + (", stopped by --max-minutes" if r["timed_out"] else "") + ")")

    lines.append("| **total** | " + " | ".join(total(r) for r in results) + " |")
    # stages side by side (all --parallel) end sooner than their sum; only a timed invocation knows it
    lines.append("| wall clock of this `all` | " + " | ".join(
        _fmt(r["wall_s"]) + (f" (`--parallel {r['parallel']}`)" if r.get("parallel", 1) > 1 else "")
        if r.get("wall_s") and not r["timed_out"] else "n/a" for r in results) + " |")
    lines.append("| torch threads | " + " | ".join(
        "/".join(sorted({str(t) for t in r.get("stage_threads", {}).values() if t is not None})) or "n/a"
        for r in results) + " |")
    lines += ["", "Accuracy on the `val` split (held-out mesh instances), percent; `gt`: ground-truth masks at "
              "score 1, `detected`: the run's own segmenter (masks, categories, scores):", "",
              "| config | masks | convention | " + " | ".join(HEADLINE) + " | oracle 10deg5cm | CD mean (×10⁻³) |",
              "|---|---|---|" + "---:|" * (len(HEADLINE) + 2)]
    for r in results:
        for label, key in (("gt", "metrics"), ("detected", "metrics_detected")):
            for conv, vals in (r.get(key) or {}).items():
                orc = (r.get("oracle") or {}).get(conv, {}).get("10deg5cm") if label == "gt" else None
                cd = r.get("chamfer_mean") if label == "gt" else None
                lines.append(f"| `{r['config']}` | {label} | {conv} | " + " | ".join(_fmt(vals[k]) for k in HEADLINE)
                             + f" | {_fmt(orc)} | {_fmt(cd, 2)} |")
    for r in results:
        per = r.get("per_class") or {}
        if per and r["config"] != "ci":
            lines += ["", f"`{r['config']}` per category (legacy IoU), 10deg5cm / 5deg2cm / 3D50:", "",
                      "| masks | " + " | ".join(per) + " |", "|---|" + "---:|" * len(per)]
            for label, key in (("gt", "per_class"), ("detected", "per_class_detected")):
                pc = r.get(key) or {}
                if pc:
                    lines.append(f"| {label} | " + " | ".join(
                        " / ".join(_fmt(pc[c]["legacy"][k]) for k in PER_CLASS) if c in pc else "n/a" for c in per)
                        + " |")
        ap = r.get("mask_ap")
        if ap and r["config"] != "ci":
            lines += ["", f"`{r['config']}` detected masks: COCO mask AP {_fmt(ap['AP'])}, AP50 {_fmt(ap['AP50'])}, "
                      f"AP75 {_fmt(ap['AP75'])} (the evaluate stage's `detections.json` against `gt_instances.json`)."]
        if r.get("published"):
            which = ("`predictions.jsonl`: detected masks; `gt_masks/predictions.jsonl`: GT masks"
                     if r.get("metrics_detected") else "`predictions.jsonl`: GT masks")
            lines += ["", f"`{r['config']}`'s predictions and metrics behind these figures are committed in "
                      f"`{r['published']}` ({which}), for re-scoring with any NOCS-protocol evaluator."]
    for r in results:
        if r.get("ablation_md") and r["config"] != "ci":  # ci's ablation only shows that the variants run
            body = r["ablation_md"].split("\n", 2)[-1].replace("## ", "#### ")
            cost = _fmt(r.get("ablation_train_s") or r.get("ablation_wall_s"), 0)
            rows = r.get("ablation_stale") or {}
            stale = [n for n, st in rows.items() if st == "stale"]
            missing = [n for n, st in rows.items() if st == "missing"]
            when = (f" — **not re-run with the current config** (stale rows: {', '.join(stale)}); the rows were "
                    "trained on an earlier `configs/" + r["config"] + ".yaml` or base run, all on the same recipe"
                    if stale else "")
            when += (f"{';' if stale else ' —'} **rows the config asks for and the study has not run**: "
                     f"{', '.join(missing)}" if missing else "")
            lines += ["", f"Ablations of `{r['config']}` (training and evaluation {cost} s){when}:", "",
                      body.strip()]
    lines += ["", "`ci` only shows that every stage runs (a few steps each); `small` trains for real. "
              "Written by `benchmarks/bench_pipeline.py`."]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--configs", default="ci,small", help="comma-separated configs/<name>.yaml")
    ap.add_argument("--runs-root", type=Path, default=ROOT / "runs" / "bench")
    ap.add_argument("--no-ablate", action="store_true")
    ap.add_argument("--no-run", action="store_true",
                    help="only collect the figures of the runs as they are (e.g. a stage run with overrides)")
    ap.add_argument("--max-minutes", type=float, default=None, help="per config; the run resumes next time")
    ap.add_argument("--dry-run", action="store_true", help="ci fully, only the first stage of the others")
    ap.add_argument("--workers", type=int, default=2, help="rendering processes")
    ap.add_argument("--parallel", type=int, default=1,
                    help="all --parallel N: segment, completion, deformation N at a time (docs/pipeline.md)")
    ap.add_argument("--write-readme", action="store_true")
    ap.add_argument("--note", default="", help="conditions of the measurement, printed after the machine line")
    args = ap.parse_args(argv)

    results = [run_config(n.strip(), args.runs_root, ablate=not args.no_ablate, max_minutes=args.max_minutes,
                          dry_run=args.dry_run, workers=args.workers, run=not args.no_run, parallel=args.parallel)
               for n in args.configs.split(",") if n.strip()]
    if args.write_readme and not args.dry_run:
        for r in results:
            if r["config"] != "ci" and r.get("metrics"):
                dest = ROOT / "benchmarks" / "results" / r["config"]
                for path in publish_results(Path(r["run_dir"]), dest):
                    print(f"wrote {path}")
                r["published"] = str(dest.relative_to(ROOT)) + "/"
    text = render(results, args.note)
    print(text)
    print(json.dumps([{k: v for k, v in r.items() if k != "ablation_md"} for r in results], indent=1))
    bad = [r["config"] for r in results if r["exit_code"] not in (0,) and not r["timed_out"]]
    if args.write_readme and not args.dry_run:
        readme = ROOT / "README.md"
        replace_block(readme, "bench:pipeline", text)
        print(f"updated {readme}")
    return 1 if bad else 0


if __name__ == "__main__":
    raise SystemExit(main())
