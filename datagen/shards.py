"""HDF5 shard writing, checking and the dataset index (``dataset.json``). Schema: docs/shard-format.md.

The datasets, dtypes and attributes written are those of ``drpose.data.format``'s schema. A
shard is built in memory, hashed, and written under a temporary name that is renamed when
complete; its SHA-256 sits beside it in ``<shard>.sha256``. The generator writes each shard's
frames with :func:`write_shard`; the NOCS importer, which gets frames one at a time, collects
them in a :class:`ShardBuffer` that calls it. A shard file that exists can still be truncated
or changed afterwards (a full disk, a copy gone wrong): :func:`check_shard_file` tells, and
resume sets such a shard aside and renders it again.
"""
from __future__ import annotations

import hashlib
import itertools
import os
from glob import escape as glob_escape
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Optional

import h5py
import numpy as np

from datagen import __version__
from drpose.data.format import (
    DEPTH_UNIT, FORMAT_NAME, FORMAT_VERSION, MANIFEST, MODEL_ATTRS, MODEL_POINTS, SHARD_GLOB, SHARD_SCHEMA, UTF8_FIXED,
    dataset_problems, read_manifest, read_sidecar, sha256_file, shard_name, sidecar_path,
)
from drpose.utils.io import atomic_path, write_json_atomic, write_text_atomic

__all__ = [
    "SHARD_GLOB", "FrameRecord", "ShardBuffer", "shard_name", "build_shard_image", "fill_shard", "write_shard",
    "check_shard_file", "set_aside", "remove_leftovers", "write_dataset_index", "read_dataset_index",
]


@dataclass
class FrameRecord:
    """One rendered frame and its instance table rows."""

    frame_index: int
    color: np.ndarray  # (H,W,3) uint8
    depth_mm: np.ndarray  # (H,W) uint16
    mask: np.ndarray  # (H,W) uint8
    nocs: np.ndarray  # (H,W,3) float32
    camera_pose: np.ndarray  # (4,4)
    instances: list[dict] = field(default_factory=list)  # keys: index category model R t s size handle_visible visible_pixels


_IMAGE_NAMES = itertools.count()


def build_shard_image(frames: list[FrameRecord], models: dict[str, dict], attrs: dict) -> bytes:
    """The bytes of a shard file (format version 2), built in memory.

    Every dataset gets Fletcher-32 chunk checksums. Building in memory (HDF5 core driver, no
    backing store) keeps HDF5 away from the disk: a full disk then fails in plain Python I/O,
    not inside the library (which crashed there). The image is byte-identical to the same
    file written by HDF5 to disk.
    """
    # The name only labels the in-memory file; unique so HDF5 never sees two open files as one.
    # block_size: the buffer grows in 16 MiB steps (HDF5's default 64 KiB makes many reallocs).
    f = h5py.File(f"drpose-shard-{os.getpid()}-{next(_IMAGE_NAMES)}.h5", "w", driver="core", backing_store=False,
                  block_size=16 << 20, track_order=True)
    try:
        fill_shard(f, frames, models, attrs)
        f.flush()
        return f.id.get_file_image()
    finally:
        f.close()


def fill_shard(f: h5py.File, frames: list[FrameRecord], models: dict[str, dict], attrs: dict) -> None:
    """Write a shard's attributes and the datasets of the format's schema into the open, empty file
    ``f`` (``track_order=True``), in schema order."""
    for k, v in attrs.items():
        f.attrs[k] = v
    f.attrs["format_version"] = FORMAT_VERSION
    f.attrs["num_frames"] = len(frames)
    f.attrs["depth_unit"] = DEPTH_UNIT
    columns = _columns(frames)
    for spec in SHARD_SCHEMA:
        group, _, name = spec.key.rpartition("/")
        g = f.require_group(group) if group else f
        values = columns[spec.key]
        if spec.dtype == UTF8_FIXED:
            _string_dataset(g, name, values)
        elif spec.per_frame:
            a = np.stack(values).astype(spec.dtype, copy=False)
            g.create_dataset(name, data=a, chunks=(1,) + a.shape[1:], compression="lzf", shuffle=a.itemsize > 1,
                             fletcher32=True)
        else:
            _small(g, name, np.array(values, spec.dtype).reshape((len(values),) + spec.dims[1:]))
    mg = f.create_group("models")
    for key in sorted(models):
        m = models[key]
        d = mg.create_group(key)
        _small(f, MODEL_POINTS.key.format(key=key), np.asarray(m["points"], MODEL_POINTS.dtype))
        for name in MODEL_ATTRS:
            d.attrs[name] = m[name]


