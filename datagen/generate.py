"""Render a split of a dataset into shards: resumable, deterministic, parallel.

Frame f of a split depends only on (seed, split, f): shard partitions (``--shard-index /
--num-shards``, torchrun ranks) and worker counts produce the same frames as one process.
Each render worker renders on its own EGL device (:mod:`datagen.cluster`).
"""
from __future__ import annotations

import math
import multiprocessing as mp
import os
import time
import zlib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from datagen.config import DataConfig, data_record
from datagen.distractors import distractor_keys, distractor_mesh
from datagen.nocs import handle_pixels, mug_body_radius, nocs_map, visible_pixels
from datagen.noise import add_depth_noise
from datagen.scene import ModelGeometry, object_pose_in_camera, sample_scene
from datagen.shards import (
    FrameRecord, check_shard_file, remove_leftovers, set_aside, shard_name, write_dataset_index, write_shard,
)

SPLIT_IDS = {"train": 1, "val": 2, "test": 3}
N_DISTRACTORS = 24
DISTRACTOR_SCALE = (0.06, 0.25)


@dataclass
class Model:
    """A canonical model ready for rendering, with its ground-truth tables."""

    key: str
    category: str  # category name, or "distractor"
    category_id: int  # 1-based, 0 = distractor
    source: str
    split: str
    vertices: np.ndarray  # (V,3) float32 NOCS
    faces: np.ndarray  # (F,3) int
    normals: np.ndarray  # (V,3)
    hull: np.ndarray  # (H,3) convex-hull vertices
    points: np.ndarray  # (P,3) complete surface points
    size: np.ndarray  # (3,) NOCS bbox extents
    body_radius: float = 0.0  # mugs only


@dataclass
class RenderSummary:
    out: Path
    split: str
    frames: int
    shards_total: int
    shards_written: int
    shards_skipped: int  # already complete (resume)
    complete: bool = False  # every shard of the split exists (all partitions done)
    skipped_meshes: list[dict] = field(default_factory=list)
    models: dict[str, dict] = field(default_factory=dict)  # dataset.json's "models" record of the split
    seconds: float = 0.0
    timings: dict[str, float] = field(default_factory=dict)  # summed per-step seconds
    frames_written: int = 0  # frames of the shards this call rendered (its partition, not resumed)


def stable_seed(*parts) -> int:
    """A 32-bit seed from strings/ints, stable across processes (no Python hash())."""
    return zlib.crc32("/".join(str(p) for p in parts).encode())


def intrinsics(cfg: DataConfig) -> np.ndarray:
    c = cfg.camera
    return np.array([[c.fx, 0.0, c.cx], [0.0, c.fy, c.cy], [0.0, 0.0, 1.0]])


def _model_from_mesh(mesh, key, category, category_id, source, split, n_points) -> Model:
    v = np.asarray(mesh.vertices, np.float64)
    hull = np.asarray(mesh.convex_hull.vertices, np.float64) if len(v) > 4 else v
    from datagen.meshes import sample_surface_points

    points = sample_surface_points(mesh, n_points, stable_seed("points", key))
    return Model(
        key=key, category=category, category_id=category_id, source=source, split=split,
        vertices=v.astype(np.float32), faces=np.asarray(mesh.faces, np.int64),
        normals=np.asarray(mesh.vertex_normals, np.float32), hull=hull, points=points,
        # NOCS size: extents of the origin-centred box (2 max|v|), as SPD's gt 'size'; equal to the
        # tight extents except for mugs, whose origin lies on the body axis.
        size=(2.0 * np.abs(v).max(0)).astype(np.float64), body_radius=mug_body_radius(v) if category == "mug" else 0.0,
    )


