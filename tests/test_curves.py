"""Training curves (pipelines.curves): metrics.csv and curves.png from log.jsonl, written while a
stage trains and at its end, resume-aware, the `plot` command, the TensorBoard option."""
from __future__ import annotations

import csv
import io
import json
import sys
import types
from pathlib import Path

import torch
from PIL import Image
from torch import nn
from typer.testing import CliRunner

from pipelines import curves
from pipelines.cli import app
from pipelines.config import PipelineConfig, TrainConfig
from pipelines.curves import LiveCurves, loop_curves, metrics_csv, read_log, write_curves
from pipelines.runner import STAGES, JsonlLogger, run_stages
from pipelines.training import train_loop

cli = CliRunner()


def _rows(path: Path) -> list[dict]:
    return list(csv.DictReader(io.StringIO(path.read_text())))


def _log(path: Path, *records: dict) -> None:
    with open(path, "a") as f:
        for r in records:
            f.write(json.dumps({"time": "t", "stage": "prior", **r}) + "\n")


def test_resumed_records_replace_the_redone_ones_and_csv_merges_train_and_val(tmp_path):
    log = tmp_path / "log.jsonl"
    _log(log, {"event": "start"},
         {"event": "train", "step": 2, "epoch": 0, "lr": 0.1, "samples_per_s": 5.0, "loss": 4.0, "cd": 2.0},
         {"event": "train", "step": 4, "epoch": 0, "lr": 0.1, "samples_per_s": 5.0, "loss": 3.0, "cd": 1.5},
         {"event": "val", "step": 4, "epoch": 0, "loss": 3.5},
         {"event": "train", "step": 6, "epoch": 1, "lr": 0.1, "samples_per_s": 5.0, "loss": 9.0, "cd": 9.0},
         {"event": "resume", "step": 4, "epoch": 0},  # killed after step 6, last.pt at 4
         {"event": "train", "step": 6, "epoch": 1, "lr": 0.05, "samples_per_s": 6.0, "loss": 2.0, "cd": 1.0},
         {"event": "nonfinite", "step": 7, "consecutive": 1, "loss": float("nan")},
         {"event": "val", "step": 8, "epoch": 1, "loss": 2.5, "accuracy": 0.5})
    with open(log, "a") as f:
        f.write('{"time": "t", "event": "tra')  # a line cut by a kill
    records, bad = read_log(log)
    assert bad == 1
    c = loop_curves(records)
    assert [r["step"] for r in c.train] == [2, 4, 6] and c.train[-1]["loss"] == 2.0  # the redone step 6
    assert c.resumes == [4] and c.nonfinite == [7]
    assert c.columns("train") == ["loss", "cd"] and c.columns("val") == ["loss", "accuracy"]
    rows = list(csv.DictReader(io.StringIO(metrics_csv(c))))
    assert [r["step"] for r in rows] == ["2", "4", "6", "8"]
    assert rows[1]["train/loss"] == "3.0" and rows[1]["val/loss"] == "3.5"
    assert rows[2]["lr"] == "0.05" and rows[2]["val/loss"] == ""
    assert rows[3]["val/accuracy"] == "0.5" and rows[3]["train/cd"] == "" and rows[3]["epoch"] == "1"


def test_nested_loop_prefix_goes_to_its_own_folder(tmp_path):
    _log(tmp_path / "log.jsonl",
         {"event": "train", "step": 1, "epoch": 0, "lr": 1.0, "samples_per_s": 1.0, "loss": 1.0},
         {"event": "classifier_train", "step": 1, "epoch": 0, "lr": 2.0, "samples_per_s": 1.0, "loss": 5.0},
         {"event": "classifier_val", "step": 1, "epoch": 0, "loss": 4.0, "accuracy": 0.25})
    loops = write_curves(tmp_path)
    assert [d for d, _ in loops] == [tmp_path, tmp_path / "classifier"]
    assert _rows(tmp_path / "metrics.csv")[0]["train/loss"] == "1.0"
    cls = _rows(tmp_path / "classifier" / "metrics.csv")
    assert cls[0]["lr"] == "2.0" and cls[0]["val/accuracy"] == "0.25"
    for d in (tmp_path, tmp_path / "classifier"):
        with Image.open(d / "curves.png") as im:
            assert im.format == "PNG" and im.size[0] >= 600 and im.size[1] >= 600


def test_log_scale_only_for_positive_values_over_a_decade():
    import numpy as np

    assert curves._log_scale(np.array([1e-5, 6e-4]))  # a decayed lr
    assert not curves._log_scale(np.array([0.0354, 0.0457]))  # a log axis would repeat "4e-02"
    assert not curves._log_scale(np.array([-1.0, 100.0])) and not curves._log_scale(np.array([]))


