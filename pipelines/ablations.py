"""The ablation variants of ``drpose-pipeline ablate`` (docs/pipeline.md, "Ablations"): one table
that the config's type, :mod:`pipelines.ablate`, the command's help and the docs follow.
Import-light on purpose: the command line builds its help text from it.
"""
from __future__ import annotations

from typing import NamedTuple

__all__ = ["AblationVariant", "ABLATIONS", "ABLATION_VARIANTS"]


class AblationVariant(NamedTuple):
    """An ablation variant (docs/pipeline.md, "Ablations"; :mod:`pipelines.ablate` makes the change).

    ``name``: its key in ``ablate.variants``; ``label``: its row in ablation.md; ``change``: the
    change that ablation.md lists (``{categories}``: the run's categories); ``description`` and
    ``paper``: its row of the docs table.
    """

    name: str
    label: str
    change: str
    description: str
    paper: str


ABLATIONS = (
    AblationVariant("no_completion", "w/o completion", "deformation.completion_categories: []",
                    "`deformation.completion_categories: []`", "Ours_w/o, Tables II–III"),
    AblationVariant("completion_all", "completion on every category",
                    "completion.enabled_categories = deformation.completion_categories = {categories}",
                    "completion trained on and used for every category", "§4.4 (four categories are best)"),
    AblationVariant("no_scaling", "w/o scaling factors", "registration.scaling_factors: false",
                    "`registration.scaling_factors: false` (retrains registration only)", "Table IV"),
    AblationVariant("joint", "joint single-stage", "deformation + registration trained together (summed losses)",
                    "single-stage baseline: deformation and registration nets trained together, one optimiser on "
                    "the summed losses, `ablate.joint_train` over the deformation stage's recipe (SGPA-style)",
                    "Table I"),
)
ABLATION_VARIANTS = tuple(v.name for v in ABLATIONS)