def _columns(frames: list[FrameRecord]) -> dict[str, list]:
    """Each schema dataset's values: one per frame, or one per instance row (frames in order)."""
    rows = [(i, inst) for i, fr in enumerate(frames) for inst in fr.instances]
    cols = {
        "color": [fr.color for fr in frames], "depth": [fr.depth_mm for fr in frames],
        "mask": [fr.mask for fr in frames], "nocs": [fr.nocs for fr in frames],
        "frame_index": [fr.frame_index for fr in frames], "camera_pose": [fr.camera_pose for fr in frames],
        "instances/frame": [i for i, _ in rows],
    }  # fmt: skip
    for spec in SHARD_SCHEMA:  # the other instance columns are the FrameRecord row keys
        if spec.key not in cols:
            col = spec.key.removeprefix("instances/")
            cols[spec.key] = [inst[col] for _, inst in rows]
    return cols


def _one_chunk(shape: tuple[int, ...]) -> tuple[int, ...] | bool:
    # Checksums need a chunked layout. One chunk holding the whole (small) dataset: h5py's
    # guessed chunks can overhang the data (2048x3 points got 1024x2 chunks, a third padding).
    # An empty dataset (no instances) cannot have a chunk larger than itself: h5py guesses one.
    return tuple(shape) if all(shape) else True


def _small(g: h5py.Group, name: str, a: np.ndarray) -> None:
    """A small dataset: uncompressed, one chunk, with a Fletcher-32 checksum."""
    g.create_dataset(name, data=a, chunks=_one_chunk(a.shape), fletcher32=True)


def _string_dataset(g: h5py.Group, name: str, values: list[str]) -> None:
    """(M,) fixed-length UTF-8 strings with checksums (HDF5 cannot filter variable-length ones)."""
    raw = [v.encode("utf-8") for v in values]
    width = max([len(b) for b in raw] + [1])
    ds = g.create_dataset(name, shape=(len(raw),), dtype=h5py.string_dtype("utf-8", width),
                          chunks=_one_chunk((len(raw),)), fletcher32=True)
    if raw:  # h5py has no numpy-bytes -> UTF-8 conversion: write the bytes with the file's own type
        ds.id.write(h5py.h5s.ALL, h5py.h5s.ALL, np.array(raw, dtype=f"S{width}"), mtype=ds.id.get_type())


def write_shard(path: Path, frames: list[FrameRecord], models: dict[str, dict], attrs: dict) -> str:
    """Write a shard atomically; returns the SHA-256 of the bytes written (also in ``<path>.sha256``).

    models: key -> {"points": (P,3) float32, "category": str, "source": str}.
    attrs: shard attributes (K, width, height, split, first_frame ...).

    Raises:
        OSError: the disk is full or not writable (``errno`` kept, ``filename`` = the file). No
            partial file is left behind and shards already written are untouched.
    """
    path = Path(path)
    image = build_shard_image(frames, models, attrs)
    digest = hashlib.sha256(image).hexdigest()
    side = sidecar_path(path)
    # A sidecar of an earlier file of this name must not outlive the shard it describes.
    side.unlink(missing_ok=True)
    with atomic_path(path, suffix=".h5") as tmp:  # its OSErrors name ``path``
        _write_all(tmp, image)
    write_text_atomic(side, digest + "\n")
    return digest


