"""Layer 1 of ``drpose-data validate``: ``dataset.json`` and the files beside it.

``dataset.json`` parses and has the keys of ``drpose.data.format.MANIFEST_KEYS`` with their
types and documented values (docs/shard-format.md); every listed shard exists and matches its
sha256 (and its sidecar, if any); no unlisted ``shard-*.h5`` lies beside them.
"""
from __future__ import annotations

import re
from pathlib import Path
from typing import Any

import numpy as np

from drpose.data.format import (
    MANIFEST, MANIFEST_KEYS, SHARD_GLOB, SHARD_RE, SUPPORTED_FORMAT_VERSIONS, ShardFormatError, format_problems,
    read_manifest, sha256_file, sidecar_path,
)

from .report import ValidationReport

__all__ = ["DatasetError", "check_digest", "check_files", "check_manifest", "load_manifest", "manifest_problems",
           "parse_frames"]


class DatasetError(ValueError):
    """The dataset directory or its dataset.json cannot be used at all."""


def load_manifest(root: Path, *, check_format: bool = False) -> dict[str, Any]:
    """Read ``root/dataset.json`` (:func:`drpose.data.format.read_manifest`).

    check_format: also refuse another format or version (the validator reports those as lines).

    Raises:
        DatasetError: naming the file: missing, unreadable or not a JSON object.
    """
    try:
        return read_manifest(root, check_format=check_format)
    except ShardFormatError as e:
        raise DatasetError(str(e)) from None


def _is_int(x) -> bool:
    return isinstance(x, int) and not isinstance(x, bool)


def check_manifest(meta: dict[str, Any]) -> list[str]:
    """Problems with a parsed dataset.json (empty list = fine). Pure function."""
    return manifest_problems(meta)[0]


def manifest_problems(meta: dict[str, Any]) -> tuple[list[str], bool]:
    """(problems, fatal): fatal when the shards cannot be interpreted at all."""
    dj = MANIFEST
    p = [f"{dj}: {why}" for why in format_problems(meta)]
    if meta.get("format_version") not in SUPPORTED_FORMAT_VERSIONS:
        return p, True  # the rest of the layout may differ; stop here
    for key, typ in MANIFEST_KEYS.items():
        if key in ("format", "format_version"):
            continue  # checked above
        if key not in meta:
            p.append(f"{dj}: missing key '{key}'")
        elif typ is int and not _is_int(meta[key]) or typ is not int and not isinstance(meta[key], typ):
            p.append(f"{dj}: '{key}' must be {typ.__name__}, got {type(meta[key]).__name__}")
    if p:
        return p, True
    if meta["split"] not in ("train", "val", "test"):
        p.append(f"{dj}: split {meta['split']!r} is not one of train, val, test")
    cats = meta["categories"]
    for i, c in enumerate(cats):
        if not isinstance(c, dict) or set(c) < {"id", "name", "symmetry"}:
            p.append(f"{dj}: categories[{i}] must have id, name, symmetry")
            continue
        if c["id"] != i + 1:
            p.append(f"{dj}: categories[{i}] has id {c['id']!r}, expected {i + 1} (1-based, in order)")
        if c["symmetry"] not in ("none", "y"):
            p.append(f"{dj}: categories[{i}] ({c.get('name')}) symmetry {c['symmetry']!r} is not none or y")
    names = [c.get("name") for c in cats if isinstance(c, dict)]
    if len(set(names)) != len(names):
        p.append(f"{dj}: duplicate category names {names}")
    fatal = False
    try:
        Kf = np.asarray(meta["intrinsics"], np.float64)
        if Kf.shape != (3, 3) or not np.all(np.isfinite(Kf)):
            raise ValueError
        if not (Kf[0, 0] > 0 and Kf[1, 1] > 0 and Kf[1, 0] == 0 and Kf[2, 0] == 0 and Kf[2, 1] == 0 and Kf[2, 2] == 1):
            p.append(f"{dj}: intrinsics {Kf.tolist()} is not [[fx,0,cx],[0,fy,cy],[0,0,1]] with fx, fy > 0")
            fatal = True
    except (TypeError, ValueError):
        p.append(f"{dj}: intrinsics must be a 3x3 list of numbers, got {meta['intrinsics']!r}")
        fatal = True
    size = meta["image_size"]
    if len(size) != 2 or not all(_is_int(v) and v > 0 for v in size):
        p.append(f"{dj}: image_size must be [W, H] positive integers, got {size!r}")
        fatal = True
    if meta["num_frames"] < 0 or meta["frames_per_shard"] < 1:
        p.append(f"{dj}: num_frames must be >= 0 and frames_per_shard >= 1")
    p += _shard_list_problems(meta)
    if not meta["complete"]:
        p.append(
            f"{dj}: complete is false ({len(meta['shards'])} shards listed; other partitions pending or rendering "
            "interrupted: rerun drpose-data render to finish)"
        )
    for key, m in meta["models"].items():
        if not isinstance(m, dict) or not {"category", "source", "split"} <= set(m):
            p.append(f"{dj}: models[{key!r}] must have category, source, split")
    return p, fatal


