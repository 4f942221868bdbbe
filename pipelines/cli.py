"""``drpose-pipeline``: one command per pipeline stage (thin: parse, call the stage function).

Run commands (``all``, ``data``, ``prior``, ``segment``, ``completion``, ``deformation``, ``registration``,
``evaluate --config/--run``) take the run from ``--config X`` (``runs/<name>/``) or ``--run RUN``
(a run folder or a name under ``--runs-root``, using its recorded ``config.yaml``), skip what is
done, and accept ``--force STAGE`` (repeatable; ``all`` = every stage). Under torchrun the
process group is started first (docs/pipeline.md). An error of the inputs or of the disk
(read-only, full, permissions) prints one line ``error: <path>: <what>`` and exits 2.
"""
from __future__ import annotations

import os
from contextlib import contextmanager
from pathlib import Path
from typing import Any, Optional

import typer

from pipelines.ablations import ABLATION_VARIANTS

app = typer.Typer(name="drpose-pipeline", no_args_is_help=True, add_completion=False,
                  help="drpose pipeline stages.")

# Data rendering can keep the other ranks waiting at a barrier for a long time.
DIST_TIMEOUT_S = 6 * 3600.0


@app.callback()
def _main() -> None:
    """drpose pipeline stages (data, prior, segment, completion, deformation, registration, evaluate)."""


def _names(value: Optional[str]) -> Optional[list[str]]:
    """'a,b' -> ['a', 'b']; '' -> []; None -> None (use the default)."""
    if value is None:
        return None
    return [v.strip() for v in value.split(",") if v.strip()]


def _fail(msg: str, code: int = 2):
    typer.echo(f"error: {msg}", err=True)
    raise typer.Exit(code=code)


def _user_errors() -> tuple[type[BaseException], ...]:
    from pipelines.runner import user_errors

    return user_errors()


def _report(e: BaseException):
    """``error: <path>: <what>`` and exit 2 (``DRPOSE_TRACEBACK=1``: the traceback instead)."""
    from drpose.utils.errors import error_message

    if os.environ.get("DRPOSE_TRACEBACK"):
        raise e
    _fail(error_message(e))


@contextmanager
def _distributed_job(device: str):
    """Set up DDP when launched by torchrun; yields whether this is the main process.

    Input errors become one ``error:`` line (``DRPOSE_TRACEBACK=1`` shows the traceback).
    """
    from pipelines.training import cleanup_distributed, dist_info, setup_distributed

    try:
        setup_distributed(device, timeout_s=DIST_TIMEOUT_S)
        yield dist_info().is_main
    except typer.Exit:
        raise
    except _user_errors() as e:
        _report(e)
    finally:
        cleanup_distributed()


def _load_run(config: Optional[Path], run: Optional[str], runs_root: Path,
              overrides: Optional[list[str]] = None) -> tuple[Any, Path, str]:
    """(config, run dir, source name) from ``--config`` (with ``KEY=VALUE`` overrides) or
    ``--run``; validated up front."""
    from pipelines.config import config_source, load_pipeline_config
    from pipelines.runner import run_dir_for
    from pipelines.stages import validate_pipeline

    if (config is None) == (run is None):
        _fail("give exactly one of --config FILE or --run RUN")
    if overrides and config is None:
        _fail(f"{overrides[0]}: KEY=VALUE overrides go with --config; for a run's recorded config give "
              "--config RUN/config.yaml")
    if config is not None:
        cfg = load_pipeline_config(config, overrides or ())
        run_dir, source = run_dir_for(cfg, runs_root), config_source(config, overrides or ())
    else:
        run_dir = Path(run)
        if not (run_dir / "config.yaml").is_file():
            run_dir = runs_root / str(run)
        if not (run_dir / "config.yaml").is_file():
            _fail(f"{run}: not a run directory (no config.yaml there or under {runs_root}/)")
        source = str(run_dir / "config.yaml")
        cfg = load_pipeline_config(run_dir / "config.yaml")
    validate_pipeline(cfg, source)
    return cfg, run_dir, source


