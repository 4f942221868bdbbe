"""What ``drpose-data validate`` found: failure lines, warnings and counts of what was checked."""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

__all__ = ["ValidationReport"]


@dataclass
class ValidationReport:
    """Outcome of :func:`datagen.validate.validate_dataset`.

    ``failures``: one line per problem (at most ``max_failures`` kept; ``failures_total``
    counts all). ``warnings``: things worth knowing that do not make the dataset invalid.
    ``checked``: how many of each thing were checked.
    """

    root: Path
    failures: list[str] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)
    checked: dict[str, int] = field(default_factory=dict)
    failures_total: int = 0
    max_failures: int = 1000

    @property
    def ok(self) -> bool:
        return self.failures_total == 0

    def fail(self, line: str) -> None:
        self.failures_total += 1
        if len(self.failures) < self.max_failures:
            self.failures.append(line)

    def count(self, key: str, n: int = 1) -> None:
        self.checked[key] = self.checked.get(key, 0) + n

    def summary(self, max_lines: int = 25) -> str:
        c = self.checked
        head = (
            f"{self.root}: {'OK' if self.ok else 'FAILED'} -- "
            f"{c.get('shards', 0)} shards, {c.get('frames', 0)} frames, {c.get('instances', 0)} instances; "
            f"pose fits {c.get('pose_checks', 0)}, surface {c.get('surface_checks', 0)}, "
            f"projection {c.get('projection_checks', 0)} "
            f"(skipped: {c.get('pose_skipped_small', 0)} instances < min pixels for a pose fit, "
            f"{c.get('projection_skipped', 0)} with too few unoccluded projected points)"
        )
        lines = [head]
        if self.failures_total:
            lines.append(f"{self.failures_total} failure(s):")
            lines += [f"  {f}" for f in self.failures[:max_lines]]
            if self.failures_total > max_lines:
                lines.append(f"  ... {self.failures_total - max_lines} more")
        if self.warnings:
            lines.append(f"{len(self.warnings)} warning(s):")
            lines += [f"  {w}" for w in self.warnings[:max_lines]]
        return "\n".join(lines)
