"""Checkpoint helper: round trips for every network, weights_only loading, clear errors."""
from __future__ import annotations

import pytest
import torch

from drpose.models import (
    MODEL_REGISTRY,
    CheckpointError,
    CheckpointNotFoundError,
    CompletionConfig,
    CompletionNet,
    DeformationConfig,
    DeformationNet,
    ShapePriorAE,
    ShapePriorConfig,
    build_from_checkpoint,
    load_checkpoint,
    normalize_points,
    save_checkpoint,
)


pytestmark = pytest.mark.usefixtures("one_thread")


def _nets():
    torch.manual_seed(0)
    return [
        ("prior", ShapePriorAE(ShapePriorConfig.preset("small", num_points=64))),
        ("completion", CompletionNet(CompletionConfig.preset("small"))),
        ("deformation", DeformationNet(DeformationConfig.preset("small", num_categories=2))),
    ]


def _run(kind, net):
    g = torch.Generator().manual_seed(7)
    with torch.no_grad():
        if kind == "prior":
            return net(torch.randn(2, 50, 3, generator=g)).points
        if kind == "completion":
            return net(normalize_points(torch.randn(2, 40, 3, generator=g))[0]).fine
        pts, prior = torch.randn(2, 40, 3, generator=g) * 0.1, torch.randn(2, 64, 3, generator=g) * 0.2
        return net(pts, prior, torch.tensor([0, 1])).deformed


@pytest.mark.parametrize("index", [0, 1, 2])
def test_round_trip_identical_outputs(tmp_path, index):
    kind, net = _nets()[index]
    net.eval()
    path = tmp_path / "sub" / f"{kind}.pt"
    save_checkpoint(path, net, net.config, kind, extra={"epoch": 3, "metrics": {"cd": 0.5}, "steps": [1, 2]})
    assert path.is_file()
    assert not [p for p in path.parent.iterdir() if p.name.startswith(".tmp-")]
    rebuilt, ckpt = build_from_checkpoint(path, MODEL_REGISTRY)
    assert type(rebuilt) is type(net) and not rebuilt.training
    assert rebuilt.config == net.config
    assert ckpt["extra"] == {"epoch": 3, "metrics": {"cd": 0.5}, "steps": [1, 2]}
    assert torch.equal(_run(kind, rebuilt), _run(kind, net))


def test_layout_is_weights_only_loadable(tmp_path):
    kind, net = _nets()[2]
    opt = torch.optim.Adam(net.parameters())
    net(torch.randn(1, 30, 3), torch.randn(1, 40, 3), torch.tensor([1])).deformed.sum().backward()
    opt.step()
    path = tmp_path / "d.pt"
    save_checkpoint(path, net, net.config, kind, extra={"optimizer": opt.state_dict()})
    raw = torch.load(path, weights_only=True)  # no custom classes pickled
    assert raw["format"] == "drpose-checkpoint" and raw["version"] == 1
    assert raw["kind"] == "deformation" and raw["config_class"] == "DeformationConfig"
    assert raw["config"] == net.config.model_dump(mode="json")
    assert set(raw["state_dict"]) == set(net.state_dict())
    assert all(t.device.type == "cpu" for t in raw["state_dict"].values())
    assert "state" in raw["extra"]["optimizer"]
    opt.load_state_dict(load_checkpoint(path)["extra"]["optimizer"])


def test_wrappers_are_unwrapped(tmp_path):
    _, net = _nets()[0]
    path = tmp_path / "p.pt"
    save_checkpoint(path, torch.nn.DataParallel(net), net.config, "prior")
    keys = load_checkpoint(path)["state_dict"].keys()
    assert not any(k.startswith("module.") for k in keys)
    # a (config class, factory) registry entry works too
    model, _ = build_from_checkpoint(path, {"prior": (ShapePriorConfig, ShapePriorAE)})
    assert isinstance(model, ShapePriorAE)