def prepare_models(cfg: DataConfig, split: str, strict: bool | None = None,
                   log=print) -> tuple[list[Model], list[dict]]:
    """Load, clean and normalise the split's models; bad meshes are reported and skipped.

    Returns (models incl. distractors, skipped [{path, reason}]).
    """
    from datagen.meshes import BadMeshError, load_canonical
    from datagen.sources import list_models, split_models

    strict = cfg.meshes.strict if strict is None else strict
    cats = {c.name: (i, c) for i, c in enumerate(cfg.categories, start=1)}
    specs = split_models(list_models(cfg), split)
    cache = cfg.meshes.cache_dir
    models, skipped = [], []
    for spec in specs:
        cid, cat = cats[spec.category]
        try:
            mesh = load_canonical(spec, cat, cfg.meshes, cache)
        except BadMeshError as e:
            if strict:
                raise
            log(f"skipping mesh {e}")
            skipped.append({"path": str(e.path), "reason": e.reason})
            continue
        models.append(_model_from_mesh(mesh, spec.key, spec.category, cid, spec.source, spec.split,
                                       cfg.render.completion_points))
    for c in cfg.categories:
        if not any(m.category == c.name for m in models):
            raise ValueError(f"category '{c.name}': no usable meshes for split '{split}'"
                             + (f" ({len(skipped)} skipped)" if skipped else ""))
    if cfg.scene.distractors[1] > 0:
        for key, seed in distractor_keys(cfg.seed, N_DISTRACTORS):
            models.append(_model_from_mesh(distractor_mesh(seed), key, "distractor", 0, "distractor", "all",
                                           cfg.render.completion_points))
    return models, skipped


# --------------------------------------------------------------------------------------------
# Per-process frame rendering


class FrameRenderer:
    """Renders frames of one split; one per process (it owns a GL context)."""

    def __init__(self, cfg: DataConfig, split: str, models: list[Model], egl_device: int | None = None):
        import torch

        from datagen.render import SceneRenderer

        # torch's OpenMP workers spin after each op and starve llvmpipe's raster threads;
        # the per-frame tensor work here is small, so one thread is faster overall. close()
        # restores the caller's count: the training stages of the same process must not inherit it.
        self._torch_threads = torch.get_num_threads()
        torch.set_num_threads(1)
        self.cfg, self.split = cfg, split
        self.K = intrinsics(cfg)
        self.models = {m.key: m for m in models}
        self.by_cat: dict[int, list[ModelGeometry]] = {}
        self.distractors: list[ModelGeometry] = []
        for m in models:
            g = ModelGeometry(m.key, m.category_id, m.hull)
            (self.distractors if m.category_id == 0 else self.by_cat.setdefault(m.category_id, [])).append(g)
        self.scales = {i: tuple(c.scale) for i, c in enumerate(cfg.categories, start=1)}
        self.backgrounds = _background_files(cfg.scene.background)
        c = cfg.camera
        self.renderer = SceneRenderer(c.width, c.height, self.K, cfg.render.platform, c.znear, c.zfar,
                                      egl_device=egl_device)
        for m in models:
            self.renderer.add_model(m.key, m.vertices, m.faces, m.normals)
        self.timings: dict[str, float] = {}

    def _tick(self, name: str, t0: float) -> float:
        t1 = time.perf_counter()
        self.timings[name] = self.timings.get(name, 0.0) + (t1 - t0)
        return t1

    def frame(self, index: int) -> tuple[FrameRecord, set[str]]:
        cfg = self.cfg
        t0 = time.perf_counter()
        scene_ss, noise_ss, bg_ss = np.random.SeedSequence([cfg.seed, SPLIT_IDS[self.split], index]).spawn(3)
        spec = sample_scene(np.random.default_rng(scene_ss), self.by_cat, self.distractors, self.scales,
                            DISTRACTOR_SCALE, cfg.scene, cfg.camera)
        bg = self._background(np.random.default_rng(bg_ss), spec.background_seed)
        t0 = self._tick("scene", t0)
        res = self.renderer.render(spec, bg)
        for k, v in res.timings.items():
            self.timings[k] = self.timings.get(k, 0.0) + v
        t0 = time.perf_counter()
        poses = [object_pose_in_camera(o, spec.camera_pose) for o in spec.objects]
        depth_mm = np.round(res.depth * 1000.0)
        depth_mm[depth_mm > 65535] = 0  # beyond uint16 range: no depth rather than a wrapped value
        clean = depth_mm.astype(np.float32) / 1000.0
        nocs = nocs_map(res.depth, res.instance, self.K, poses)  # exact: from the unquantised depth
        noisy = add_depth_noise(clean, cfg.noise, np.random.default_rng(noise_ss))
        depth_mm = np.round(noisy * 1000.0).astype(np.uint16)
        mask = res.instance.copy()
        counts = visible_pixels(mask, depth_mm, len(spec.objects))
        rows, used = [], set()
        for k, (obj, (s, R, t), n) in enumerate(zip(spec.objects, poses, counts), start=1):
            if n < max(cfg.render.min_visible_pixels, 1):
                sel = mask == k
                mask[sel] = 0
                nocs[sel] = 0.0
                continue
            m = self.models[obj.key]
            handle = True
            if m.category == "mug":
                sel = (mask == k) & (depth_mm > 0)
                handle = handle_pixels(nocs, sel, m.body_radius) >= cfg.render.handle_min_pixels
            rows.append({"index": k, "category": obj.category_id, "model": obj.key, "R": R, "t": t, "s": s,
                         "size": m.size, "handle_visible": handle, "visible_pixels": int(n)})
            used.add(obj.key)
        self._tick("nocs", t0)
        rec = FrameRecord(frame_index=index, color=res.color, depth_mm=depth_mm, mask=mask, nocs=nocs,
                          camera_pose=spec.camera_pose, instances=rows)
        return rec, used

    def _background(self, rng: np.random.Generator, seed: int) -> np.ndarray:
        from datagen.render import procedural_background

        c = self.cfg.camera
        if not self.backgrounds:
            return procedural_background(seed, c.width, c.height)
        return _load_background(self.backgrounds[int(rng.integers(len(self.backgrounds)))], c.width, c.height, rng)

    def shard(self, shard: int, out: Path, progress=None) -> str:
        cfg = self.cfg
        n = cfg.frames[self.split]
        first = shard * cfg.frames_per_shard
        frames, used = [], set()
        for f in range(first, min(first + cfg.frames_per_shard, n)):
            rec, u = self.frame(f)
            frames.append(rec)
            used |= u
            if progress is not None:
                progress(1)
        t0 = time.perf_counter()
        models = {k: {"points": self.models[k].points, "category": self.models[k].category,
                      "source": self.models[k].source} for k in used}
        c = cfg.camera
        digest = write_shard(out / shard_name(shard), frames, models, {
            "K": self.K, "width": c.width, "height": c.height, "split": self.split, "first_frame": first,
        })
        self._tick("write", t0)
        return digest

    def close(self):
        import torch

        self.renderer.close()
        torch.set_num_threads(self._torch_threads)


