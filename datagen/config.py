"""Typed configuration of the data generator (the ``data`` section of a pipeline config).

Units: metres and degrees. Every random choice derives from ``seed``.
"""
from __future__ import annotations

import copy
from pathlib import Path
from typing import Annotated, Any, Literal, Optional, Sequence

from pydantic import Field, field_validator, model_validator

from drpose.utils.config import ConfigError, StrictModel, read_yaml, validate_config

NOCS_CATEGORIES = ("bottle", "bowl", "camera", "can", "laptop", "mug")
NOCS_SYNSETS = {
    "bottle": "02876657",
    "bowl": "02880940",
    "camera": "02942699",
    "can": "02946921",
    "laptop": "03642806",
    "mug": "03797390",
}
# Metric bbox diagonals (metres) typical of CAMERA/REAL275 instances.
DEFAULT_SCALE = {
    "bottle": (0.16, 0.30),
    "bowl": (0.13, 0.24),
    "camera": (0.11, 0.20),
    "can": (0.11, 0.20),
    "laptop": (0.32, 0.50),
    "mug": (0.11, 0.18),
}
AXES = ("+x", "-x", "+y", "-y", "+z", "-z")
Range = tuple[float, float]


def _check_range(v: Range, name: str, lo: float | None = None) -> Range:
    if v[0] > v[1]:
        raise ValueError(f"{name}: min {v[0]} > max {v[1]}")
    if lo is not None and v[0] < lo:
        raise ValueError(f"{name}: values must be >= {lo}")
    return v


class CategoryConfig(StrictModel):
    """One object category and where its meshes come from."""

    name: str
    symmetry: Literal["none", "y"] = "none"
    scale: Optional[Range] = None  # metric bbox diagonal range; default per NOCS category
    source: Literal["procedural", "shapenet", "folder"] = "procedural"
    folder: Optional[Path] = None  # source=folder: meshes (.obj/.ply/.stl/.glb/.gltf/.off)
    synset: Optional[str] = None  # source=shapenet: defaults to the NOCS synset of the name
    up: Literal["+x", "-x", "+y", "-y", "+z", "-z"] = "+y"  # file's up axis (folder meshes)
    front: Literal["+x", "-x", "+y", "-y", "+z", "-z"] = "+x"  # file's front axis
    models: int = Field(8, ge=1)  # procedural: number of instances; others: cap on files used

    @model_validator(mode="after")
    def _check(self):
        if self.scale is None:
            if self.name not in DEFAULT_SCALE:
                raise ValueError(f"category '{self.name}': 'scale' [min, max] metres is required")
            self.__dict__["scale"] = DEFAULT_SCALE[self.name]
        _check_range(self.scale, "scale", lo=1e-3)
        if self.source == "procedural" and self.name not in NOCS_CATEGORIES:
            raise ValueError(
                f"category '{self.name}': procedural meshes exist only for {', '.join(NOCS_CATEGORIES)}; "
                "use source: folder"
            )
        if self.source == "folder" and self.folder is None:
            raise ValueError(f"category '{self.name}': source 'folder' needs 'folder'")
        if self.up[1] == self.front[1]:
            raise ValueError(f"category '{self.name}': up {self.up} and front {self.front} share an axis")
        return self


def default_categories() -> list[CategoryConfig]:
    sym = {"bottle": "y", "bowl": "y", "can": "y"}
    return [CategoryConfig(name=c, symmetry=sym.get(c, "none")) for c in NOCS_CATEGORIES]


class MeshConfig(StrictModel):
    """Mesh loading, cleaning and the train/val split of instances."""

    shapenet_root: Optional[Path] = None
    cache_dir: Optional[Path] = None  # default: <out>/../.mesh-cache
    max_faces: int = Field(20000, ge=100)  # decimate above this; skip if still above hard cap
    hard_face_cap: int = Field(200000, ge=100)
    merge_tolerance: float = Field(1e-6, ge=0)  # relative to the bbox diagonal
    val_fraction: float = Field(0.25, ge=0.0, le=0.9)  # held-out instances per category
    strict: bool = False  # a bad mesh is an error instead of a counted skip


class CameraConfig(StrictModel):
    width: int = Field(640, ge=16)
    height: int = Field(480, ge=16)
    fx: float = 577.5
    fy: float = 577.5
    cx: float = 319.5
    cy: float = 239.5
    distance: Range = (0.55, 1.1)  # metres from the table centre
    elevation_deg: Range = (25.0, 70.0)  # above the table plane
    look_jitter: float = Field(0.05, ge=0)  # metres of random look-at offset on the table
    znear: float = 0.05
    zfar: float = 20.0

    @field_validator("distance", "elevation_deg")
    @classmethod
    def _rng(cls, v, info):
        return _check_range(v, info.field_name)


class SceneConfig(StrictModel):
    objects: tuple[int, int] = (1, 5)  # objects of the configured categories per frame
    distractors: tuple[int, int] = (0, 1)  # category-0 objects (seeded primitives: box, cylinder, capsule, blob)
    tilt_deg: float = Field(8.0, ge=0, le=90)  # max tilt away from upright
    table_size: Range = (0.9, 1.6)  # metres, square side
    min_gap: float = Field(0.01, ge=0)  # metres between object footprints
    background: Optional[Path] = None  # folder of images; default procedural
    max_placement_tries: int = Field(200, ge=1)

    @field_validator("objects", "distractors")
    @classmethod
    def _count(cls, v, info):
        if v[0] < 0 or v[0] > v[1]:
            raise ValueError(f"{info.field_name}: need 0 <= min <= max")
        return v


