"""The docs against the code: docs/pipeline.md's defaults table is the config's defaults, and the
custom-category tutorial's `config validate` behaves as docs/custom-categories.md says."""
from __future__ import annotations

import re
from pathlib import Path

from typer.testing import CliRunner

from pipelines.cli import app
from pipelines.config import PipelineConfig

from test_pipeline_stages import _widget_meshes

cli = CliRunner()
ROOT = Path(__file__).resolve().parents[1]
EXAMPLE = ROOT / "configs" / "custom-example.yaml"


def test_defaults_table_is_the_configs_defaults():
    text = (ROOT / "docs" / "pipeline.md").read_text()
    table = text[text.index("### Defaults and where they come from"):text.index("SGPA creates a new Adam")]
    rows = {m.group(1): m.groups()[1:] for m in
            re.finditer(r"^\| (\w+) \| ([^|]+) \| [^|]+ \| (\d+) \| ([\d ]+)[^|]*\|", table, re.M)}
    defaults = PipelineConfig(name="x")
    assert set(rows) == {"prior", "completion", "deformation", "registration"}
    for stage, (optimiser, batch, steps) in rows.items():
        train = getattr(defaults, stage).train
        assert int(batch) == train.batch_size and int(steps.replace(" ", "")) == train.steps, stage
        name, lr = optimiser.split()[:2]
        assert name.lower() == train.optimizer and float(lr.rstrip(",")) == train.lr, stage


def test_tutorial_validate_names_the_missing_folder_then_passes_with_meshes(tmp_path):
    doc = (ROOT / "docs" / "custom-categories.md").read_text()
    assert "drpose-pipeline config validate -c configs/custom-example.yaml" in doc
    assert "python -c" not in doc  # the one-liner it replaces
    r = cli.invoke(app, ["config", "validate", "-c", str(EXAMPLE)])
    assert r.exit_code == 2 and "data.categories: category 'power_drill': mesh folder" in r.output
    folders = []
    for i, name in enumerate(("power_drill", "spray_bottle", "thermos")):
        _widget_meshes(tmp_path / name, n=5)
        folders.append(f"data.categories.{i}.folder={tmp_path / name}")
    r = cli.invoke(app, ["config", "validate", "-c", str(EXAMPLE), *folders])
    assert r.exit_code == 0, r.output
    assert "meshes: power_drill: 5 folder (4 train, 1 held out)" in r.output