def test_png_is_redrawn_only_when_the_records_change(tmp_path):
    _log(tmp_path / "log.jsonl", {"event": "train", "step": 1, "epoch": 0, "lr": 1.0, "samples_per_s": 1.0, "loss": 1.0})
    write_curves(tmp_path)
    png = tmp_path / "curves.png"
    png.write_bytes(b"sentinel")  # a redraw would replace it
    _log(tmp_path / "log.jsonl", {"event": "done", "seconds": 1.0})  # not a curve record
    write_curves(tmp_path)
    assert png.read_bytes() == b"sentinel"
    write_curves(tmp_path, force=True)
    assert png.read_bytes()[:4] == b"\x89PNG"
    png.write_bytes(b"sentinel")
    _log(tmp_path / "log.jsonl", {"event": "train", "step": 2, "epoch": 0, "lr": 1.0, "samples_per_s": 1.0, "loss": 0.5})
    write_curves(tmp_path)
    assert png.read_bytes()[:4] == b"\x89PNG" and len(_rows(tmp_path / "metrics.csv")) == 2
    assert not list(tmp_path.glob(".tmp-*"))  # atomic writes leave no temporaries


class _Clock:
    def __init__(self):
        self.t = 0.0

    def __call__(self) -> float:
        return self.t


def test_live_curves_draw_at_val_records_and_keep_their_share_of_the_time(tmp_path, monkeypatch):
    clock, draws = _Clock(), []

    def fake_write(stage_dir, prefixes=None, **kw):
        draws.append((clock.t, prefixes))
        clock.t += 1.0  # each draw costs one second

    monkeypatch.setattr(curves, "write_curves", fake_write)
    live = LiveCurves(tmp_path, min_interval_s=30.0, max_share=0.1, clock=clock)
    live.observe("train", {"step": 1})  # too early for a train-record draw
    clock.t = 5.0
    live.observe("val", {"step": 2})  # a val record draws at once ...
    clock.t = 8.0
    live.observe("classifier_val", {"step": 1})  # ... but then waits 1 s / 0.1 = 10 s
    clock.t = 16.5
    live.observe("classifier_val", {"step": 2})
    clock.t = 40.0
    live.observe("train", {"step": 3})  # 22.5 s since the last draw: not yet for a train record
    clock.t = 48.0
    live.observe("train", {"step": 4})  # 30.5 s: now
    live.observe("nonfinite", {"step": 5})
    live.close()
    assert draws == [(5.0, [""]), (16.5, ["classifier_"]), (48.0, [""]), (49.0, None)]


def test_a_failed_draw_is_one_warning_and_never_stops_training(tmp_path, monkeypatch, capsys):
    def broken(stage_dir, prefixes=None, **kw):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(curves, "write_curves", broken)
    live = LiveCurves(tmp_path, min_interval_s=0.0, max_share=1.0)
    live.observe("val", {"step": 1})
    live.observe("val", {"step": 2})
    live.close()
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(f"warning: {tmp_path / 'curves.png'}: not drawn (OSError")
    assert "drpose-pipeline plot" in err[0] and live.failed and live.draws >= 2  # close drew too


def test_a_training_stage_writes_curves_during_and_at_the_end(tmp_path):
    """train_loop through a stage logger: at the end curves.png / metrics.csv cover every step;
    a val every 4 steps triggers live draws when drawing is allowed at once."""
    torch.manual_seed(0)
    model = nn.Linear(3, 1)
    data = [{"x": torch.randn(3), "y": torch.randn(1)} for _ in range(8)]

    def loss_fn(net, b):
        err = net(b["x"]) - b["y"]
        return (err ** 2).mean(), {"abs": err.abs().mean()}

    live = LiveCurves(tmp_path, min_interval_s=0.0, max_share=1.0)
    seen_rows = []
    real = curves.write_curves

    def spy(stage_dir, prefixes=None, **kw):
        out = real(stage_dir, prefixes, **kw)
        seen_rows.append(len(_rows(Path(stage_dir) / "metrics.csv")))
        return out

    curves.write_curves = spy
    try:
        log = JsonlLogger(tmp_path / "log.jsonl", stage="prior", mirrors=[live])
        tc = TrainConfig(steps=8, batch_size=4, lr=1e-2, log_every=2, val_every=4, checkpoint_every=4, num_workers=0)
        train_loop(model, loss_fn, data, tc, tmp_path, val_fn=lambda m: {"loss": 1.0, "mae": 0.5}, log=log,
                   progress=False)
        log.close()
    finally:
        curves.write_curves = real
    rows = _rows(tmp_path / "metrics.csv")
    assert [int(r["step"]) for r in rows] == [2, 4, 6, 8]
    assert rows[1]["val/mae"] == "0.5" and rows[-1]["val/loss"] == "1.0" and float(rows[0]["train/abs"]) > 0
    assert seen_rows[0] < 4 and seen_rows[-1] == 4  # drawn while training, then complete
    assert (tmp_path / "curves.png").read_bytes()[:4] == b"\x89PNG"


