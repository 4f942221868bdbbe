"""Export a drpose-shards dataset in the NOCS CAMERA layout (docs/real-data.md).

``export_nocs(dataset_dir, out)`` writes, for global frame f of the dataset's split:

    <out>/CAMERA/<split>/<f // 10 :05d>/<f % 10 :04d>_{color,depth,mask,coord}.png + _meta.txt
    <out>/CAMERA/<split>_list.txt          one "<split>/<folder>/<img>" line per frame (SPD's lists)
    <out>/obj_models/<split>/<synset>/<model>/points.txt   model surface points, NOCS file frame
    <out>/obj_models/<split>/<synset>/<model>/model.obj    the mesh, when it can be rebuilt
    <out>/drpose_export.json               intrinsics and category ids per exported split

Encodings are the CAMERA ones (datagen.nocs_format): 3-channel depth (256 G + R), mask ids
in every channel with 255 background, z-flipped 8-bit coord map. Models are written in the
NOCS CAMERA file frame (ours mirrored in z), as a NOCS/SPD reader expects. No pickle is
written (SPD's ``obj_models/<split>.pkl`` is replaced by the ``points.txt`` files).
"""
from __future__ import annotations

import json
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Optional

import numpy as np

from datagen.config import NOCS_SYNSETS
from datagen.nocs_format import (
    CAMERA_INTRINSICS,
    NOCS_CLASSES,
    NOCS_IMAGE_SIZE,
    MetaLine,
    encode_color,
    encode_coord,
    encode_depth_camera,
    encode_mask,
    format_meta,
    is_name_token,
    mirror_z,
    ours_to_nocs_ids,
    write_bytes_replace,
    write_obj,
    write_png,
    write_points_txt,
)

__all__ = ["ExportSummary", "export_nocs", "nocs_class_ids", "frame_prefix"]

EXPORT_MANIFEST = "drpose_export.json"
IMAGES_PER_FOLDER = 10


@dataclass
class ExportSummary:
    """What :func:`export_nocs` wrote; problems name the shard/frame and the reason."""

    out: Path
    split: str
    frames: int = 0
    instances: int = 0
    models: int = 0
    meshes: int = 0  # models written with model.obj (the rest: points.txt only)
    frame_errors: list[dict] = field(default_factory=list)  # {"path", "reason"}: frame not written
    mesh_notes: list[str] = field(default_factory=list)  # why meshes were not rebuilt
    warnings: list[str] = field(default_factory=list)
    seconds: float = 0.0

    def summary(self, max_lines: int = 10) -> str:
        lines = [f"{self.out}: CAMERA/{self.split}: {self.frames} frames, {self.instances} instances, "
                 f"{self.models} models ({self.meshes} with meshes); {len(self.frame_errors)} frame(s) not written"]
        lines += [f"  frame not written: {e['path']}: {e['reason']}" for e in self.frame_errors[:max_lines]]
        lines += [f"  note: {n}" for n in (self.mesh_notes + self.warnings)[:max_lines]]
        return "\n".join(lines)


def frame_prefix(frame: int) -> tuple[str, str]:
    """Global frame index -> (folder '00012', image '0003'): 10 images per folder, as CAMERA."""
    return f"{frame // IMAGES_PER_FOLDER:05d}", f"{frame % IMAGES_PER_FOLDER:04d}"


def nocs_class_ids(categories: list[dict]) -> dict[int, tuple[int, str]]:
    """Our 1-based category id -> (NOCS class id, synset token).

    The six NOCS names keep NOCS's ids 1..6 and ShapeNet synsets; other categories get ids 7,
    8, ... in dataset order and their name as the synset token. 0 (distractor) -> (0, 'distractor').
    """
    out = {0: (0, "distractor")}
    nxt = len(NOCS_CLASSES) + 1
    for c in categories:
        name = c["name"]
        if name in NOCS_CLASSES:
            out[int(c["id"])] = (NOCS_CLASSES.index(name) + 1, NOCS_SYNSETS[name])
        else:
            if not is_name_token(name):
                raise ValueError(f"category {name!r}: not usable as a NOCS synset token / folder name "
                                 "(allowed: A-Z a-z 0-9 _ . + -)")
            out[int(c["id"])] = (nxt, name)
            nxt += 1
    return out


