"""Distractor shapes (category 0): simple seeded primitives in the canonical frame."""
from __future__ import annotations

import numpy as np
import trimesh


def distractor_mesh(seed: int) -> trimesh.Trimesh:
    """A box, cylinder, capsule or blob with random proportions; bbox centred, diagonal 1."""
    rng = np.random.default_rng(seed)
    kind = int(rng.integers(4))
    a, b, c = rng.uniform(0.3, 1.0, size=3)
    if kind == 0:
        m = trimesh.creation.box((a, b, c))
    elif kind == 1:
        m = trimesh.creation.cylinder(radius=a / 2, height=b, sections=24)
        m.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, [1, 0, 0]))
    elif kind == 2:
        m = trimesh.creation.capsule(height=b, radius=a / 3, count=[12, 12])
    else:
        m = trimesh.creation.icosphere(subdivisions=2, radius=0.5)
        m.apply_scale([a, b, c])
    lo, hi = m.bounds
    m.apply_translation(-(lo + hi) / 2)
    m.apply_scale(1.0 / np.linalg.norm(hi - lo))
    return m


def distractor_keys(seed: int, count: int) -> list[tuple[str, int]]:
    """(key, mesh seed) for ``count`` distractors drawn from the dataset seed."""
    seeds = np.random.SeedSequence([seed, 0xD157]).generate_state(count)
    return [(f"distractor-{i:03d}", int(s)) for i, s in enumerate(seeds)]
