"""Render + write throughput of drpose-data, with a per-step breakdown and a memory soak.

    .venv/bin/python benchmarks/bench_render.py [--frames 96] [--soak 1000] [--write-readme]

Prints medians and writes them between <!-- bench:render --> markers in README.md.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.readme import machine_line, replace_block  # noqa: E402
from datagen.config import DataConfig  # noqa: E402
from datagen.generate import FrameRenderer, prepare_models, render_split  # noqa: E402


def bench_config(frames: int, platform_name: str) -> DataConfig:
    return DataConfig.model_validate({
        "seed": 7,
        "frames": {"train": frames},
        "frames_per_shard": 12,
        "categories": [{"name": c, "symmetry": "y" if c in ("bottle", "bowl", "can") else "none", "models": 6}
                       for c in ("bottle", "bowl", "camera", "can", "laptop", "mug")],
        "scene": {"objects": [5, 5], "distractors": [0, 0]},
        "render": {"platform": platform_name},
        "meshes": {"val_fraction": 0.0},
    })


def rss_mb() -> float:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20


def per_step(cfg: DataConfig, frames: int) -> dict:
    """Median per-frame seconds of each step, one process."""
    models, _ = prepare_models(cfg, "train", log=lambda m: None)
    r = FrameRenderer(cfg, "train", models)
    steps: dict[str, list[float]] = {}
    with tempfile.TemporaryDirectory() as tmp:
        r.frame(0)  # warm-up: mesh upload, shader compile
        for i in range(1, frames + 1):
            r.timings = {}
            rec, used = r.frame(i)
            t0 = time.perf_counter()
            from datagen.shards import write_shard
            write_shard(Path(tmp) / "s.h5", [rec], {k: {"points": r.models[k].points, "category": "x",
                                                        "source": "x"} for k in used}, {"K": r.K})
            r.timings["write"] = time.perf_counter() - t0
            for k, v in r.timings.items():
                steps.setdefault(k, []).append(v)
    r.close()
    return {k: statistics.median(v) for k, v in steps.items()}


def soak(cfg: DataConfig, frames: int) -> dict:
    """RSS of one rendering process after warm-up and after ``frames`` frames."""
    models, _ = prepare_models(cfg, "train", log=lambda m: None)
    r = FrameRenderer(cfg, "train", models)
    for i in range(20):
        r.frame(i)
    start = rss_mb()
    for i in range(20, frames):
        r.frame(i)
    end = rss_mb()
    r.close()
    return {"frames": frames, "rss_after_warmup_mb": start, "rss_end_mb": end, "growth_mb": end - start}


def wall_time(cfg: DataConfig, workers: int) -> float:
    """Seconds for ``render_split`` of the config's train frames (start-up included)."""
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        render_split(cfg, Path(tmp) / "ds", "train", workers=workers, progress=False, log=lambda m: None)
        return time.perf_counter() - t0


def throughput(cfg: DataConfig, workers: int, repeats: int) -> tuple[float, float]:
    """(frames/s including worker start-up, steady-state frames/s).

    Steady state = the extra frames of a run of N frames over a run of N/3, per extra second:
    it removes the fixed cost of spawning workers and building their renderers.
    """
    n = cfg.frames["train"]
    short = cfg.model_copy(deep=True)
    short.frames = {"train": max(cfg.frames_per_shard * workers, n // 3)}
    full, steady = [], []
    for _ in range(repeats):
        t_full, t_short = wall_time(cfg, workers), wall_time(short, workers)
        full.append(n / t_full)
        steady.append((n - short.frames["train"]) / max(t_full - t_short, 1e-9))
    return statistics.median(full), statistics.median(steady)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", type=int, default=96)
    ap.add_argument("--steps-frames", type=int, default=40)
    ap.add_argument("--soak", type=int, default=1000)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--workers", default="1,2")
    ap.add_argument("--platform", default="egl")
    ap.add_argument("--write-readme", action="store_true")
    ap.add_argument("--json", type=Path)
    a = ap.parse_args()
    cfg = bench_config(a.frames, a.platform)
    res = {"machine": machine_line(), "platform": a.platform, "resolution": "640x480", "objects": 5}
    res["steps_ms"] = {k: 1000 * v for k, v in per_step(cfg, a.steps_frames).items()}
    res["fps"], res["fps_steady"] = {}, {}
    for w in a.workers.split(","):
        res["fps"][int(w)], res["fps_steady"][int(w)] = throughput(cfg, int(w), a.repeats)
    if a.soak:
        res["soak"] = soak(cfg, a.soak)
    print(json.dumps(res, indent=2))
    lines = [
        f"Render + write, 640×480, 5 objects, `{a.platform}`, {res['machine']}; medians of {a.repeats} runs "
        f"of {a.frames} frames (`benchmarks/bench_render.py`):",
        "",
        "| workers | frames/s (whole run) | frames/s (steady state) |",
        "|---|---|---|",
        *[f"| {w} | {fps:.1f} | {res['fps_steady'][w]:.1f} |" for w, fps in res["fps"].items()],
        "",
        "Steady state excludes the fixed start-up (spawning workers, building renderers): it is the",
        f"rate of the extra frames of a {a.frames}-frame run over a {a.frames // 3}-frame run.",
        "",
        "Per-frame step medians (one process): "
        + ", ".join(f"{k} {v:.1f} ms" for k, v in res["steps_ms"].items()) + ".",
    ]
    if a.soak:
        s = res["soak"]
        lines.append(f"Memory soak: one worker's RSS grew {s['growth_mb']:.1f} MB over {s['frames']} frames "
                     f"({s['rss_after_warmup_mb']:.0f} → {s['rss_end_mb']:.0f} MB).")
    if a.json:
        a.json.write_text(json.dumps(res, indent=2))
    if a.write_readme:
        replace_block(Path(__file__).resolve().parents[1] / "README.md", "bench:render", "\n".join(lines))


if __name__ == "__main__":
    main()