def _rebuild_meshes(meta: dict, keys: set[str], points: dict[str, np.ndarray], summary: ExportSummary) -> dict:
    """Rebuild the canonical meshes of ``keys`` from the dataset's recorded data config.

    A mesh is used only when its re-sampled surface points equal the shard's points (so it
    is provably the mesh the data was rendered from). Returns key -> (vertices, faces).
    """
    from pydantic import ValidationError

    from datagen.config import DataConfig
    from datagen.generate import prepare_models

    try:
        cfg = DataConfig.model_validate(meta["config"])
    except (ValidationError, TypeError, KeyError) as e:
        summary.mesh_notes.append(f"dataset.json config is not a drpose data config ({type(e).__name__}); "
                                  "models exported as points.txt only")
        return {}
    try:
        models, _ = prepare_models(cfg, meta["split"], log=lambda m: None)
    except Exception as e:  # missing mesh folders, unreadable sources: fall back to points
        summary.mesh_notes.append(f"meshes could not be rebuilt ({type(e).__name__}: {e}); models exported as points.txt only")
        return {}
    out = {}
    for m in models:
        if m.key not in keys:
            continue
        if m.points.shape == points[m.key].shape and np.allclose(m.points, points[m.key], atol=1e-6):
            out[m.key] = (m.vertices, m.faces)
        else:
            summary.mesh_notes.append(f"model {m.key}: rebuilt mesh does not reproduce the shard's points; points.txt only")
    return out


def _prepare_out(out: Path, split: str, overwrite: bool) -> None:
    """Refuse a non-empty ``CAMERA/<split>``; with ``overwrite`` remove that split's images,
    list and models first, so no frame of an earlier export survives."""
    import shutil

    d = out / "CAMERA" / split
    if d.exists() and any(d.iterdir()):
        if not overwrite:
            raise FileExistsError(f"{d} already exists and is not empty; pass overwrite=True to replace it")
        shutil.rmtree(d)
    if overwrite:
        shutil.rmtree(out / "obj_models" / split, ignore_errors=True)
        (out / "CAMERA" / f"{split}_list.txt").unlink(missing_ok=True)


def _export_shard(path: Path, entry: dict, split: str, cam: Path, class_map: dict, models_pts: dict,
                  model_cls: dict, listed: list, summary: ExportSummary, bar, log) -> None:
    """Write every frame of the shard at ``path`` into ``cam`` (CAMERA/<split>); collects the
    models' points and class ids and the list lines on the way."""
    import h5py

    with h5py.File(path, "r") as f:
        g = f["instances"]
        fr = g["frame"][()]
        tab = {
            "index": g["index"][()], "category": g["category"][()], "model": list(g["model"].asstr()[()]),
        }  # fmt: skip
        for key in set(tab["model"]):
            if key not in models_pts:
                models_pts[key] = np.asarray(f["models"][key]["points"][()], np.float32)
        for i in range(int(f.attrs["num_frames"])):
            gi = int(entry["first_frame"]) + i
            folder, img = frame_prefix(gi)
            rows = np.flatnonzero(fr == i)
            where = f"{entry['file']} frame {i} (global {gi})"
            try:
                mask = f["mask"][i]
                lines = []
                for j in rows:
                    cid, synset = class_map.get(int(tab["category"][j]), (None, None))
                    if cid is None:
                        raise ValueError(f"instance row {j}: category {int(tab['category'][j])} unknown")
                    lines.append(MetaLine(int(tab["index"][j]), cid, synset, tab["model"][j]))
                files = {
                    "color.png": encode_color(f["color"][i]),
                    "depth.png": encode_depth_camera(f["depth"][i]),
                    "mask.png": encode_mask(ours_to_nocs_ids(mask)),
                    "coord.png": encode_coord(f["nocs"][i].astype(np.float32), mask),
                }
            except (ValueError, OSError) as e:  # OSError: a chunk failed its checksum (format 2)
                summary.frame_errors.append({"path": where, "reason": str(e)})
                log(f"not exported: {where}: {e}")
                continue
            base = cam / folder
            for suf, arr in files.items():
                write_png(base / f"{img}_{suf}", arr)
            write_bytes_replace(base / f"{img}_meta.txt", format_meta(lines).encode())
            for ln in lines:
                model_cls[ln.model] = ln.class_id
            listed.append(f"{split}/{folder}/{img}")
            summary.frames += 1
            summary.instances += len(lines)
            if bar is not None:
                bar.update(1)


