"""``drpose-data``: render, inspect and validate synthetic datasets (thin CLI).

An error of the inputs or of the disk (read-only, full, permissions) prints one line
``error: <path>: <what>`` and exits 2 (``DRPOSE_TRACEBACK=1`` shows the traceback).
"""
from __future__ import annotations

import os
from pathlib import Path
from typing import Any, Optional

import typer

from drpose.utils.config import ConfigError

app = typer.Typer(help="CAMERA-style synthetic data: render HDF5 shards, inspect and validate them.",
                  no_args_is_help=True, add_completion=False)


def _fail(msg: str, code: int = 2):
    typer.secho(f"error: {msg}", fg=typer.colors.RED, err=True)
    raise typer.Exit(code)


def _errors() -> tuple[type[BaseException], ...]:
    """Errors of the inputs (ConfigError is a ValueError) or the disk: one line, no traceback."""
    from datagen.meshes import BadMeshError

    return (ValueError, OSError, BadMeshError)


def _report(e: BaseException):
    from drpose.utils.errors import error_message

    if os.environ.get("DRPOSE_TRACEBACK"):
        raise e
    _fail(error_message(e))


def _override(model: Any, key: str, value: Any, option: str, given: Any) -> None:
    """``model.key = value`` for a command-line ``option``; a value the config model rejects is a
    ConfigError naming the option (``--frames -3: split 'train': frame count must be >= 0``)."""
    from pydantic import ValidationError

    from drpose.utils.config import validation_problems

    try:
        setattr(model, key, value)
    except ValidationError as e:
        raise ConfigError("\n".join(f"{option} {given}: {msg}" for _, msg in validation_problems(e))) from None


@app.command()
def render(
    overrides: Optional[list[str]] = typer.Argument(
        None, metavar="KEY=VALUE", show_default=False,
        help="config overrides of the data section, merged before validation: a dotted key and a YAML value, "
             "e.g. render.egl_devices=[0,1] frames.train=200 (docs/pipeline.md, 'Overrides on the command line')"),
    config: Path = typer.Option(..., "--config", "-c", help="YAML config (a pipeline config's 'data' section is used)"),
    out: Path = typer.Option(..., "--out", "-o", help="dataset directory (resumes if it exists)"),
    split: str = typer.Option("train", help="split to render: train | val | test"),
    shard_index: Optional[int] = typer.Option(
        None, "--shard-index", help="this job's partition of the shards (default: from SLURM_ARRAY_TASK_ID, else 0)"),
    num_shards: Optional[int] = typer.Option(
        None, "--num-shards", help="number of partitions (default: SLURM_ARRAY_TASK_COUNT, else 1)"),
    workers: int = typer.Option(1, "--workers", "-j", help="local worker processes (one GL context each)"),
    strict: Optional[bool] = typer.Option(None, "--strict/--no-strict", help="a bad mesh is an error"),
    platform: Optional[str] = typer.Option(None, help="override render.platform: egl | osmesa"),
    seed: Optional[int] = typer.Option(None, help="override the config's seed"),
    frames: Optional[int] = typer.Option(None, help="override the split's frame count"),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="no progress bar"),
):
    """Render a split into HDF5 shards (deterministic, resumable, partitionable)."""
    from datagen.cluster import resolve_partition
    from datagen.config import load_data_config
    from datagen.generate import render_split

    try:
        part = resolve_partition(shard_index, num_shards, os.environ)
        cfg = load_data_config(config, overrides or ())
        if platform is not None:
            _override(cfg.render, "platform", platform, "--platform", platform)
        if seed is not None:
            _override(cfg, "seed", seed, "--seed", seed)
        if frames is not None:
            _override(cfg, "frames", {**cfg.frames, split: frames}, "--frames", frames)
        if part.source:  # say which partition the job array gave, so a task's log shows what it rendered
            typer.echo(f"partition {part.index} of {part.count} (from {part.source})", err=True)
        summary = render_split(cfg, out, split, shard_index=part.index, num_shards=part.count,
                               workers=workers, strict=strict, progress=not quiet,
                               log=lambda m: typer.echo(m, err=True))
    except _errors() as e:  # finished shards stay; a rerun resumes after them
        _report(e)
    # the frames this call rendered: a partition or a resume renders fewer than the split holds
    fps = summary.frames_written / summary.seconds if summary.seconds > 0 and summary.frames_written else 0.0
    typer.echo(
        f"{summary.out}: split {summary.split}, {summary.shards_written} shard(s) written, "
        f"{summary.shards_skipped} already complete, {summary.shards_total} total"
        + (f", {fps:.1f} frames/s" if fps else "")
        + f"; skipped meshes: {len(summary.skipped_meshes)}"
        + ("" if summary.complete else " (dataset incomplete: other partitions pending)")
    )