def _force_list(force: Optional[list[str]]) -> list[str]:
    from pipelines.runner import STAGES

    out: list[str] = []
    for f in force or []:
        out += list(STAGES) if f == "all" else [x.strip() for x in f.split(",") if x.strip()]
    return out


def _run(stages: list[str], config: Optional[Path], run: Optional[str], force: Optional[list[str]],
         runs_root: Path, workers: int, progress: bool, overrides: Optional[list[str]] = None,
         parallel: int = 1) -> None:
    """Load, start torch.distributed (torchrun), run ``stages``, report; with ``parallel`` > 1
    the stages in processes of their own (:mod:`pipelines.parallel`)."""
    from pipelines.registry import build_registry
    from pipelines.runner import STAGES, run_stages, stage_status
    try:
        cfg, run_dir, _ = _load_run(config, run, runs_root, overrides)
    except _user_errors() as e:
        _report(e)
    wanted = STAGES if stages == ["all"] else stages
    if parallel > 1:
        from pipelines.parallel import run_parallel

        main = True
        try:
            res = run_parallel(cfg, run_dir, wanted, _force_list(force), parallel=parallel, workers=workers,
                               echo=typer.echo)
        except _user_errors() as e:
            _report(e)
    else:
        with _distributed_job(cfg.device) as main:
            res = run_stages(cfg, run_dir, wanted, _force_list(force),
                             registry=build_registry(workers=workers, progress=progress),
                             echo=typer.echo if main else None)
    if main:
        status = stage_status(run_dir, cfg)
        typer.echo(f"{run_dir}: " + ", ".join(f"{s} {res[s]}" for s in res)
                   + ("" if all(status[s] == "done" for s in res) else f" (status {status})"))
        if "evaluate" in res:
            _print_headline(run_dir)


def _print_headline(run_dir: Path) -> None:
    import json

    try:
        m = json.loads((run_dir / "evaluate" / "metrics.json").read_text())
    except (OSError, ValueError):
        return
    for conv in m.get("iou_conventions", []):
        vals = "  ".join(f"{k} {'n/a' if v is None else f'{v:.1f}'}" for k, v in m["mean"][conv].items())
        typer.echo(f"{conv:>8}: {vals}")
    cd = (m.get("chamfer") or {}).get("mean")
    if cd is not None:
        typer.echo(f"  chamfer: {cd:.2f} x 1e-3 (mean over categories)")


# Options shared by the run commands.
_CONFIG = typer.Option(None, "--config", "-c", help="Pipeline YAML; the run goes to <runs-root>/<name>/.")
_RUN = typer.Option(None, "--run", help="Existing run folder (or its name under --runs-root): use its config.yaml.")
_FORCE = typer.Option(None, "--force", help="Re-run STAGE from scratch (repeatable; 'all' = every stage). "
                      "Its dependants re-run too.")
_ROOT = typer.Option(Path("runs"), "--runs-root", help="Folder holding the run directories.")
_WORKERS = typer.Option(1, "--workers", "-j", min=1, help="Rendering processes for the data stage.")
_PROGRESS = typer.Option(True, "--progress/--no-progress", help="Progress bars.")
_OVERRIDES = typer.Argument(None, metavar="KEY=VALUE", show_default=False,
                            help="Config overrides with --config, merged before validation: a dotted key and a "
                            "YAML value, e.g. registration.train.steps=2000 name=exp2 (docs/pipeline.md).")


_PARALLEL = typer.Option(1, "--parallel", min=1,
                         help="Run segment, completion and deformation up to N at a time with 1/N of the "
                         "threads, the other stages alone with all, each in a process of its own "
                         "(docs/pipeline.md, 'Stages in parallel').")


