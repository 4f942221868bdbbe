"""Does the deformation net learn an instance's shape with more training shapes and steps?
(issue 15, item 2; docs/status.md, "Known gaps", the deformation bullet).

    .venv/bin/python benchmarks/bench_deformation.py --config CFG --runs-root ROOT \
        --inputs-from runs/s24/small --out DIR [--threads 2] [--device cpu] [KEY=VALUE ...]

Trains the ``deformation`` stage's body (pipelines/stages/deformation.py, unchanged) on the data
of ``ROOT/<name>/data`` (render it first with ``drpose-pipeline data -c CFG --runs-root ROOT``),
with the frozen prior and completion folders of another, finished run (``--inputs-from``), so
that the training shapes can be varied (``data.categories[*].models``) without training a prior
and a completion net for each. The stage's ``chamfer.md`` and ``metrics.json`` (deformed vs
undeformed prior, training subset and val, per category) land in ``DIR``, with its
``curves.png`` and ``log.jsonl``; this script prints their mean rows and the machine line.

The priors are the other run's, so the "prior" column is that run's category prior scored on
this data's instances: the comparison deformed vs undeformed is over the same instances.
``KEY=VALUE`` overrides the config (e.g. ``deformation.train.steps=1200``,
``deformation.completion_categories=[]`` to train without the completion feed; ``--inputs-from``
then needs no completion stage).

``--instance-frame`` asks whether the posed input is what the net cannot get past. It turns the
instance points (after the completion feed) with the ground-truth rotation before the net sees
them, in training and in every report: ``camera`` leaves them as the stage has them; ``upright``
turns each instance's centred points so that its up axis (R's second column) is +y, leaving the
yaw unknown, as a table-plane estimate could at inference; ``object`` maps them into the object's
frame, (p - t) R (metres, NOCS axes). The last two are oracles: they bound what a frame estimate
could give, they are not a method.
"""
from __future__ import annotations

import argparse
import json
import shutil
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import torch  # noqa: E402

from benchmarks.readme import machine_line  # noqa: E402


FRAMES = ("camera", "upright", "object")


def framed_points(points: "torch.Tensor", R: "torch.Tensor", t: "torch.Tensor", frame: str) -> "torch.Tensor":
    """points (B, N, 3) camera-frame metres of instances posed by R (B, 3, 3), t (B, 3) ->
    the same points in ``frame`` (:data:`FRAMES`; see the module docstring), (B, N, 3)."""
    from drpose.geometry import rotation_to_y

    R, t = R.to(points.dtype), t.to(points.dtype)
    if frame == "camera":
        return points
    if frame == "object":
        return (points - t[:, None]) @ R
    if frame == "upright":
        Q = rotation_to_y(R[:, :, 1])
        return (points - points.mean(dim=1, keepdim=True)) @ Q.transpose(1, 2)
    raise ValueError(f"frame must be one of {FRAMES}, got {frame!r}")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--config", required=True, type=Path)
    ap.add_argument("--runs-root", required=True, type=Path, help="its <name>/data holds the rendered splits")
    ap.add_argument("--inputs-from", required=True, type=Path, help="a run with a done prior stage (and completion, unless "
                    "deformation.completion_categories=[])")
    ap.add_argument("--out", required=True, type=Path, help="the deformation stage folder to write (resumes)")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--device", default="cpu", help="cpu | cuda[:N]")
    ap.add_argument("--instance-frame", choices=FRAMES, default="camera",
                    help="oracle frames of the instance points (ground-truth rotation; see above)")
    ap.add_argument("overrides", nargs="*", help="KEY=VALUE config overrides")
    args = ap.parse_args(argv)

    from pipelines.config import load_pipeline_config
    from pipelines.runner import DONE, JsonlLogger, StageContext, read_marker
    from pipelines.stages import deformation
    from pipelines.stages.completion import DISABLED

    cfg = load_pipeline_config(args.config, args.overrides)
    run_dir = args.runs_root / cfg.name
    if not (run_dir / "data" / "train" / "dataset.json").is_file():
        sys.exit(f"{run_dir / 'data' / 'train'}: not rendered; run: drpose-pipeline data -c {args.config} "
                 f"--runs-root {args.runs_root}")
    inputs = {"data": run_dir / "data"}
    out = args.out
    for s in ("prior", "completion"):
        d = args.inputs_from / s
        if s == "completion" and cfg.deformation.completion_categories == [] and read_marker(d / DONE) is None:
            d = out / "completion-unused"  # no feed: the stage reads a disabled completion stage's folder
            d.mkdir(parents=True, exist_ok=True)
            (d / DISABLED).write_text(json.dumps({"reason": "deformation.completion_categories=[]"}))
        elif read_marker(d / DONE) is None:
            sys.exit(f"{d}: the {s} stage is not done (no {DONE})"
                     + ("; without the completion feed (deformation.completion_categories=[]) it is not needed"
                        if s == "completion" else ""))
        inputs[s] = d
    if (out / "metrics.json").is_file():
        sys.exit(f"{out}: already finished (metrics.json); remove the folder to train again")
    resume = (out / "last.pt").is_file()
    out.mkdir(parents=True, exist_ok=True)
    shutil.copy(args.config, out / "source_config.yaml")
    (out / "config.json").write_text(json.dumps({"config": str(args.config), "overrides": args.overrides,
                                                  "instance_frame": args.instance_frame,
                                                  "inputs_from": str(args.inputs_from),
                                                  "deformation": cfg.deformation.model_dump(mode="json")}, indent=1))
    torch.set_num_threads(args.threads)
    print(machine_line())
    from pipelines.curves import LiveCurves

    log = JsonlLogger(out / "log.jsonl", stage="deformation", echo=print,
                      mirrors=[LiveCurves(out)])
    ctx = StageContext(stage="deformation", run_dir=run_dir, stage_dir=out, cfg=cfg, device=torch.device(args.device),
                       log=log, inputs=inputs, resume=resume)
    t0 = time.perf_counter()
    base = deformation.InstancePoints.forward

    def forward(self, batch):  # the stage's own feed, then the oracle frame; undone below
        return framed_points(base(self, batch), batch["R"], batch["t"], args.instance_frame)

    deformation.InstancePoints.forward = forward
    try:
        summary = deformation.run(ctx, progress=False)
    finally:
        deformation.InstancePoints.forward = base
    log.close()
    metrics = json.loads((out / "metrics.json").read_text())
    for key in ("chamfer_train", "chamfer_val"):
        e = metrics[key]
        print(f"{e['split']}: {e['instances']} of {e['available']} instances: CD deformed "
              f"{e['deformed']['mean']:.3f} prior {e['prior']['mean']:.3f} x1e-3, reduction "
              f"{e['reduction_pct']['mean']:+.1f} %")
    print(f"steps {summary.get('steps')}, {time.perf_counter() - t0:.0f} s; tables: {out / 'chamfer.md'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
