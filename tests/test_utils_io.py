"""drpose.utils.io helpers that are not covered by the writers' own tests."""
from __future__ import annotations

from drpose.utils.io import natural_key


def test_natural_key_orders_digit_runs_as_numbers():
    names = ["frame_10", "frame_2", "frame_1b", "frame_1", "img", "scene_3_10", "scene_3_9", "007", "10"]
    assert sorted(names, key=natural_key) == ["007", "10", "frame_1", "frame_1b", "frame_2", "frame_10", "img",
                                               "scene_3_9", "scene_3_10"]
