"""Stage name -> stage body, for :func:`pipelines.runner.run_stages`.

The bodies live in :mod:`pipelines.stages`, one module per stage. They are imported when a stage
runs, so ``drpose-pipeline status`` and ``--help`` stay fast and a stage module that is absent
or broken only fails the stage that needs it.
"""
from __future__ import annotations

import importlib
from typing import Any, Callable, Mapping

from pipelines.runner import STAGES, StageContext, StageFn

__all__ = ["STAGE_FUNCTIONS", "build_registry", "stage_function"]

# stage -> (module, function); every function takes (ctx, **options) and returns a dict summary.
STAGE_FUNCTIONS: dict[str, tuple[str, str]] = {
    "data": ("pipelines.stages.data", "run"),
    "prior": ("pipelines.stages.prior", "run"),
    "segment": ("pipelines.stages.segment", "run"),
    "completion": ("pipelines.stages.completion", "run"),
    "deformation": ("pipelines.stages.deformation", "run"),
    "registration": ("pipelines.stages.registration", "run"),
    "evaluate": ("pipelines.stages.evaluate", "run"),
}
# Options each body accepts (others are not passed to it).
_OPTIONS: dict[str, tuple[str, ...]] = {
    "data": ("workers", "progress"),
    "prior": ("progress",),
    "segment": ("progress",),
    "completion": ("progress",),
    "deformation": ("progress",),
    "registration": ("progress",),
    "evaluate": ("progress",),
}


def stage_function(stage: str) -> Callable[..., Any]:
    """Import and return the body of ``stage``."""
    if stage not in STAGE_FUNCTIONS:
        raise KeyError(f"unknown stage '{stage}' (stages: {', '.join(STAGES)})")
    module, name = STAGE_FUNCTIONS[stage]
    return getattr(importlib.import_module(module), name)


def build_registry(*, workers: int = 1, progress: bool = True,
                   overrides: Mapping[str, StageFn] | None = None) -> dict[str, StageFn]:
    """Registry for :func:`~pipelines.runner.run_stages`.

    Args:
        workers: rendering processes of the data stage (the result does not depend on it).
        progress: progress bars in rendering, training and evaluation.
        overrides: stage -> body replacing the default one (e.g. the ablation's joint baseline).
    """
    given = {"workers": workers, "progress": progress}

    def body(stage: str) -> StageFn:
        def call(ctx: StageContext):
            opts = {k: given[k] for k in _OPTIONS[stage]}
            return stage_function(stage)(ctx, **opts)

        call.__name__ = f"run_{stage}"
        return call

    reg: dict[str, StageFn] = {s: body(s) for s in STAGES}
    reg.update(dict(overrides or {}))
    return reg