@app.command("all")
def all_stages(overrides: Optional[list[str]] = _OVERRIDES, config: Optional[Path] = _CONFIG,
               run: Optional[str] = _RUN, force: Optional[list[str]] = _FORCE, runs_root: Path = _ROOT,
               workers: int = _WORKERS, progress: bool = _PROGRESS, parallel: int = _PARALLEL) -> None:
    """Run every stage (data -> prior, segment, completion -> deformation -> registration -> evaluate); done ones are skipped."""
    _run(["all"], config, run, force, runs_root, workers, progress, overrides, parallel)


@app.command("data")
def data_stage(overrides: Optional[list[str]] = _OVERRIDES, config: Optional[Path] = _CONFIG,
               run: Optional[str] = _RUN, force: Optional[list[str]] = _FORCE, runs_root: Path = _ROOT,
               workers: int = _WORKERS, progress: bool = _PROGRESS) -> None:
    """Render the train/val (test) splits into <run>/data/ (resumable)."""
    _run(["data"], config, run, force, runs_root, workers, progress, overrides)


def _stage_command(stage: str, doc: str):
    def command(overrides: Optional[list[str]] = _OVERRIDES, config: Optional[Path] = _CONFIG,
                run: Optional[str] = _RUN, force: Optional[list[str]] = _FORCE, runs_root: Path = _ROOT,
                progress: bool = _PROGRESS) -> None:
        _run([stage], config, run, force, runs_root, 1, progress, overrides)

    command.__doc__ = doc
    command.__name__ = f"{stage}_stage"
    return app.command(stage)(command)


_stage_command("prior", "Train the shape-prior autoencoder and write prior/priors.pt (needs data).")
_stage_command("segment", "Train the instance segmenter on the rendered frames and report its COCO mask AP "
                          "(needs data).")
_stage_command("completion", "Train the completion network (needs data).")
_stage_command("deformation", "Train the deformation network on the frozen completion net's outputs "
                              "(needs data, prior, completion).")
_stage_command("registration", "Train the registration network on the frozen deformation net's outputs "
                               "(needs data, deformation).")


