"""Training curves of a stage, drawn from its ``log.jsonl`` (docs/pipeline.md, "Training curves").

Every training loop of a stage logs ``train`` records (step, epoch, lr, samples/s, the mean loss
terms) and ``val`` records (step, the validation metrics) through the stage's logger
(:class:`pipelines.runner.JsonlLogger`). A loop nested in a stage logs them with a prefix and
keeps its state in the folder of that name (the segment stage's classifier: events
``classifier_train``, ``classifier_val``; folder ``segment/classifier/``). Per loop this module
writes, beside its ``last.pt``:

* ``metrics.csv``: one row per logged step: ``step, epoch, lr, samples_per_s``, then
  ``train/<term>`` and ``val/<metric>`` columns (empty where a step has no such record);
* ``curves.png``: train loss terms, val metrics and the learning rate against the step, on one
  page (dotted lines: where a killed run resumed; red ticks: skipped non-finite steps).

Records a resumed run redoes (logged after the checkpoint it resumed from) are replaced by the
new ones. While a stage trains, :class:`LiveCurves` redraws at validation records and, at most
every ``min_interval_s`` seconds, at train records, and spends at most ``max_share`` of the wall
time on it; the runner draws once more when the stage ends, and ``drpose-pipeline plot`` redraws
from the log at any time. :class:`TensorBoardMirror` copies the same records to TensorBoard when
the config asks for it (``tensorboard: true``; the optional extra ``pip install -e .[tb]``).
"""
from __future__ import annotations

import csv
import io
import json
import math
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Mapping, Optional, Sequence

from drpose.utils.io import atomic_path, write_text_atomic

__all__ = [
    "CURVES_PNG",
    "METRICS_CSV",
    "LOG_FILE",
    "Curves",
    "read_log",
    "loop_prefixes",
    "loop_dir",
    "loop_curves",
    "metrics_csv",
    "draw_curves",
    "write_curves",
    "LiveCurves",
    "TensorBoardMirror",
    "tensorboard_problem",
]

CURVES_PNG = "curves.png"
METRICS_CSV = "metrics.csv"
LOG_FILE = "log.jsonl"
TRAIN, VAL = "train", "val"
_META = {"time", "stage", "event", "step", "epoch"}
_TRAIN_FIXED = ("lr", "samples_per_s")  # train-record fields that are not loss terms


