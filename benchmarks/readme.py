"""Shared benchmark helpers: machine description, README figure blocks, a run's inputs."""
from __future__ import annotations

import os
import platform
import re
from pathlib import Path


def vector_isa(flags: set[str]) -> str:
    """'AVX-512', 'AVX2 only' or '' from a CPU's /proc/cpuinfo flags: machines of one kind have
    differed in it, and with it in their BLAS kernels and speed (figures compare only within one)."""
    if "avx512f" in flags:
        return "AVX-512"
    return "AVX2 only" if "avx2" in flags else ""


def machine_line() -> str:
    """One line naming the machine: CPU model (and its vector instruction set), cores, RAM, GPU if any."""
    name, flags = None, set()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():  # the first CPU's lines
            key, _, value = line.partition(":")
            if key.strip() == "model name" and name is None:
                name = value.strip()
            elif key.strip() == "flags" and not flags:
                flags = set(value.split())
    except OSError:
        pass
    cpu, isa = name or platform.processor() or platform.machine(), vector_isa(flags)
    cpu = f"{cpu} ({isa})" if isa else cpu
    mem = ""
    try:
        kb = int(Path("/proc/meminfo").read_text().split()[1])
        mem = f", {kb / 2**20:.0f} GiB"
    except (OSError, ValueError, IndexError):
        pass
    gpu = ""
    try:
        import torch

        if torch.cuda.is_available():
            gpu = f", GPU {torch.cuda.get_device_name(0)}"
    except ImportError:
        pass
    return f"{cpu}, {os.cpu_count()} cores{mem}{gpu}"


def replace_block(readme: Path, tag: str, body: str) -> None:
    """Replace the text between ``<!-- tag -->`` and ``<!-- /tag -->`` in ``readme`` (appending if absent)."""
    text = readme.read_text() if readme.exists() else ""
    start, end = f"<!-- {tag} -->", f"<!-- /{tag} -->"
    block = f"{start}\n{body.strip()}\n{end}"
    pat = re.compile(re.escape(start) + r".*?" + re.escape(end), re.S)
    text = pat.sub(lambda m: block, text) if pat.search(text) else text.rstrip() + "\n\n" + block + "\n"
    tmp = readme.with_suffix(".md.tmp")
    tmp.write_text(text)
    os.replace(tmp, readme)


def run_problem(run: Path, split: str, needs: str, hint: str) -> str | None:
    """The error line of a benchmark that reads the trained run ``run``: ``run/needs`` missing
    (``hint`` says what writes it) or the split ``split`` not rendered under ``run/data/``;
    None when both are there."""
    if not (Path(run) / needs).is_file():
        return f"error: {run}: no {needs} ({hint})"
    if not (Path(run) / "data" / split / "dataset.json").is_file():
        return f"error: {run}: no split '{split}' under data/"
    return None
