"""Under torchrun the data stage renders with every rank: 2 gloo ranks write the dataset 1 rank writes."""
from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
from pathlib import Path

os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

from pipelines.config import PipelineConfig  # noqa: E402
from pipelines.registry import build_registry  # noqa: E402
from pipelines.runner import run_stages  # noqa: E402

REPO = Path(__file__).resolve().parents[1]

# 6 + 2 frames of 64x48, one frame a shard: each rank renders several shards of each split
DATA = {
    "seed": 5, "frames": {"train": 6, "val": 2}, "frames_per_shard": 1,
    "categories": [{"name": "can", "symmetry": "y", "models": 2}, {"name": "camera", "models": 2}],
    "camera": {"width": 64, "height": 48, "fx": 57.75, "fy": 57.75, "cx": 31.5, "cy": 23.5},
    "scene": {"objects": [1, 2], "distractors": [0, 1]},
    "meshes": {"val_fraction": 0.5},
    "render": {"completion_points": 256},
}  # fmt: skip

RANK_SCRIPT = """
import json, sys
from pipelines.config import PipelineConfig
from pipelines.registry import build_registry
from pipelines.runner import run_stages
from pipelines.training import cleanup_distributed, setup_distributed

cfg = PipelineConfig.model_validate(json.loads(sys.argv[1]))
info = setup_distributed("cpu")
assert info.world_size == 2, info
try:
    run_stages(cfg, sys.argv[2], ["data"], registry=build_registry(progress=False))
finally:
    cleanup_distributed()
"""


def _config() -> dict:
    return {"name": "dist", "device": "cpu", "threads": 1, "data": DATA}


def _files(split_dir: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(split_dir.iterdir()) if p.is_file()}


def _metrics(run_dir: Path) -> dict:
    m = json.loads((run_dir / "data" / "metrics.json").read_text())
    for split in m.values():
        split.pop("seconds")
    return m


def test_two_gloo_ranks_write_the_dataset_one_rank_writes(tmp_path):
    one, two = tmp_path / "one", tmp_path / "two"
    run_stages(PipelineConfig.model_validate(_config()), one, ["data"], registry=build_registry(progress=False))

    # The two ranks get torchrun's environment directly (torchrun's agent process would only add
    # its start-up time): env:// rendezvous on a free local port, gloo on CPU.
    script = tmp_path / "rank.py"
    script.write_text(RANK_SCRIPT)
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    base = {**os.environ, "PYTHONPATH": str(REPO), "OMP_NUM_THREADS": "1", "PYOPENGL_PLATFORM": "egl",
            "MASTER_ADDR": "127.0.0.1", "MASTER_PORT": str(port), "WORLD_SIZE": "2", "LOCAL_WORLD_SIZE": "2"}
    ranks = [subprocess.Popen([sys.executable, str(script), json.dumps(_config()), str(two)], cwd=REPO,
                              env={**base, "RANK": str(k), "LOCAL_RANK": str(k)}, stdout=subprocess.PIPE,
                              stderr=subprocess.STDOUT, text=True) for k in range(2)]
    try:
        outputs = [p.communicate(timeout=300)[0] for p in ranks]
    finally:
        for p in ranks:
            p.kill()
    for k, (p, out) in enumerate(zip(ranks, outputs)):
        assert p.returncode == 0, f"rank {k}:\n{out[-3000:]}"

    for split in ("train", "val"):
        a, b = _files(one / "data" / split), _files(two / "data" / split)
        assert sorted(a) == sorted(b)
        assert len([n for n in a if n.endswith(".h5")]) == DATA["frames"][split]
        for name in a:  # shards, sidecars and dataset.json: the same bytes
            assert a[name] == b[name], f"{split}/{name} differs"
        assert json.loads(b["dataset.json"])["complete"] is True
    assert _metrics(one) == _metrics(two)
    assert _metrics(two)["train"]["shards_written"] == 6  # summed over the ranks
    # the stage ran with two ranks (rank 0 alone could not have completed the split: it renders
    # only the even shards) and is done
    records = [json.loads(line) for line in (two / "data" / "log.jsonl").read_text().splitlines()]
    assert {rec["ranks"] for rec in records if rec["event"] == "split"} == {2}
    assert json.loads((two / "data" / "DONE.json").read_text())["summary"]["val"]["shards_written"] == 2