class NoiseConfig(StrictModel):
    enabled: bool = False
    sigma_base: float = Field(0.001, ge=0)  # metres
    sigma_quadratic: float = Field(0.0019, ge=0)  # metres per metre^2 of depth (Kinect-like)
    edge_dropout: float = Field(0.3, ge=0, le=1)  # probability of dropping a depth-edge pixel
    holes: int = Field(3, ge=0)  # random elliptical holes per frame
    hole_radius: Range = (3.0, 12.0)  # pixels

    @field_validator("hole_radius")
    @classmethod
    def _radius(cls, v: Range) -> Range:
        if not 0 < v[0] <= v[1]:
            raise ValueError(f"hole_radius {list(v)}: need 0 < min <= max pixels")
        return v


class RenderConfig(StrictModel):
    platform: Literal["egl", "osmesa"] = "egl"
    completion_points: int = Field(2048, ge=256)
    handle_min_pixels: int = Field(20, ge=1)
    min_visible_pixels: int = Field(1, ge=0)  # instances below are dropped from the tables
    # EGL device index per render worker, round-robin (datagen.cluster.egl_device_plan); None:
    # spread over the visible GPUs. A machine setting (MACHINE_KEYS): which GPU renders changes
    # no pixel, so it is recorded with the config (a run's config.yaml, ``config show``) but
    # left out of what identifies the data (data_record: dataset.json, the data stage's hash).
    egl_devices: Optional[list[Annotated[int, Field(ge=0)]]] = Field(None, min_length=1)


class DataConfig(StrictModel):
    seed: int = 0
    frames: dict[str, int] = Field(default_factory=lambda: {"train": 100, "val": 20})
    frames_per_shard: int = Field(50, ge=1)
    categories: list[CategoryConfig] = Field(default_factory=default_categories)
    meshes: MeshConfig = Field(default_factory=MeshConfig)
    camera: CameraConfig = Field(default_factory=CameraConfig)
    scene: SceneConfig = Field(default_factory=SceneConfig)
    noise: NoiseConfig = Field(default_factory=NoiseConfig)
    render: RenderConfig = Field(default_factory=RenderConfig)

    @field_validator("frames")
    @classmethod
    def _frames(cls, v):
        for k, n in v.items():
            if k not in ("train", "val", "test"):
                raise ValueError(f"split '{k}': splits are train, val, test")
            if n < 0:
                raise ValueError(f"split '{k}': frame count must be >= 0")
        return v

    @model_validator(mode="after")
    def _unique(self):
        names = [c.name for c in self.categories]
        dup = {n for n in names if names.count(n) > 1}
        if dup:
            raise ValueError(f"categories: duplicate names {sorted(dup)}")
        if not names:
            raise ValueError("categories: at least one category is needed")
        return self

    def category_names(self) -> list[str]:
        return [c.name for c in self.categories]


# Dotted keys of DataConfig that say where rendering runs, not what it renders: kept in the
# config's own dump, dropped by data_record.
MACHINE_KEYS = ("render.egl_devices",)


def without_machine_keys(record: Any) -> Any:
    """A copy of a dumped data config (a dict) without :data:`MACHINE_KEYS`; anything else as it is."""
    if not isinstance(record, dict):
        return record
    out = copy.deepcopy(record)
    for key in MACHINE_KEYS:
        *path, last = key.split(".")
        node = out
        for part in path:
            node = node.get(part) if isinstance(node, dict) else None
        if isinstance(node, dict):
            node.pop(last, None)
    return out


def data_record(cfg: DataConfig) -> dict:
    """What identifies a dataset: ``cfg.model_dump(mode="json")`` without :data:`MACHINE_KEYS`.
    dataset.json records it, the pipeline's data stage hashes it and compares it to adopt
    splits rendered by ``drpose-data render``."""
    return without_machine_keys(cfg.model_dump(mode="json"))


def load_data_config(path: str | Path, overrides: Sequence[str] = ()) -> DataConfig:
    """Load a data config: a pipeline config's ``data`` section, or a file that is only that.

    ``overrides``: ``KEY=VALUE`` with a dotted key into the data section (``render.egl_devices=[0,1]``;
    a leading ``data.`` is optional), merged before validation by the rules of
    :mod:`drpose.utils.overrides` (docs/pipeline.md, "Overrides on the command line"): an error in a
    key they set names ``command line``, a relative path they give is relative to the current directory.
    """
    raw = read_yaml(path)
    wrapped = "data" in raw
    section = raw["data"] if wrapped else raw
    prefix = "data" if wrapped else ""
    if overrides:
        from drpose.utils.overrides import apply_overrides, override_source, parse_data_override

        parsed = [parse_data_override(o) for o in overrides]
        section = apply_overrides({"data": section}, parsed)["data"]
        cfg = validate_config(DataConfig, section, str(path), prefix=prefix, source_for=lambda key: override_source(
            key if wrapped else f"data.{key}", parsed, str(path)))
    else:
        cfg = validate_config(DataConfig, section, str(path), prefix=prefix)
    base = Path(path).resolve().parent
    # Relative mesh/background folders are relative to the config file.
    for c in cfg.categories:
        if c.folder is not None and not c.folder.is_absolute():
            c.folder = (base / c.folder).resolve()
    if cfg.meshes.shapenet_root is not None and not cfg.meshes.shapenet_root.is_absolute():
        cfg.meshes.shapenet_root = (base / cfg.meshes.shapenet_root).resolve()
    if cfg.scene.background is not None and not cfg.scene.background.is_absolute():
        cfg.scene.background = (base / cfg.scene.background).resolve()
    for c in cfg.categories:
        if c.source == "shapenet" and cfg.meshes.shapenet_root is None:
            raise ConfigError(f"{path}: data.categories[{c.name}]: source 'shapenet' needs data.meshes.shapenet_root")
    return cfg