@app.command()
def evaluate(
    predictions: Optional[Path] = typer.Option(None, "--predictions", help="predictions.jsonl (one frame per line)."),
    out: Optional[Path] = typer.Option(None, "--out", help="Output folder for metrics.json, report.md and plots "
                                       "(with --predictions / --pickles)."),
    categories: Optional[str] = typer.Option(None, help="Comma-separated category list (class id k = k-th name). "
                                             "Default: bottle,bowl,camera,can,laptop,mug."),
    symmetric: Optional[str] = typer.Option(None, help="Comma-separated y-symmetric categories "
                                            "(default: bottle,bowl,can among the categories; '' for none)."),
    handle_symmetric: Optional[str] = typer.Option(None, help="Categories symmetric when the GT handle is not "
                                                   "visible (default: mug if present; '' for none)."),
    iou_conventions: str = typer.Option("legacy,correct", help="IoU conventions: legacy, correct, oriented (slow)."),
    pickles: Optional[Path] = typer.Option(None, "--pickles", help="Folder of NOCS/SPD results_*.pkl instead of "
                                           "--predictions (needs --trust-pickles)."),
    trust_pickles: bool = typer.Option(False, "--trust-pickles", help="Allow reading --pickles files (only "
                                       "numpy arrays and scalars are unpickled; a file never runs code)."),
    plots: bool = typer.Option(True, "--plots/--no-plots", help="Write AP-curve PNGs."),
    full_pose_grid: bool = typer.Option(False, help="Also compute and store pose AP on the full degree x cm grid."),
    config: Optional[Path] = typer.Option(None, "--config", "-c", help="Run the evaluate stage of this pipeline "
                                          "config (instead of scoring a predictions file)."),
    run: Optional[str] = _RUN,
    force: Optional[list[str]] = _FORCE,
    runs_root: Path = _ROOT,
    progress: bool = _PROGRESS,
    overrides: Optional[list[str]] = _OVERRIDES,
) -> None:
    """Evaluate under the NOCS protocol: a predictions file (--predictions/--pickles --out DIR), or a
    trained run's evaluate stage (--config X / --run RUN)."""
    stage_mode = config is not None or run is not None
    file_mode = predictions is not None or pickles is not None
    if stage_mode and file_mode:
        _fail("evaluate: give either --predictions/--pickles (score a file) or --config/--run (run the "
              "evaluate stage), not both")
    if not stage_mode and not file_mode:
        _fail("evaluate: give exactly one of --predictions FILE / --pickles DIR (with --out DIR), or "
              "--config FILE / --run RUN (run the evaluate stage)")
    if stage_mode:
        if out is not None:
            _fail("evaluate: --out belongs to --predictions; the evaluate stage writes to <run>/evaluate/")
        _run(["evaluate"], config, run, force, runs_root, 1, progress, overrides)
        return
    if overrides:
        _fail(f"evaluate: {overrides[0]}: KEY=VALUE overrides belong to --config (the evaluate stage)")
    if out is None:
        _fail("evaluate: --out DIR is required with --predictions / --pickles")

    from pipelines.scoring import run_evaluate

    try:
        m = run_evaluate(predictions, out, _names(categories), _names(symmetric), tuple(_names(iou_conventions) or ()),
                         handle_symmetric=_names(handle_symmetric), pickles=pickles, trust_pickles=trust_pickles,
                         plots=plots, full_pose_grid=full_pose_grid)
    except _user_errors() as e:  # UntrustedPickleError is a PermissionError
        _report(e)
    # Still exit 0: the input is valid (e.g. a detector that saw no frame) and the n/a
    # metrics.json was written; the warning says why every number is n/a.
    if not m.get("num_frames"):
        typer.echo(f"warning: {predictions or pickles}: no predictions; every metric is n/a", err=True)
    elif all(v is None for conv in m["iou_conventions"] for v in m["mean"][conv].values()):
        typer.echo(f"warning: {predictions or pickles}: no ground-truth instance of the categories; every metric "
                   "is n/a", err=True)
    for conv in m["iou_conventions"]:
        vals = "  ".join(f"{k} {'n/a' if v is None else f'{v:.1f}'}" for k, v in m["mean"][conv].items())
        typer.echo(f"{conv:>8}: {vals}")
    typer.echo(f"wrote {Path(out) / 'metrics.json'} and report.md")


@app.command()
def status(
    args: Optional[list[str]] = typer.Argument(None, metavar="RUN|KEY=VALUE", show_default=False,
                                               help="Run folder (or its name under --runs-root); with --config, "
                                               "KEY=VALUE overrides of that config."),
    config: Optional[Path] = typer.Option(None, "--config", "-c", help="Compare the run of this config to the "
                                          "config as it is now (shows what an edit made stale)."),
    runs_root: Path = _ROOT,
) -> None:
    """Per stage: done / stale / partial / missing (and when each done stage finished)."""
    from pipelines.runner import STAGES, read_marker, stage_status

    overrides = [a for a in args or [] if "=" in a]
    runs = [a for a in args or [] if "=" not in a]
    if len(runs) > 1:
        _fail(f"status: give one run, got {runs}")
    run = runs[0] if runs else None
    try:
        cfg, run_dir, _ = _load_run(config, run, runs_root, overrides)
        st = stage_status(run_dir, cfg)
    except typer.Exit:
        raise
    except _user_errors() as e:
        _report(e)
    damaged = _damaged_data(run_dir, cfg) if st["data"] == "done" and cfg.verify_shards else None
    if damaged:
        st["data"] = "damaged"
    typer.echo(f"{run_dir} ({cfg.name})")
    for s in STAGES:
        extra = ""
        m = read_marker(run_dir / s / "DONE.json")
        if s == "data" and damaged:
            extra = damaged
        elif st[s] == "done" and m:
            total = m.get("seconds_total", m.get("seconds", 0))
            extra = f"{total:8.1f} s  finished {m.get('finished_at', '?')}"
        elif st[s] == "partial":
            step = _checkpoint_step(run_dir / s / "last.pt")
            extra = "resumes" + (f" from step {step}" if step is not None else "")
        elif st[s] == "stale":
            extra = "inputs changed (or an upstream stage re-ran): runs from scratch"
        typer.echo(f"  {s:<13} {st[s]:<8} {extra}".rstrip())
    if damaged:
        raise typer.Exit(1)


