"""benchmarks/bench_cross_eval.py's run folder of links (one run's networks on another's split)."""
from __future__ import annotations

import pytest

from benchmarks.bench_cross_eval import link_run


def _run(root, stages):
    root.mkdir(parents=True)
    for s in stages:
        (root / s).mkdir()
    (root / "inference.json").write_text("{}")
    return root


def test_link_run_takes_data_from_one_run_and_networks_from_the_other(tmp_path):
    nets = _run(tmp_path / "nets", ["data", "prior", "completion", "deformation", "registration"])
    data = _run(tmp_path / "other", ["data", "prior", "segment"])
    out = tmp_path / "cross"
    link_run(nets, data, out)
    assert (out / "data").resolve() == (data / "data").resolve()
    for s in ("prior", "completion", "deformation", "registration", "inference.json"):
        assert (out / s).resolve() == (nets / s).resolve(), s
    assert not (out / "segment").exists()  # --nets has none: the other run's is not taken
    link_run(nets, data, out)  # again: the same links are kept
    (out / "data").unlink()
    (out / "data").mkdir()
    with pytest.raises(SystemExit, match=r"cross/data: exists and is not a link"):
        link_run(nets, data, out)
