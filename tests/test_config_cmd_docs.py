"""The docs against the code: docs/pipeline.md's defaults table is the config's defaults, and the
custom-category tutorial's `config validate` behaves as docs/custom-categories.md says."""
from __future__ import annotations

import re
from pathlib import Path

from typer.testing import CliRunner

from datagen.config import RenderConfig
from pipelines.cli import app
from pipelines.config import EvaluateStage, PipelineConfig, load_pipeline_config

from test_pipeline_stages import _widget_meshes

cli = CliRunner()
ROOT = Path(__file__).resolve().parents[1]
EXAMPLE = ROOT / "configs" / "custom-example.yaml"


def test_defaults_table_is_the_configs_defaults():
    text = (ROOT / "docs" / "pipeline.md").read_text()
    table = text[text.index("### Defaults and where they come from"):text.index("SGPA creates a new Adam")]
    rows = {m.group(1): m.groups()[1:] for m in
            re.finditer(r"^\| ([\w.]+) \| ([^|]+) \| [^|]+ \| (\d+) \| ([\d ]+)[^|]*\|", table, re.M)}
    defaults = PipelineConfig(name="x")
    assert set(rows) == {"prior", "completion", "deformation", "registration", "segment", "segment.classifier"}
    for stage, (optimiser, batch, steps) in rows.items():
        section = defaults
        for part in stage.split("."):
            section = getattr(section, part)
        train = section.train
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


def _table_rows(text: str) -> list[str]:
    return [line for line in text.splitlines() if line.startswith("| `")]


def test_config_tables_list_every_key():
    """pipeline.md's sections table has every top-level key and every evaluate key (vis_worst);
    datagen.md's table every render key (egl_devices); the data row points at the machine setting."""
    rows = _table_rows((ROOT / "docs" / "pipeline.md").read_text())
    firsts = " ".join(r.split(" | ")[0] for r in rows)
    for key in PipelineConfig.model_fields:
        assert f"`{key}`" in firsts or f"`{key}." in firsts, key  # e.g. tensorboard, or ablate.variants
    evaluate = next(r for r in rows if r.startswith("| `evaluate` |"))
    for key in EvaluateStage.model_fields:
        assert f"`{key}`" in evaluate, key
    data = next(r for r in rows if r.startswith("| `data` |"))
    assert "`render.egl_devices`" in data
    datagen = " ".join(r.split(" | ")[0] for r in _table_rows((ROOT / "docs" / "datagen.md").read_text()))
    for key in RenderConfig.model_fields:
        assert f"`render.{key}`" in datagen, key


def test_override_examples_in_the_docs_load():
    """Every `drpose-pipeline ... -c configs/X KEY=VALUE ...` line of the docs gives a valid config."""
    found = 0
    for doc in ("pipeline.md", "custom-categories.md", "datagen.md"):
        text = (ROOT / "docs" / doc).read_text().replace("\n", " ")
        for m in re.finditer(r"drpose-pipeline [a-z ]+?-c (configs/[\w.-]+\.yaml)((?: [\w.]+=[^\s`]+)+)", text):
            overrides = m.group(2).split()
            cfg = load_pipeline_config(ROOT / m.group(1), overrides)
            assert cfg.name, m.group(0)
            found += 1
    assert found >= 2  # pipeline.md's `all` example and the tutorial's `config show`


def test_render_override_example_in_datagen_md_loads():
    from datagen.config import load_data_config

    text = (ROOT / "docs" / "datagen.md").read_text()
    m = re.search(r"drpose-data render +--config (configs/[\w.-]+\.yaml) --out \S+((?: [\w.]+=[^\s`]+)+)", text)
    assert m, "datagen.md shows render with KEY=VALUE overrides"
    cfg = load_data_config(ROOT / m.group(1), m.group(2).split())
    assert cfg.frames["train"] == 200 and cfg.render.egl_devices == [0, 1]