def _damaged_data(run_dir: Path, cfg: Any) -> Optional[str]:
    """Why a done data stage's shards no longer match their digests (None: they all match)."""
    from drpose.data.shards import ShardFormatError, verify_shards

    for split in cfg.data.frames:
        d = run_dir / "data" / split
        if (d / "dataset.json").is_file():
            try:
                verify_shards(d)
            except ShardFormatError as e:
                return str(e)
    return None


def _checkpoint_step(path: Path) -> Optional[int]:
    if not path.exists():
        return None
    try:
        from pipelines.training import load_training_checkpoint

        return int(load_training_checkpoint(path)["state"]["step"])
    except (ValueError, KeyError, OSError):
        return None


@app.command()
def ablate(
    overrides: Optional[list[str]] = _OVERRIDES,
    config: Path = typer.Option(..., "--config", "-c", help="Base pipeline config."),
    variants: Optional[str] = typer.Option(None, help=f"Comma-separated subset of {', '.join(ABLATION_VARIANTS)} "
                                           "(default: the config's ablate.variants)."),
    runs_root: Path = _ROOT,
    workers: int = _WORKERS,
    progress: bool = _PROGRESS,
) -> None:
    """Train ablation variants on the base run's data (once per ablate.seeds); write
    <runs-root>/<name>-ablate/ablation.{md,json}."""
    from pipelines.ablate import ablation_dir, run_ablation
    try:
        cfg, _, _ = _load_run(config, None, runs_root, overrides)
    except _user_errors() as e:
        _report(e)
    with _distributed_job(cfg.device) as main:
        run_ablation(cfg, runs_root, _names(variants), workers=workers, progress=progress,
                     echo=typer.echo if main else None)
    if main:
        out = ablation_dir(cfg, runs_root)
        typer.echo((out / "ablation.md").read_text())
        typer.echo(f"wrote {out / 'ablation.md'} and ablation.json")


config_app = typer.Typer(no_args_is_help=True, help="Show or check a pipeline config (with KEY=VALUE overrides).")
app.add_typer(config_app, name="config")
_CONFIG_REQUIRED = typer.Option(..., "--config", "-c", help="Pipeline YAML.")


@config_app.command("show")
def config_show(overrides: Optional[list[str]] = _OVERRIDES, config: Path = _CONFIG_REQUIRED) -> None:
    """Print the merged, validated config with every default filled in (what the run's config.yaml records)."""
    import yaml

    from pipelines.config import load_pipeline_config

    try:
        cfg = load_pipeline_config(config, overrides or ())
    except _user_errors() as e:
        _report(e)
    typer.echo(yaml.safe_dump(cfg.model_dump(mode="json"), sort_keys=False).rstrip("\n"))


@config_app.command("validate")
def config_validate(
    overrides: Optional[list[str]] = _OVERRIDES,
    config: Path = _CONFIG_REQUIRED,
    read_meshes: bool = typer.Option(False, "--read-meshes/--no-read-meshes", help="Also load every mesh file "
                                     "of the folder and ShapeNet categories as rendering does (slower)."),
    runs_root: Path = _ROOT,
) -> None:
    """Check a config without running anything: its keys and types, the data section and its meshes,
    every stage's network and category settings. Exit 0 when it can run, 2 (one error line) when not."""
    from pipelines.config import check_pipeline_config

    try:
        lines = check_pipeline_config(config, overrides or (), runs_root=runs_root, read_meshes=read_meshes)
    except _user_errors() as e:
        _report(e)
    for line in lines:
        typer.echo(line, err=line.startswith("warning:"))