def _number(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def read_log(path: str | Path) -> tuple[list[dict], int]:
    """(records, skipped lines) of a ``log.jsonl``; a missing file is no records. Lines that are
    not a JSON object with an ``event`` (a line cut by a kill) are skipped and counted."""
    try:
        text = Path(path).read_text(encoding="utf-8", errors="replace")
    except FileNotFoundError:
        return [], 0
    records, bad = [], 0
    for line in text.splitlines():
        if not line.strip():
            continue
        try:
            rec = json.loads(line)
        except ValueError:
            bad += 1
            continue
        if isinstance(rec, dict) and isinstance(rec.get("event"), str):
            records.append(rec)
        else:
            bad += 1
    return records, bad


def split_event(event: str) -> tuple[str, str]:
    """``"classifier_train"`` -> (``"classifier_"``, ``"train"``); ``"train"`` -> (``""``, ``"train"``);
    the kind is the part after the last ``_``."""
    head, sep, kind = event.rpartition("_")
    return (head + sep, kind)


def loop_prefixes(records: Sequence[Mapping[str, Any]]) -> list[str]:
    """The event prefixes of the training loops that logged train or val records, in order."""
    out: list[str] = []
    for r in records:
        prefix, kind = split_event(r["event"])
        if kind in (TRAIN, VAL) and prefix not in out:
            out.append(prefix)
    return out


def loop_dir(stage_dir: str | Path, prefix: str) -> Path:
    """The folder of the loop logging with ``prefix`` ('' -> the stage folder)."""
    return Path(stage_dir) / prefix.rstrip("_") if prefix else Path(stage_dir)


@dataclass
class Curves:
    """One loop's records: ``train`` and ``val`` rows ``{step, epoch, <name>: float}`` in step
    order, the steps it resumed from and the steps skipped as non-finite."""

    train: list[dict] = field(default_factory=list)
    val: list[dict] = field(default_factory=list)
    resumes: list[int] = field(default_factory=list)
    nonfinite: list[int] = field(default_factory=list)

    def columns(self, kind: str) -> list[str]:
        """The value names of ``kind`` ('train': loss terms; 'val': metrics) in first-seen order."""
        rows, skip = (self.train, set(_TRAIN_FIXED)) if kind == TRAIN else (self.val, set())
        out: list[str] = []
        for r in rows:
            out += [k for k in r if k not in ("step", "epoch") and k not in skip and k not in out]
        return out


def loop_curves(records: Sequence[Mapping[str, Any]], prefix: str = "") -> Curves:
    """The :class:`Curves` of the loop logging with ``prefix``. A ``resume`` at step s drops the
    rows after s logged before it: the resumed run logs them again."""
    c = Curves()
    for r in records:
        p, kind = split_event(r["event"])
        step = r.get("step")
        if p != prefix or not _number(step):
            continue
        step = int(step)
        if kind == "resume":
            c.train = [x for x in c.train if x["step"] <= step]
            c.val = [x for x in c.val if x["step"] <= step]
            c.nonfinite = [s for s in c.nonfinite if s <= step]
            c.resumes.append(step)
        elif kind in (TRAIN, VAL):
            row = {"step": step, "epoch": r.get("epoch")}
            row.update({k: float(v) for k, v in r.items() if k not in _META and _number(v)})
            (c.train if kind == TRAIN else c.val).append(row)
        elif kind == "nonfinite":
            c.nonfinite.append(step)
    return c


def _cell(v: Any) -> str:
    if v is None:
        return ""
    return repr(float(v)) if isinstance(v, float) else str(v)


def metrics_csv(c: Curves) -> str:
    """``metrics.csv`` text: one row per step with a train or val record (see module docstring)."""
    train_cols, val_cols = c.columns(TRAIN), c.columns(VAL)
    header = ["step", "epoch", *_TRAIN_FIXED, *(f"train/{k}" for k in train_cols), *(f"val/{k}" for k in val_cols)]
    rows: dict[int, dict[str, Any]] = {}
    for kind, recs, cols in ((TRAIN, c.train, train_cols), (VAL, c.val, val_cols)):
        for r in recs:
            row = rows.setdefault(r["step"], {"step": r["step"], "epoch": r.get("epoch")})
            if row.get("epoch") is None:
                row["epoch"] = r.get("epoch")
            if kind == TRAIN:
                row.update({k: r.get(k) for k in _TRAIN_FIXED})
            row.update({f"{kind}/{k}": r.get(k) for k in cols})
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(header)
    for step in sorted(rows):
        w.writerow([_cell(rows[step].get(h)) for h in header])
    return buf.getvalue()


def _log_scale(values) -> bool:
    """A log y axis for positive values spanning at least a decade. Within less, the log
    axis has (almost) no decade tick, and its labels repeat one rounded value."""
    return bool(values.size and (values > 0).all() and values.max() >= 10 * values.min())


def _panel(ax, rows: list[dict], names: list[str], title: str, empty: str) -> None:
    import numpy as np

    ax.set_title(title, fontsize=9, loc="left")
    ax.grid(alpha=0.35)
    if not rows or not names:
        ax.text(0.5, 0.5, empty, transform=ax.transAxes, ha="center", va="center", color="0.4", fontsize=9)
        return
    steps = np.array([r["step"] for r in rows], float)
    values = []
    for name in names:
        y = np.array([r.get(name, math.nan) for r in rows], float)
        values.append(y[np.isfinite(y)])
        ax.plot(steps, y, lw=1.3, marker="o" if len(rows) < 12 else None, ms=3, label=name)
    if _log_scale(np.concatenate(values)):  # loss terms of different sizes share the panel
        from matplotlib.ticker import LogFormatter

        ax.set_yscale("log")
        # plain-text labels: the default 10^k ones go through mathtext, a third of a draw's time
        ax.yaxis.set_major_formatter(LogFormatter())
        ax.yaxis.set_minor_formatter(LogFormatter(labelOnlyBase=False, minor_thresholds=(1.5, 0.5)))
    ax.legend(fontsize="x-small", ncol=min(len(names), 4), loc="best")


def draw_curves(c: Curves, path: str | Path, title: str, dpi: int = 100) -> Path:
    """Write ``curves.png`` of ``c`` atomically: train terms, val metrics, lr against the step."""
    from matplotlib.figure import Figure  # the Agg canvas, without pyplot's global backend

    fig = Figure(figsize=(8, 8.5))
    axes = fig.subplots(3, 1, sharex=True)
    n_bad = len(c.nonfinite)
    skipped = f"; {n_bad} non-finite step{'s' if n_bad != 1 else ''} skipped (red ticks)" if n_bad else ""
    _panel(axes[0], c.train, c.columns(TRAIN), f"train: mean loss terms per log window{skipped}",
           "no train records yet")
    _panel(axes[1], c.val, c.columns(VAL), "validation", "no validation records (val_every 0 validates at the end)")
    _panel(axes[2], c.train, ["lr"], "learning rate", "no train records yet")
    for ax in axes:
        for s in c.resumes:
            ax.axvline(s, color="0.3", ls=":", lw=1)
    if c.nonfinite:
        axes[0].plot(c.nonfinite, [0.02] * len(c.nonfinite), "|", color="red", ms=8,
                     transform=axes[0].get_xaxis_transform(), label="non-finite")
    axes[2].set_xlabel("step")
    from matplotlib.ticker import MaxNLocator

    axes[2].xaxis.set_major_locator(MaxNLocator(integer=True))  # steps are whole (the x axis is shared)
    fig.suptitle(title, fontsize=11)
    fig.subplots_adjust(left=0.1, right=0.97, bottom=0.06, top=0.93, hspace=0.22)  # tight_layout doubles the cost
    path = Path(path)
    with atomic_path(path, suffix=".png") as tmp:
        fig.savefig(tmp, dpi=dpi, format="png")
    return path


def _title(records: Sequence[Mapping[str, Any]], stage_dir: Path, prefix: str) -> str:
    stage = next((r.get("stage") for r in records if r.get("stage")), None) or stage_dir.name
    return f"{stage} ({prefix.rstrip('_')})" if prefix else str(stage)


def write_curves(stage_dir: str | Path, prefixes: Optional[Sequence[str]] = None, *, force: bool = False,
                 log_file: str = LOG_FILE) -> list[tuple[Path, Curves]]:
    """Write ``metrics.csv`` and ``curves.png`` of each training loop in ``stage_dir/log.jsonl``
    (or only of ``prefixes``); returns (loop folder, curves) per loop written.

    The PNG is redrawn only when the CSV would change (or is missing), unless ``force``; it is
    written before the CSV, so a CSV that is up to date means a PNG that is too.
    """
    stage_dir = Path(stage_dir)
    records, _ = read_log(stage_dir / log_file)
    out = []
    for prefix in (loop_prefixes(records) if prefixes is None else prefixes):
        c = loop_curves(records, prefix)
        if not c.train and not c.val:
            continue
        d = loop_dir(stage_dir, prefix)
        text = metrics_csv(c)
        try:
            same = (d / METRICS_CSV).read_text(encoding="utf-8") == text
        except (OSError, UnicodeDecodeError):
            same = False
        if force or not same or not (d / CURVES_PNG).is_file():
            draw_curves(c, d / CURVES_PNG, _title(records, stage_dir, prefix))
            write_text_atomic(d / METRICS_CSV, text)
        out.append((d, c))
    return out


class LiveCurves:
    """Redraws a stage's curves while it trains (a logger mirror: ``observe`` each record).

    At a ``val`` record, and at a ``train`` record once ``min_interval_s`` have passed since the
    last draw, the loop's curves are redrawn, provided the time since the last draw is at least
    ``cost / max_share`` (``cost``: what the last draw took), so drawing takes at most
    ``max_share`` of the stage's wall time. ``close`` draws every loop once more.
    """

    def __init__(self, stage_dir: str | Path, *, min_interval_s: float = 30.0, max_share: float = 0.02,
                 clock: Callable[[], float] = time.monotonic):
        self.stage_dir, self.min_interval_s, self.max_share, self.clock = Path(stage_dir), min_interval_s, max_share, clock
        self.last_draw, self.cost, self.draws = clock(), 0.0, 0
        self.failed = False  # a draw failed (said once): the curves are a view, training goes on

    def _due(self, kind: str) -> bool:
        waited = self.clock() - self.last_draw
        return waited >= self.cost / self.max_share and (kind == VAL or waited >= self.min_interval_s)

    def _draw(self, prefixes: Optional[Sequence[str]]) -> None:
        t0 = self.clock()
        try:
            write_curves(self.stage_dir, prefixes)
        except Exception as e:  # a full disk, a plotting error: say so once, never stop the training
            if not self.failed:
                why = next((s for s in str(e).splitlines() if s.strip()), "")
                print(f"warning: {self.stage_dir / CURVES_PNG}: not drawn ({type(e).__name__}: {why}); training "
                      "goes on, `drpose-pipeline plot` redraws it from log.jsonl", file=sys.stderr)
            self.failed = True
        self.last_draw = self.clock()
        self.cost, self.draws = self.last_draw - t0, self.draws + 1

    def observe(self, event: str, fields: Mapping[str, Any]) -> None:
        prefix, kind = split_event(event)
        if kind in (TRAIN, VAL) and self._due(kind):
            self._draw([prefix])

    def close(self) -> None:
        self._draw(None)


def tensorboard_problem() -> Optional[str]:
    """Why TensorBoard cannot be used here (one line), or None when it imports."""
    try:
        from torch.utils.tensorboard import SummaryWriter  # noqa: F401
    except Exception as e:  # ImportError, or a broken install (protobuf versions, ...)
        why = next((s for s in str(e).splitlines() if s.strip()), "")  # protobuf's text spans lines
        return (f"tensorboard: true, but torch.utils.tensorboard does not import ({type(e).__name__}: {why}); "
                "install the extra with pip install -e .[tb]. Training goes on without it "
                "(curves.png and metrics.csv are written anyway)")
    return None


class TensorBoardMirror:
    """Copies train/val records to TensorBoard, ``<loop folder>/tb/`` per training loop (tags
    ``train/<term>``, ``val/<metric>``); a resumed loop purges the events after its step."""

    def __init__(self, stage_dir: str | Path):
        self.stage_dir = Path(stage_dir)
        self.writers: dict[str, Any] = {}
        self.purge: dict[str, int] = {}
        self.failed = False

    def _writer(self, prefix: str) -> Any:
        if prefix not in self.writers:
            from torch.utils.tensorboard import SummaryWriter

            self.writers[prefix] = SummaryWriter(str(loop_dir(self.stage_dir, prefix) / "tb"),
                                                 purge_step=self.purge.get(prefix) or None)
        return self.writers[prefix]

    def observe(self, event: str, fields: Mapping[str, Any]) -> None:
        prefix, kind = split_event(event)
        if kind == "resume" and _number(fields.get("step")):
            self.purge[prefix] = int(fields["step"])
        if kind not in (TRAIN, VAL) or self.failed or not _number(fields.get("step")):
            return
        try:
            w = self._writer(prefix)
            for k, v in fields.items():
                if k not in _META and _number(v):
                    w.add_scalar(f"{kind}/{k}", v, int(fields["step"]))
        except Exception as e:  # TensorBoard is a convenience: say so once, keep training
            self.failed = True
            print(f"warning: {self.stage_dir / 'tb'}: TensorBoard stopped ({type(e).__name__}: {e}); "
                  "log.jsonl, curves.png and metrics.csv go on", file=sys.stderr)

    def close(self) -> None:
        for w in self.writers.values():
            w.close()
        self.writers.clear()