class ShardBuffer:
    """Frames collected into the consecutive shards of one split, each written when full.

    For a writer that gets frames one at a time (the NOCS importer). Shard j holds frames
    j F .. (j+1) F - 1 (F = ``frames_per_shard``) and the models its instances use; its
    attributes are K, the image size of its frames, the split, ``first_frame`` and ``extra``.
    ``digests``: shard number -> SHA-256 of each shard written, for :func:`write_dataset_index`.
    """

    def __init__(self, root: Path, frames_per_shard: int, *, K: np.ndarray, split: str, extra: Optional[dict] = None):
        self.root, self.frames_per_shard, self.K, self.split = Path(root), frames_per_shard, K, split
        self.extra = dict(extra or {})
        self.frames: list[FrameRecord] = []
        self.models: dict[str, dict] = {}
        self.digests: dict[int, str] = {}

    def add(self, frame: FrameRecord, models: dict[str, dict]) -> None:
        """Append a frame; ``models``: key -> model (as for :func:`write_shard`) of its instances."""
        self.frames.append(frame)
        self.models.update(models)
        if len(self.frames) == self.frames_per_shard:
            self.flush()

    def flush(self) -> None:
        """Write the frames collected so far as the next shard (nothing when there are none)."""
        if not self.frames:
            return
        j = len(self.digests)
        height, width = self.frames[0].mask.shape
        attrs = {"K": self.K, "width": width, "height": height, "split": self.split,
                 "first_frame": j * self.frames_per_shard, **self.extra}
        self.digests[j] = write_shard(self.root / shard_name(j), self.frames, self.models, attrs)
        self.frames, self.models = [], {}


def _write_all(path: Path, data: bytes) -> None:
    """Write ``data`` into the existing file ``path`` with plain ``os.write`` calls (short writes continued)."""
    fd = os.open(path, os.O_WRONLY | os.O_TRUNC)
    try:
        view = memoryview(data)
        while view:
            view = view[os.write(fd, view):]
    finally:
        os.close(fd)


def _structure_problem(path: Path, first_frame: Optional[int], frames: Optional[int], full: bool) -> Optional[str]:
    """Why ``path`` is not a current-version shard with these frames (None: it is one).

    full: also read every dataset, so Fletcher-32 checks each chunk (decompresses the shard).
    """
    try:
        with h5py.File(path, "r") as f:
            version = f.attrs.get("format_version")
            if version != FORMAT_VERSION:
                shown = version.tolist() if isinstance(version, np.generic) else version  # 1, not np.int64(1)
                return f"format_version {shown!r}, this generator writes {FORMAT_VERSION}"
            why = next(dataset_problems(f, {}), None)
            if why is not None:
                return why
            n, listed = f["depth"].shape[0], int(f.attrs.get("num_frames", -1))
            if listed != n:
                return f"holds {n} frames, its num_frames attribute says {listed}"
            if frames is not None and n != frames:
                return f"holds {n} frames, expected {frames}"
            if first_frame is not None and int(f.attrs.get("first_frame", -1)) != first_frame:
                return f"first_frame {f.attrs.get('first_frame')!r}, expected {first_frame}"
            if full:
                bad: list[str] = []

                def read(name, obj):
                    if isinstance(obj, h5py.Dataset) and not bad:
                        try:
                            obj[()]
                        except OSError as e:
                            bad.append(f"'{name}' unreadable ({e})")

                f.visititems(read)
                if bad:
                    return bad[0]
    except Exception as e:  # truncated or garbage files raise assorted h5py errors
        return f"cannot be read as HDF5 ({type(e).__name__}: {e})"
    return None