@app.command()
def inspect(
    root: Path = typer.Argument(..., help="dataset directory"),
    out: Optional[Path] = typer.Option(None, help="where to write montages (default DIR/inspect)"),
    max_frames: int = typer.Option(16, help="montages for at most this many frames"),
):
    """Counts per category, pixel/instance statistics and a PNG montage per frame."""
    from datagen.inspect import inspect_dataset

    try:
        report = inspect_dataset(root, out=out, max_frames=max_frames)
    except _errors() as e:
        _report(e)
    typer.echo(report.summary())


@app.command()
def validate(
    root: Path = typer.Argument(..., help="dataset directory"),
):
    """Checksums and pose <-> NOCS <-> depth consistency; exit 1 on any failure."""
    from datagen.validate import validate_dataset

    try:
        report = validate_dataset(root)
    except _errors() as e:
        _report(e)
    typer.echo(report.summary())
    if not report.ok:
        for line in report.failures[:200]:
            typer.echo(f"FAIL {line}", err=True)
        raise typer.Exit(1)


@app.command("import-nocs")
def import_nocs_cmd(
    root: Path = typer.Option(..., "--root", help="NOCS dataset root (CAMERA/, Real/, obj_models/ ...)"),
    split: str = typer.Option(..., "--split", help="camera_train | camera_val | real_train | real_test"),
    out: Path = typer.Option(..., "--out", "-o", help="output dataset directory (our shards)"),
    trust_pickles: bool = typer.Option(False, "--trust-pickles",
                                       help="allow reading NOCS/SPD pickles (pickle can execute code)"),
    gt_dir: Optional[Path] = typer.Option(None, "--gt-dir", help="folder of NOCS GT pickles (needs --trust-pickles)"),
    max_frames: Optional[int] = typer.Option(None, "--max-frames", help="convert at most this many frames"),
    overwrite: bool = typer.Option(False, "--overwrite", help="replace an existing output dataset"),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="no progress bar"),
):
    """Convert a NOCS CAMERA/REAL275 split into drpose shards (SPD-style ground truth)."""
    from datagen.nocs_import import import_nocs

    try:
        summary = import_nocs(root, split, out, trust_pickles=trust_pickles, gt_dir=gt_dir, max_frames=max_frames,
                              overwrite=overwrite, progress=not quiet, log=lambda m: typer.echo(m, err=True))
    except _errors() as e:
        _report(e)
    typer.echo(summary.summary())
    if summary.frames_converted == 0:
        raise typer.Exit(1)


@app.command("export-nocs")
def export_nocs_cmd(
    root: Path = typer.Argument(..., help="our dataset directory"),
    out: Path = typer.Option(..., "--out", "-o", help="output folder in the NOCS layout"),
    overwrite: bool = typer.Option(False, "--overwrite", help="replace existing files"),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="no progress bar"),
):
    """Write a dataset in the NOCS CAMERA layout (readable by SPD/SGPA-style loaders)."""
    from datagen.nocs_export import export_nocs

    try:
        summary = export_nocs(root, out, overwrite=overwrite, progress=not quiet,
                              log=lambda m: typer.echo(m, err=True))
    except _errors() as e:
        _report(e)
    typer.echo(summary.summary())


@app.command("export-coco")
def export_coco_cmd(
    root: Path = typer.Argument(..., help="our dataset directory"),
    out: Path = typer.Option(..., "--out", "-o", help="output folder: images/, instances.json"),
    depth: bool = typer.Option(False, "--depth", help="also write depth/ (uint16 millimetre PNGs)"),
    overwrite: bool = typer.Option(False, "--overwrite", help="replace an earlier export in --out"),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="no progress bar"),
):
    """Write a dataset as COCO instance segmentation (images + RLE masks), for any COCO detector."""
    from datagen.coco_export import export_coco

    try:
        summary = export_coco(root, out, depth=depth, overwrite=overwrite, progress=not quiet,
                              log=lambda m: typer.echo(m, err=True))
    except _errors() as e:
        _report(e)
    typer.echo(summary.summary())


if __name__ == "__main__":
    app()