@app.command()
def plot(
    run: str = typer.Argument(..., help="Run folder, or its name under --runs-root."),
    stage: Optional[str] = typer.Option(None, "--stage", help="Only this training stage (default: every one "
                                        "with a log.jsonl)."),
    runs_root: Path = _ROOT,
) -> None:
    """Redraw curves.png and metrics.csv of the training stages from their log.jsonl."""
    from pipelines.curves import CURVES_PNG, LOG_FILE, METRICS_CSV, read_log, write_curves
    from pipelines.runner import TRAINING_STAGES

    run_dir = Path(run)
    if not run_dir.is_dir() and (runs_root / run).is_dir():
        run_dir = runs_root / run
    if not run_dir.is_dir():
        _fail(f"{run}: not a run directory (not a folder here or under {runs_root}/)")
    if stage is not None and stage not in TRAINING_STAGES:
        _fail(f"--stage {stage}: not a training stage ({', '.join(TRAINING_STAGES)})")
    wrote = 0
    for s in [stage] if stage else TRAINING_STAGES:
        log_path = run_dir / s / LOG_FILE
        if not log_path.is_file():
            if stage:
                _fail(f"{log_path}: no such file (has the {s} stage run?)")
            continue
        try:
            loops = write_curves(run_dir / s, force=True)
            _, bad = read_log(log_path)
        except _user_errors() as e:
            _report(e)
        if bad:
            typer.echo(f"warning: {log_path}: skipped {bad} unreadable line{'s' if bad != 1 else ''}", err=True)
        if not loops:
            typer.echo(f"  {s}: no train or val records in {log_path}")
        for d, c in loops:
            last = max([r["step"] for r in c.train + c.val], default=0)
            typer.echo(f"  wrote {d / CURVES_PNG} and {METRICS_CSV} (to step {last}: {len(c.train)} train, "
                       f"{len(c.val)} val records)")
            wrote += 1
    if not wrote:
        _fail(f"{run_dir}: no training records to plot (no {LOG_FILE} with train or val records)")