def export_nocs(
    dataset_dir: str | Path,
    out: str | Path,
    *,
    split: Optional[str] = None,
    meshes: bool = True,
    overwrite: bool = False,
    progress: bool = False,
    log: Optional[Callable[[str], None]] = None,
) -> ExportSummary:
    """Write the dataset at ``dataset_dir`` (one split) in the NOCS CAMERA layout under ``out``.

    Args:
        dataset_dir: a drpose-shards dataset (``dataset.json`` + shards).
        out: NOCS root to write (``CAMERA/``, ``obj_models/``, ``drpose_export.json``).
        split: folder name under ``CAMERA/`` (default: the dataset's split, train | val | test).
        meshes: also write ``model.obj`` meshes, rebuilt from the dataset's data config when
            that reproduces the stored points exactly; otherwise only ``points.txt``.
        overwrite: replace an existing export of this split (its images, list and models).

    Returns:
        ExportSummary. A frame that cannot be encoded (an instance value 255, depth 32001 mm)
        is reported and left out; every other frame is written.

    Raises:
        ShardFormatError (a ValueError): not a readable drpose-shards dataset. FileExistsError.
    """
    from datagen.shards import read_dataset_index

    t0 = time.perf_counter()
    log = log or (lambda msg: None)
    dataset_dir, out = Path(dataset_dir), Path(out)
    meta = read_dataset_index(dataset_dir)  # refuses another format or version
    split = split or meta["split"]
    if not split or "/" in split or split.startswith("."):
        raise ValueError(f"split {split!r}: must be a plain folder name")
    _prepare_out(out, split, overwrite)
    if not meta.get("complete", False):
        log(f"{dataset_dir}: dataset is incomplete; exporting the shards present")
    class_map = nocs_class_ids(meta["categories"])
    K = np.asarray(meta["intrinsics"], np.float64)
    W, H = meta["image_size"]
    summary = ExportSummary(out=out, split=split)
    if not (np.allclose(K, CAMERA_INTRINSICS) and (W, H) == NOCS_IMAGE_SIZE):
        summary.warnings.append(f"intrinsics/image size ({W}x{H}, fx {K[0, 0]:g}) differ from CAMERA's; they are "
                                f"recorded in {EXPORT_MANIFEST} (NOCS-only tools assume CAMERA's)")
    cam = out / "CAMERA" / split
    models_pts: dict[str, np.ndarray] = {}
    model_cls: dict[str, int] = {}
    listed: list[str] = []

    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=int(meta["num_frames"]), unit="frame", desc=f"export {split}", dynamic_ncols=True)
    try:
        for entry in sorted(meta["shards"], key=lambda e: e["first_frame"]):
            path = dataset_dir / entry["file"]
            try:
                _export_shard(path, entry, split, cam, class_map, models_pts, model_cls, listed, summary, bar, log)
            except (OSError, KeyError, ValueError) as e:  # unreadable shard: report it, export the rest
                summary.frame_errors.append({"path": str(path), "reason": f"shard unreadable ({type(e).__name__}: {e})"})
    finally:
        if bar is not None:
            bar.close()

    # Models: points always, meshes when provably the ones rendered. File frame = ours with z negated.
    synset_of = {cid: syn for cid, syn in class_map.values()}
    rebuilt = _rebuild_meshes(meta, set(model_cls), models_pts, summary) if meshes and model_cls else {}
    for key, cid in sorted(model_cls.items()):
        d = out / "obj_models" / split / synset_of[cid] / key
        pts, _ = mirror_z(models_pts[key])
        write_points_txt(d / "points.txt", pts)
        if key in rebuilt:
            v, fcs = mirror_z(*rebuilt[key])
            write_obj(d / "model.obj", v, fcs)
            summary.meshes += 1
    summary.models = len(model_cls)
    write_bytes_replace(out / "CAMERA" / f"{split}_list.txt", "".join(s + "\n" for s in listed).encode())

    man = out / EXPORT_MANIFEST
    doc = {"format": "drpose-nocs-export", "version": 1, "splits": {}}
    if man.is_file():
        try:
            old = json.loads(man.read_text())
            if isinstance(old.get("splits"), dict):
                doc["splits"] = old["splits"]
        except ValueError:
            summary.warnings.append(f"{man}: unreadable, rewritten")
    doc["splits"][f"CAMERA/{split}"] = {
        "source": str(dataset_dir.resolve()), "source_split": meta["split"], "frames": summary.frames,
        "intrinsics": K.tolist(), "image_size": [W, H],
        "categories": [{"class_id": class_map[int(c["id"])][0], "name": c["name"], "symmetry": c["symmetry"],
                        "synset": class_map[int(c["id"])][1]} for c in meta["categories"]],
        "model_frame": "NOCS CAMERA file frame: drpose canonical frame with z negated",
    }
    write_bytes_replace(man, (json.dumps(doc, indent=2) + "\n").encode())
    summary.seconds = time.perf_counter() - t0
    return summary