def test_runner_draws_training_stages_only_and_plot_redraws(tmp_path):
    cfg = PipelineConfig.model_validate({"name": "unit", "device": "cpu"})

    def body(ctx):
        if ctx.stage in ("prior", "segment"):
            for step in (1, 2):
                ctx.log("train", step=step, epoch=0, lr=0.1, samples_per_s=3.0, loss=1.0 / step)
            ctx.log("val", step=2, epoch=0, loss=0.7)
        if ctx.stage == "segment":
            ctx.log("classifier_train", step=1, epoch=0, lr=0.1, samples_per_s=3.0, loss=2.0)
        ctx.log("work", value=1)
        return {}

    run_dir = tmp_path / "runs" / "unit"
    run_stages(cfg, run_dir, STAGES, registry={s: body for s in STAGES})
    assert len(_rows(run_dir / "prior" / "metrics.csv")) == 2
    assert (run_dir / "segment" / "classifier" / "curves.png").is_file()
    assert not (run_dir / "data" / "curves.png").exists() and not (run_dir / "evaluate" / "metrics.csv").exists()
    assert not (run_dir / "completion" / "curves.png").exists()  # a training stage that logged no records

    (run_dir / "prior" / "curves.png").unlink()
    r = cli.invoke(app, ["plot", "unit", "--runs-root", str(tmp_path / "runs"), "--stage", "prior"])
    assert r.exit_code == 0, r.output
    assert "to step 2: 2 train, 1 val records" in r.output and (run_dir / "prior" / "curves.png").is_file()
    r = cli.invoke(app, ["plot", str(run_dir)])
    assert r.exit_code == 0 and r.output.count("wrote") == 3  # prior, segment, segment/classifier
    for args, words in ((["plot", str(run_dir), "--stage", "evaluate"], "--stage evaluate: not a training stage"),
                        (["plot", str(run_dir), "--stage", "registration"], "no training records to plot"),
                        (["plot", str(tmp_path / "nothing")], "not a run directory")):
        r = cli.invoke(app, args)
        assert r.exit_code == 2 and words in r.output and "Traceback" not in r.output


def test_tensorboard_asked_for_but_missing_is_one_line(tmp_path, capsys, monkeypatch):
    monkeypatch.setattr(curves, "tensorboard_problem", lambda: "tensorboard: true, but it does not import")
    cfg = PipelineConfig.model_validate({"name": "unit", "device": "cpu", "tensorboard": True})
    run_stages(cfg, tmp_path / "unit", ["data", "prior"], registry={s: (lambda ctx: {}) for s in STAGES})
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["warning: tensorboard: true, but it does not import"]
    cfg = PipelineConfig.model_validate({"name": "unit2", "device": "cpu"})  # not asked for: no word
    run_stages(cfg, tmp_path / "unit2", ["data", "prior"], registry={s: (lambda ctx: {}) for s in STAGES})
    assert capsys.readouterr().err == ""


def test_tensorboard_mirror_writes_prefixed_loops_to_their_folders(tmp_path, monkeypatch):
    written: list[tuple[str, str, float, int]] = []

    class FakeWriter:
        def __init__(self, log_dir, purge_step=None):
            self.log_dir, self.purge_step = log_dir, purge_step
            writers.append(self)

        def add_scalar(self, tag, value, step):
            written.append((self.log_dir, tag, value, step))

        def close(self):
            self.closed = True

    writers: list[FakeWriter] = []
    fake = types.ModuleType("torch.utils.tensorboard")
    fake.SummaryWriter = FakeWriter
    monkeypatch.setitem(sys.modules, "torch.utils.tensorboard", fake)
    assert curves.tensorboard_problem() is None
    tb = curves.TensorBoardMirror(tmp_path)
    tb.observe("classifier_resume", {"step": 4, "epoch": 1})
    tb.observe("classifier_train", {"step": 6, "epoch": 1, "lr": 0.1, "loss": 0.5})
    tb.observe("val", {"step": 2, "epoch": 0, "loss": 0.25})
    tb.observe("render", {"split": "train"})
    tb.close()
    assert (str(tmp_path / "classifier" / "tb"), "train/lr", 0.1, 6) in written
    assert (str(tmp_path / "tb"), "val/loss", 0.25, 2) in written
    assert len(written) == 3 and all(w.closed for w in writers)
    assert [w.purge_step for w in writers] == [4, None]