def _background_files(folder: Path | None) -> list[Path]:
    if folder is None:
        return []
    if not folder.is_dir():
        raise FileNotFoundError(f"scene.background: {folder} is not a folder")
    files = sorted(p for p in folder.rglob("*") if p.suffix.lower() in (".png", ".jpg", ".jpeg", ".bmp"))
    if not files:
        raise FileNotFoundError(f"scene.background: no .png/.jpg images in {folder}")
    return files


def _load_background(path: Path, width: int, height: int, rng: np.random.Generator) -> np.ndarray:
    """A random crop of ``path`` resized to cover (height, width). Returns (H,W,3) uint8."""
    from PIL import Image

    img = Image.open(path).convert("RGB")
    s = max(width / img.width, height / img.height) * rng.uniform(1.0, 1.3)
    img = img.resize((max(width, int(img.width * s + 0.5)), max(height, int(img.height * s + 0.5))))
    x0 = int(rng.integers(img.width - width + 1))
    y0 = int(rng.integers(img.height - height + 1))
    return np.asarray(img.crop((x0, y0, x0 + width, y0 + height)), np.uint8)


# --------------------------------------------------------------------------------------------
# Worker processes


_WORKER: dict = {}


def _worker_init(cfg_json: str, split: str, models: list[Model], queue, raster_threads: int,
                 devices: tuple, started) -> None:
    cfg = DataConfig.model_validate_json(cfg_json)
    if raster_threads > 0:
        # Workers already fill the cores: llvmpipe's own raster threads would only contend.
        os.environ.setdefault("LP_NUM_THREADS", str(raster_threads))
    with started.get_lock():  # the k-th worker to start takes device plan entry k
        slot = started.value
        started.value += 1
    _WORKER["renderer"] = FrameRenderer(cfg, split, models, egl_device=devices[slot % len(devices)])
    _WORKER["queue"] = queue