def test_errors(tmp_path):
    _, net = _nets()[0]
    with pytest.raises(CheckpointNotFoundError, match="not found"):
        load_checkpoint(tmp_path / "missing.pt")
    assert issubclass(CheckpointNotFoundError, FileNotFoundError)
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a checkpoint at all")
    with pytest.raises(CheckpointError, match="corrupt"):
        load_checkpoint(bad)
    foreign = tmp_path / "foreign.pt"
    torch.save({"weights": torch.zeros(2)}, foreign)
    with pytest.raises(CheckpointError, match="not a drpose checkpoint"):
        load_checkpoint(foreign)
    good = tmp_path / "good.pt"
    save_checkpoint(good, net, net.config, "prior")
    with pytest.raises(CheckpointError, match="expected a 'completion' checkpoint, found 'prior'"):
        load_checkpoint(good, kind="completion")
    with pytest.raises(CheckpointError, match="expected a 'deformation'"):
        build_from_checkpoint(good, MODEL_REGISTRY, kind="deformation")
    with pytest.raises(CheckpointError, match="no network registered"):
        build_from_checkpoint(good, {"completion": CompletionNet})
    with pytest.raises(CheckpointError, match="does not match"):
        build_from_checkpoint(good, {"prior": (CompletionConfig, CompletionNet)})
    truncated = tmp_path / "trunc.pt"
    truncated.write_bytes(good.read_bytes()[:200])
    with pytest.raises(CheckpointError, match="corrupt"):
        load_checkpoint(truncated)
    # weights that do not fit the stored config
    ckpt = load_checkpoint(good)
    ckpt["config"]["latent_dim"] = 64
    torch.save(ckpt, tmp_path / "mismatch.pt")
    with pytest.raises(CheckpointError, match="do not fit"):
        build_from_checkpoint(tmp_path / "mismatch.pt", MODEL_REGISTRY)
    ckpt["config"]["latent_dimension"] = 64
    torch.save(ckpt, tmp_path / "badcfg.pt")
    with pytest.raises(CheckpointError, match="unknown key"):
        build_from_checkpoint(tmp_path / "badcfg.pt", MODEL_REGISTRY)


def test_unsafe_extra_rejected_before_writing(tmp_path):
    _, net = _nets()[0]
    path = tmp_path / "x.pt"
    with pytest.raises(TypeError, match="weights_only"):
        save_checkpoint(path, net, net.config, "prior", extra={"obj": object()})
    with pytest.raises(TypeError, match="StrictModel"):
        save_checkpoint(path, net, {"latent_dim": 3}, "prior")
    with pytest.raises(ValueError, match="kind"):
        save_checkpoint(path, net, net.config, "")
    assert not path.exists() and not list(tmp_path.iterdir())


def test_overwrite_is_atomic_replacement(tmp_path):
    _, net = _nets()[0]
    path = tmp_path / "p.pt"
    save_checkpoint(path, net, net.config, "prior", extra={"epoch": 1})
    save_checkpoint(path, net, net.config, "prior", extra={"epoch": 2})
    assert load_checkpoint(path)["extra"]["epoch"] == 2
    assert [p.name for p in tmp_path.iterdir()] == ["p.pt"]


class _Foreign:
    pass


def _runs_code():
    import os

    class RunsCode:
        def __reduce__(self):
            return (os.system, ("true",))

    return RunsCode()


def test_corrupt_checkpoint_errors_name_the_file_without_torch_advice(tmp_path):
    """torch's 'retry with weights_only=False' is wrong for a corrupt file and unsafe for a foreign one."""
    _, net = _nets()[0]
    good = tmp_path / "good.pt"
    save_checkpoint(good, net, net.config, "prior")
    cases = {
        "garbage.pt": (lambda p: p.write_bytes(b"not a checkpoint at all"), "Unsupported operand"),
        "trunc.pt": (lambda p: p.write_bytes(good.read_bytes()[:300]), "failed finding central directory"),
        "empty.pt": (lambda p: p.write_bytes(b""), "unexpected end of file"),
        "foreign.pt": (lambda p: torch.save({"x": _Foreign()}, p), "_Foreign"),
        "code.pt": (lambda p: torch.save({"x": _runs_code()}, p), "system"),
    }
    for name, (make, reason) in cases.items():
        path = tmp_path / name
        make(path)
        with pytest.raises(CheckpointError) as ei:
            load_checkpoint(path)
        msg = str(ei.value)
        assert msg.startswith(f"{path}: cannot read checkpoint") and reason in msg, msg
        assert "\n" not in msg and "weights_only" not in msg and "Please" not in msg, msg


def test_disk_full_while_saving_is_an_oserror_naming_the_file(tmp_path, monkeypatch):
    import errno
    import os

    _, net = _nets()[0]
    path = tmp_path / "model.pt"
    save_checkpoint(path, net, net.config, "prior", extra={"epoch": 1})

    def full(fd):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(os, "fsync", full)
    with pytest.raises(OSError) as ei:
        save_checkpoint(path, net, net.config, "prior", extra={"epoch": 2})
    assert ei.value.errno == errno.ENOSPC and ei.value.filename == str(path)
    monkeypatch.undo()
    assert load_checkpoint(path)["extra"]["epoch"] == 1  # the finished checkpoint is intact
    assert [p.name for p in tmp_path.iterdir()] == ["model.pt"]  # no temporary file left