def _shard_list_problems(meta: dict[str, Any]) -> list[str]:
    """Problems of ``shards``: plain unique names, frame ranges that tile the split, sha256 digests."""
    p: list[str] = []
    expect_first = 0
    files = set()
    for i, sh in enumerate(meta["shards"]):
        where = f"{MANIFEST}: shards[{i}]"
        if not isinstance(sh, dict) or set(sh) < {"file", "first_frame", "frames", "sha256"}:
            p.append(f"{where} must have file, first_frame, frames, sha256")
            continue
        f = sh["file"]
        if not isinstance(f, str) or not SHARD_RE.match(f):
            p.append(f"{where}: file {f!r} is not a plain shard-NNNNN.h5 name")
        elif f in files:
            p.append(f"{where}: {f} is listed twice")
        files.add(f)
        if not (_is_int(sh["frames"]) and 1 <= sh["frames"] <= meta["frames_per_shard"]):
            p.append(f"{where} ({f}): frames {sh['frames']!r} not in 1..frames_per_shard={meta['frames_per_shard']}")
        ff = sh["first_frame"]
        if meta["complete"] and ff != expect_first:
            p.append(f"{where} ({f}): first_frame {ff!r}, expected {expect_first} (shards are contiguous)")
        elif not meta["complete"] and not (_is_int(ff) and ff >= expect_first and ff % meta["frames_per_shard"] == 0):
            p.append(f"{where} ({f}): first_frame {ff!r} is not an ascending multiple of frames_per_shard")
        if _is_int(sh["frames"]):
            expect_first = (ff if _is_int(ff) else expect_first) + sh["frames"]
            if not meta["complete"] and _is_int(ff) and sh["frames"] != min(meta["frames_per_shard"], meta["num_frames"] - ff):
                p.append(f"{where} ({f}): frames {sh['frames']} does not fit first_frame {ff} and num_frames")
        if not (isinstance(sh["sha256"], str) and re.fullmatch(r"[0-9a-f]{64}", sh["sha256"])):
            p.append(f"{where} ({f}): sha256 is not 64 lowercase hex digits")
    if meta["complete"] and expect_first != meta["num_frames"]:
        p.append(f"{MANIFEST}: shards hold {expect_first} frames but num_frames is {meta['num_frames']}")
    return p


def parse_frames(spec: str | None, num_frames: int) -> np.ndarray:
    """Global frame indices picked by ``spec``.

    ``spec``: comma-separated items, each an index ``i`` or a Python-style slice
    ``a:b`` / ``a:b:step`` (parts optional, negative counts from the end), e.g.
    ``"0:100"``, ``"::10"``, ``"3,7,20:30"``. None = all frames.

    Returns:
        (K,) sorted unique int64 indices in [0, num_frames).

    Raises:
        ValueError: malformed item or index out of range.
    """
    if spec is None:
        return np.arange(num_frames, dtype=np.int64)
    out: set[int] = set()
    for item in str(spec).split(","):
        item = item.strip()
        if not item:
            raise ValueError(f"frames {spec!r}: empty item")
        try:
            if ":" in item:
                parts = item.split(":")
                if len(parts) > 3:
                    raise ValueError
                a, b, c = (int(x) if x.strip() else None for x in parts + [""] * (3 - len(parts)))
                if c == 0:
                    raise ValueError
                out.update(range(num_frames)[slice(a, b, c)])
            else:
                i = int(item)
                j = i + num_frames if i < 0 else i
                if not 0 <= j < num_frames:
                    raise IndexError
                out.add(j)
        except IndexError:
            raise ValueError(f"frames {spec!r}: index {item} outside 0..{num_frames - 1}") from None
        except ValueError:
            raise ValueError(f"frames {spec!r}: {item!r} is not an index or a:b[:step] slice") from None
    return np.array(sorted(out), dtype=np.int64)


def check_files(root: Path, meta: dict[str, Any], shards: list[dict], rep: ValidationReport) -> None:
    """Unlisted shard files are failures; leftover temporaries and skipped meshes are warnings."""
    listed = {s["file"] for s in shards}
    for p in sorted(root.glob(SHARD_GLOB)):
        if p.name not in listed:
            rep.fail(f"{p.name}: shard file not listed in {MANIFEST}")
    tmp = sorted(p.name for p in root.glob(".tmp-*"))
    if tmp:
        rep.warnings.append(f"{len(tmp)} leftover temporary file(s) from an interrupted run, e.g. {tmp[0]}")
    if meta["skipped_meshes"]:
        rep.warnings.append(f"{len(meta['skipped_meshes'])} mesh(es) were skipped by the generator (see {MANIFEST})")


def check_digest(root: Path, entry: dict, rep: ValidationReport) -> bool:
    """Whether the listed shard ``entry`` exists and its SHA-256 equals dataset.json's (else a failure line).

    A sidecar that disagrees with dataset.json is a failure too, but the file may still be opened.
    """
    name = entry["file"]
    path = root / name
    if not path.is_file():
        rep.fail(f"{name}: listed in {MANIFEST} but missing")
        return False
    rep.count("shards")
    try:
        digest = sha256_file(path)
    except OSError as e:
        rep.fail(f"{name}: cannot read: {e}")
        return False
    side = sidecar_path(path)  # the writer's record of the digest
    if side.is_file():
        try:
            side_digest = side.read_text().strip()
        except OSError:
            side_digest = ""
        if side_digest != entry["sha256"]:
            rep.fail(f"{name}: sidecar {side.name} disagrees with {MANIFEST}'s sha256")
    if digest != entry["sha256"]:
        # Not opened: the HDF5 library can hang or crash on arbitrary corruption.
        rep.fail(
            f"{name}: sha256 {digest[:12]}... does not match {MANIFEST} {entry['sha256'][:12]}... "
            "(file changed or corrupt; not opened, regenerate it)"
        )
        return False
    return True