def _worker_shard(args) -> tuple[int, dict, str]:
    """Render one shard in a worker: (shard, its step timings, sha256 of the file written)."""
    shard, out = args
    r: FrameRenderer = _WORKER["renderer"]
    q = _WORKER["queue"]
    r.timings = {}
    digest = r.shard(shard, Path(out), progress=lambda n: q.put(n))
    return shard, dict(r.timings), digest


def _check_existing(out: Path, shards: list[int], cfg: DataConfig, n: int, log) -> dict[int, str]:
    """Digests of the shards of ``shards`` already in ``out`` that are whole; the rest are set aside.

    A file that exists is not trusted: a truncated copy, a changed byte or a shard of another
    format version is renamed to ``<name>.bad-<k>`` (one log line) and rendered again.
    """
    done: dict[int, str] = {}
    for i in shards:
        p = out / shard_name(i)
        if not p.exists():
            continue
        first = i * cfg.frames_per_shard
        digest, why = check_shard_file(p, first_frame=first, frames=min(cfg.frames_per_shard, n - first))
        if digest is None:
            log(f"{p.name}: {why}; moved to {set_aside(p).name}, rendering it again")
        else:
            done[i] = digest
    return done


def device_plan(cfg: DataConfig, workers: int, first_slot: int = 0):
    """The EGL device of each of ``workers`` render workers (:func:`datagen.cluster.egl_device_plan`
    over this machine's environment and GPUs); None entries for OSMesa."""
    from datagen.cluster import DevicePlan, egl_device_plan, nvidia_device_minors

    if cfg.render.platform != "egl":
        return DevicePlan((None,) * workers)
    return egl_device_plan(workers, first_slot=first_slot, configured=cfg.render.egl_devices, env=os.environ,
                           nvidia_minors=nvidia_device_minors())


def _index_record(cfg: DataConfig, models: list[Model]) -> dict[str, dict]:
    return {m.key: {"category": m.category, "source": m.source, "split": m.split} for m in models}


def write_split_index(cfg: DataConfig, out: Path, split: str, *, models: dict[str, dict], skipped: list[dict],
                      verified: dict[int, str] | None = None, log=print) -> dict:
    """(Re)write ``out/dataset.json`` of ``split`` from the shards present (every one not in
    ``verified`` is checked first); returns the index. ``models``/``skipped``: a
    :class:`RenderSummary`'s ``models`` and ``skipped_meshes``. The merge step of a partitioned
    render: torchrun's rank 0 calls it once every rank has rendered its shards."""
    n = cfg.frames[split]
    cats = [{"id": i, "name": c.name, "symmetry": c.symmetry} for i, c in enumerate(cfg.categories, start=1)]
    return write_dataset_index(
        Path(out), split=split, seed=cfg.seed, config=data_record(cfg), categories=cats, K=intrinsics(cfg),
        image_size=(cfg.camera.width, cfg.camera.height), num_frames=n, frames_per_shard=cfg.frames_per_shard,
        expected_shards=math.ceil(n / cfg.frames_per_shard), skipped=skipped, models=models, verified=verified,
        log=log,
    )