def check_shard_file(path: Path, *, first_frame: Optional[int] = None,
                     frames: Optional[int] = None) -> tuple[Optional[str], str]:
    """Whether an existing shard is the whole file its writer wrote: ``(sha256, "")`` or ``(None, why)``.

    With a sidecar the file's digest must equal it (the file is not opened when it does not:
    HDF5 can crash on arbitrary corruption), and the file must be a current-version shard with
    the expected frames. Without a readable sidecar the file must open and every chunk must pass
    its checksum; then its digest is computed and the sidecar rewritten.
    """
    path = Path(path)
    want = read_sidecar(path)
    if want is not None:
        try:
            digest = sha256_file(path)
        except OSError as e:
            return None, f"cannot be read ({e.strerror or e})"
        if digest != want:
            return None, f"sha256 differs from {sidecar_path(path).name} (truncated or changed after writing)"
        why = _structure_problem(path, first_frame, frames, full=False)
        return (None, why) if why else (digest, "")
    why = _structure_problem(path, first_frame, frames, full=True)
    if why:
        return None, why + f" (and no valid {sidecar_path(path).name})"
    digest = sha256_file(path)
    write_text_atomic(sidecar_path(path), digest + "\n")
    return digest, ""


def set_aside(path: Path) -> Path:
    """Rename a damaged shard to ``<name>.bad-<n>`` (outside the shard glob) and drop its sidecar."""
    path = Path(path)
    for n in itertools.count(1):
        dest = path.with_name(f"{path.name}.bad-{n}")
        if not dest.exists():
            break
    os.replace(path, dest)
    sidecar_path(path).unlink(missing_ok=True)
    return dest


def remove_leftovers(root: Path, names: Optional[list[str]] = None) -> list[Path]:
    """Delete temporary files of an interrupted run (``.tmp-*``); returns what was removed.

    names: only the temporaries of these files (``shard-00003.h5`` covers the shard and its
    sidecar): a partition must not delete what another partition is writing right now.
    """
    if names is None:
        found = list(root.glob(".tmp-*"))
    else:  # atomic_path names a temporary ".tmp-<file name>.<random>"
        found = [p for n in names for p in root.glob(f".tmp-{glob_escape(n)}.*")]
    removed = []
    for p in found:
        p.unlink(missing_ok=True)
        removed.append(p)
    return removed


def write_dataset_index(root: Path, *, split: str, seed: int, config: dict, categories: list[dict],
                        K: np.ndarray, image_size: tuple[int, int], num_frames: int, frames_per_shard: int,
                        expected_shards: int, skipped: list[dict], models: dict[str, dict],
                        verified: Optional[dict[int, str]] = None, log: Callable[[str], None] = print) -> dict:
    """(Re)write dataset.json from the shards present in ``root``. Returns the index.

    verified: shard number -> sha256 of shards this run wrote or checked. Every other shard
    present (e.g. another partition's) is checked here with :func:`check_shard_file`; one that
    fails is left out of the index (one ``log`` line) and the index is not complete.
    """
    verified = verified or {}
    shards = []
    for i in range(expected_shards):
        p = root / shard_name(i)
        first = i * frames_per_shard
        frames = min(frames_per_shard, num_frames - first)
        digest = verified.get(i)
        if digest is None and p.exists():
            digest, why = check_shard_file(p, first_frame=first, frames=frames)
            if digest is None:
                log(f"{p.name}: {why}; not listed in dataset.json (resuming its partition renders it again)")
        if digest is not None:
            shards.append({"file": p.name, "first_frame": first, "frames": frames, "sha256": digest})
    index = {
        "format": FORMAT_NAME,
        "format_version": FORMAT_VERSION,
        "generator": f"drpose-data {__version__}",
        "split": split,
        "seed": seed,
        "config": config,
        "categories": categories,
        "intrinsics": np.asarray(K, float).tolist(),
        "image_size": list(image_size),
        "num_frames": num_frames,
        "frames_per_shard": frames_per_shard,
        "shards": shards,
        "complete": len(shards) == expected_shards,
        "skipped_meshes": skipped,
        "models": models,
    }
    write_json_atomic(root / MANIFEST, index)
    return index


def read_dataset_index(root: Path) -> dict:
    """``root/dataset.json`` of a supported format version.

    Raises:
        drpose.data.format.ShardFormatError (a ValueError) naming the file: missing, not JSON,
            or of another format or version.
    """
    return read_manifest(root)