@app.command()
def predict(
    run: str = typer.Option(..., "--run", help="Trained run folder (or its name under --runs-root)."),
    depth: Optional[Path] = typer.Option(None, "--depth", help="Depth image (16-bit PNG, TIFF) or .npy of one "
                                         "frame."),
    input_dir: Optional[Path] = typer.Option(None, "--input-dir", help="A folder of frames instead of --depth: "
                                             "color/<stem>.png (or images/, as export-coco writes) + "
                                             "depth/<stem>.png, or <stem>_color.png + <stem>_depth.png (networks "
                                             "load once; --out is then a folder)."),
    masks: Optional[Path] = typer.Option(None, "--masks", help="Instance-id image or .npy: 0 background, k = "
                                         "instance k (default: the run's segmenter finds the instances)."),
    categories: Optional[str] = typer.Option(None, "--categories", help="Comma-separated category of instance 1, "
                                             "2, ... (with --masks; with --input-dir, of every frame's mask file)."),
    detections: Optional[Path] = typer.Option(None, "--detections", help="COCO results JSON (Mask R-CNN, YOLO-seg, "
                                              "SAM, ...): the frame's, or with --input-dir one file for the folder "
                                              "or a folder of <stem>.json."),
    min_score: float = typer.Option(0.0, "--min-score", help="Drop --detections below this score (0..1)."),
    color: Optional[Path] = typer.Option(None, "--color", help="RGB image (needed without --masks; the overlay's "
                                         "background)."),
    camera: Optional[Path] = typer.Option(None, "--camera", help="Camera file: drpose YAML, ROS camera_info YAML "
                                          "or librealsense intrinsics JSON (docs/inference.md)."),
    intrinsics: Optional[str] = typer.Option(None, "--intrinsics", help="'fx,fy,cx,cy' (default: the run's camera, "
                                             "for frames of its size only)."),
    depth_scale: Optional[float] = typer.Option(None, "--depth-scale", help="Metres per raw depth unit (default: "
                                                "the camera file's, else 0.001)."),
    out: Optional[Path] = typer.Option(None, "--out", help="Result JSON (default prediction.json); with "
                                       "--input-dir the output folder (required)."),
    png: Optional[Path] = typer.Option(None, "--png", help="Overlay PNG with the 3D boxes (one frame)."),
    overlays: bool = typer.Option(True, "--overlays/--no-overlays", help="With --input-dir: an overlay PNG per "
                                  "frame in <out>/overlays/."),
    device: str = typer.Option("auto", "--device", help="auto | cpu | cuda"),
    runs_root: Path = _ROOT,
    progress: bool = _PROGRESS,
) -> None:
    """Estimate pose and size of every instance in one RGB-D frame or a folder of them (the run's segmenter finds
    them, or --masks, or --detections)."""
    import sys

    run_dir = Path(run)
    if not (run_dir / "config.yaml").is_file() and (runs_root / run / "config.yaml").is_file():
        run_dir = runs_root / run
    if (depth is None) == (input_dir is None):
        _fail("predict: give --depth (one frame) or --input-dir (a folder of frames)")
    cats = _names(categories or "") or None
    if input_dir is not None:
        if out is None:
            _fail("predict: --out DIR is required with --input-dir")
        for flag, v in (("--masks", masks), ("--color", color), ("--png", png)):
            if v is not None:
                _fail(f"predict: {flag} belongs to one frame (--depth); a folder pairs its files by stem")
        from tqdm import tqdm

        try:
            from pipelines.predict import predict_folder

            s = predict_folder(run_dir, input_dir, out, camera=camera, intrinsics=intrinsics, depth_scale=depth_scale,
                               categories=cats, detections=detections, min_score=min_score, overlays=overlays,
                               progress=progress, device=device,
                               warn=lambda m: tqdm.write(f"warning: {m}", file=sys.stderr))
        except _user_errors() as e:
            _report(e)
        fps = s["frames_per_second"]
        typer.echo(f"predicted {s['predicted']} of {s['frames']} frames ({s['failed']} failed) in {s['seconds']:.1f} s: "
                   f"{'n/a' if fps is None else f'{fps:.2f}'} frames/s (networks loaded once, "
                   f"{s['load_seconds']:.1f} s); {s['instances']} instances")
        typer.echo("  time per step: " + ", ".join(f"{k} {100 * v:.0f}%" for k, v in s["step_share"].items()
                                                  if v is not None))
        typer.echo(f"wrote {Path(out) / 'predictions.jsonl'}, {Path(out) / 'summary.json'}"
                   + (f" and {Path(out) / 'overlays'}/" if overlays and s["predicted"] else ""))
        if not s["predicted"]:
            first = s["failures"][0]["error"] if s["failures"] else "no frames"
            _fail(f"{input_dir}: no frame could be predicted ({s['failed']} failed; first: {first})")
        return
    try:
        from pipelines.predict import predict_frame

        res = predict_frame(run_dir, depth, masks, cats, color, intrinsics, depth_scale, out or Path("prediction.json"),
                            png, camera=camera, detections=detections, min_score=min_score, device=device)
    except _user_errors() as e:
        _report(e)
    for inst in res.get("instances", []):
        t = inst.get("t") or [None] * 3
        pos = ", ".join("n/a" if v is None else f"{v:.3f}" for v in t)
        typer.echo(f"  instance {inst.get('instance')}: {inst.get('category')} (score {inst.get('score', 1):.2f}) "
                   f"{inst.get('status')}  t = ({pos}) m")
    typer.echo(f"wrote {out or Path('prediction.json')}" + (f" and {png}" if png else ""))


if __name__ == "__main__":  # pragma: no cover
    app()