def render_split(cfg: DataConfig, out: Path, split: str = "train", *, shard_index: int = 0, num_shards: int = 1,
                 workers: int = 1, strict: bool | None = None, progress: bool = True, log=print,
                 device_slot: int = 0, write_index: bool = True) -> RenderSummary:
    """Render (or resume rendering) ``split`` of ``cfg`` into ``out``.

    On resume each existing shard of this partition must match its sidecar digest and open as a
    shard of the current format with the expected frames; any other is set aside as
    ``<name>.bad-<k>`` (one ``log`` line) and rendered again, so the result equals an
    uninterrupted render. Raises OSError (``filename`` = the shard) when a shard cannot be
    written, e.g. on a full disk; the shards finished before stay and a rerun resumes.

    Other partitions may render into ``out`` at the same time: only this partition's unfinished
    temporaries are removed. device_slot: this process's first render worker among the node's
    (torchrun: ``LOCAL_RANK x workers``), for the EGL device round-robin. write_index=False
    leaves ``dataset.json`` to the caller (:func:`write_split_index`; ``complete`` is then False).
    """
    if split not in cfg.frames:
        raise ValueError(f"split '{split}' has no frame count in the config (frames: {cfg.frames})")
    if not 0 <= shard_index < num_shards:
        raise ValueError(f"--shard-index {shard_index} must be in [0, {num_shards})")
    t_start = time.perf_counter()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    n = cfg.frames[split]
    n_shards = math.ceil(n / cfg.frames_per_shard)
    mine = [i for i in range(n_shards) if i % num_shards == shard_index]
    # Alone in ``out``, every temporary is a leftover; beside other partitions, a temporary of
    # another partition's shard (or of the index) may be one being written right now.
    alone = num_shards == 1 and write_index
    for p in remove_leftovers(out, None if alone else [shard_name(i) for i in mine]):
        log(f"removed unfinished {p.name} from an interrupted run")
    if cfg.meshes.cache_dir is None:
        cfg_render = cfg.model_copy(deep=True)
        cfg_render.meshes.cache_dir = out.parent / ".mesh-cache"
    else:
        cfg_render = cfg
    models, skipped = prepare_models(cfg_render, split, strict, log=log)
    verified = _check_existing(out, mine, cfg, n, log)  # shard -> sha256, of every shard this run vouches for
    todo = [i for i in mine if i not in verified]
    frames_todo = sum(min(cfg.frames_per_shard, n - i * cfg.frames_per_shard) for i in todo)
    timings: dict[str, float] = {}

    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=frames_todo, unit="frame", desc=f"render {split}", dynamic_ncols=True)
        if skipped:
            bar.set_postfix(skipped_meshes=len(skipped))
    try:
        # OSMesa leaks a few MB per render: it always renders in worker processes that are
        # replaced after every shard.
        osmesa = cfg.render.platform == "osmesa"
        if todo and workers <= 1 and not osmesa:
            plan = device_plan(cfg, 1, device_slot)
            if plan.source:
                log(plan.describe())
            r = FrameRenderer(cfg_render, split, models, egl_device=plan.devices[0])
            try:
                for i in todo:
                    verified[i] = r.shard(i, out, progress=(lambda k: bar.update(k)) if bar else None)
            finally:
                r.close()
            timings = r.timings
        elif todo:
            procs = max(1, min(workers, len(todo)))
            plan = device_plan(cfg, procs, device_slot)
            if plan.source:
                log(plan.describe())
            ctx = mp.get_context("spawn")  # a fresh GL context per process; no forked GL state
            q = ctx.Queue()
            with ctx.Pool(procs, initializer=_worker_init,
                          initargs=(cfg_render.model_dump_json(), split, models, q,
                                    max(1, (os.cpu_count() or 1) // max(1, workers)) if workers > 1 else 0,
                                    plan.devices, ctx.Value("i", 0)),
                          maxtasksperchild=1 if osmesa else None) as pool:
                pending = pool.imap_unordered(_worker_shard, [(i, str(out)) for i in todo])
                done = 0
                it = iter(pending)
                while done < len(todo):
                    try:
                        i, t, digest = it.next(timeout=0.2)
                        verified[i] = digest
                        done += 1
                        for k, v in t.items():
                            timings[k] = timings.get(k, 0.0) + v
                    except mp.TimeoutError:
                        pass
                    while not q.empty():
                        k = q.get()
                        if bar:
                            bar.update(k)
                while not q.empty():
                    k = q.get()
                    if bar:
                        bar.update(k)
    finally:
        if bar:
            bar.close()
    record = _index_record(cfg, models)
    complete = False
    if write_index:
        complete = write_split_index(cfg, out, split, models=record, skipped=skipped, verified=verified,
                                     log=log)["complete"]
    return RenderSummary(out=out, split=split, frames=n, frames_written=frames_todo, shards_total=n_shards,
                         shards_written=len(todo),
                         shards_skipped=len(mine) - len(todo), complete=complete, skipped_meshes=skipped,
                         models=record, seconds=time.perf_counter() - t_start, timings=timings)
