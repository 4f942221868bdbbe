"""``drpose-pipeline``: one command per pipeline stage (thin: parse, call the stage function)."""
from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

app = typer.Typer(name="drpose-pipeline", no_args_is_help=True, add_completion=False,
                  help="drpose pipeline stages.")


@app.callback()
def _main() -> None:
    """drpose pipeline stages (data, prior, completion, deformation, registration, evaluate)."""


def _names(value: Optional[str]) -> Optional[list[str]]:
    """'a,b' -> ['a', 'b']; '' -> []; None -> None (use the default)."""
    if value is None:
        return None
    return [v.strip() for v in value.split(",") if v.strip()]


@app.command()
def evaluate(
    predictions: Optional[Path] = typer.Option(None, "--predictions", help="predictions.jsonl (one frame per line)."),
    out: Path = typer.Option(..., "--out", help="Output folder for metrics.json, report.md and plots."),
    categories: Optional[str] = typer.Option(None, help="Comma-separated category list (class id k = k-th name). "
                                             "Default: bottle,bowl,camera,can,laptop,mug."),
    symmetric: Optional[str] = typer.Option(None, help="Comma-separated y-symmetric categories "
                                            "(default: bottle,bowl,can among the categories; '' for none)."),
    handle_symmetric: Optional[str] = typer.Option(None, help="Categories symmetric when the GT handle is not "
                                                   "visible (default: mug if present; '' for none)."),
    iou_conventions: str = typer.Option("legacy,correct", help="IoU conventions: legacy, correct, oriented (slow)."),
    pickles: Optional[Path] = typer.Option(None, "--pickles", help="Folder of NOCS/SPD results_*.pkl instead of "
                                           "--predictions (needs --trust-pickles)."),
    trust_pickles: bool = typer.Option(False, "--trust-pickles", help="Allow unpickling --pickles files "
                                       "(pickle can run arbitrary code)."),
    plots: bool = typer.Option(True, "--plots/--no-plots", help="Write AP-curve PNGs."),
    full_pose_grid: bool = typer.Option(False, help="Also compute and store pose AP on the full degree x cm grid."),
) -> None:
    """Evaluate predictions under the NOCS protocol (both IoU conventions)."""
    from drpose.eval.predictions import UntrustedPickleError
    from pipelines.evaluate import run_evaluate

    try:
        m = run_evaluate(predictions, out, _names(categories), _names(symmetric), tuple(_names(iou_conventions) or ()),
                         handle_symmetric=_names(handle_symmetric), pickles=pickles, trust_pickles=trust_pickles,
                         plots=plots, full_pose_grid=full_pose_grid)
    except (ValueError, UntrustedPickleError) as e:
        typer.echo(f"error: {e}", err=True)
        raise typer.Exit(code=2) from None
    for conv in m["iou_conventions"]:
        vals = "  ".join(f"{k} {'n/a' if v is None else f'{v:.1f}'}" for k, v in m["mean"][conv].items())
        typer.echo(f"{conv:>8}: {vals}")
    typer.echo(f"wrote {Path(out) / 'metrics.json'} and report.md")


if __name__ == "__main__":  # pragma: no cover
    app()
