"""Scene sampling: pure numpy, no GL. A frame's scene is a function of its RNG alone.

World frame: +y up, the table top is the plane y = 0 centred at the origin.
Camera poses are camera-to-world with OpenCV axes (x right, y down, z forward).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from datagen.config import CameraConfig, SceneConfig


@dataclass(frozen=True)
class ModelGeometry:
    """What placement needs of a canonical model: its convex-hull vertices in NOCS, (V,3)."""

    key: str
    category_id: int  # 1-based into the dataset categories
    hull: np.ndarray


@dataclass
class PlacedObject:
    key: str
    category_id: int  # 0 for distractors
    scale: float  # metric bbox diagonal: x_world = scale * R @ x_nocs + t
    R: np.ndarray  # (3,3) object-to-world rotation
    t: np.ndarray  # (3,) metres
    color: np.ndarray  # (3,) linear RGB in [0,1]
    metallic: float
    roughness: float


@dataclass
class Light:
    kind: str  # "directional" | "point"
    pose: np.ndarray  # (4,4) world pose (GL convention: light shines down its -z)
    color: np.ndarray  # (3,)
    intensity: float


@dataclass
class SceneSpec:
    objects: list[PlacedObject]
    camera_pose: np.ndarray  # (4,4) camera-to-world, OpenCV axes
    lights: list[Light]
    table_size: float
    table_color: np.ndarray  # (2,3) two colours of the procedural table texture
    table_pattern: int  # 0 plain noise, 1 checker, 2 stripes (wood-like)
    texture_seed: int
    background_seed: int
    ambient: np.ndarray = field(default_factory=lambda: np.full(3, 0.3))


def rotation_y(theta: float) -> np.ndarray:
    """(3,3) rotation about +y by ``theta`` radians."""
    c, s = np.cos(theta), np.sin(theta)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def axis_angle(axis: np.ndarray, theta: float) -> np.ndarray:
    """(3,3) Rodrigues rotation about unit ``axis`` (3,) by ``theta`` radians."""
    a = axis / np.linalg.norm(axis)
    k = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + np.sin(theta) * k + (1 - np.cos(theta)) * (k @ k)


def sample_upright_rotation(rng: np.random.Generator, tilt_deg: float) -> np.ndarray:
    """Random yaw about +y, then a tilt of at most ``tilt_deg`` about a random horizontal axis. (3,3)"""
    yaw = rotation_y(rng.uniform(0, 2 * np.pi))
    if tilt_deg <= 0:
        return yaw
    phi = rng.uniform(0, 2 * np.pi)
    tilt = axis_angle(np.array([np.cos(phi), 0.0, np.sin(phi)]), np.deg2rad(rng.uniform(0, tilt_deg)))
    return tilt @ yaw


def look_at_cv(eye: np.ndarray, target: np.ndarray, up: np.ndarray = np.array([0.0, 1.0, 0.0])) -> np.ndarray:
    """Camera-to-world (4,4) with OpenCV axes looking from ``eye`` (3,) at ``target`` (3,)."""
    z = target - eye
    z = z / np.linalg.norm(z)
    x = np.cross(z, up)  # OpenCV: x = y × z with y ≈ -up, so world up appears as image -y
    if np.linalg.norm(x) < 1e-8:  # looking straight down
        x = np.cross(z, np.array([0.0, 0.0, 1.0]))
    x = x / np.linalg.norm(x)
    y = np.cross(z, x)
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = x, y, z, eye
    return T


def sample_camera(rng: np.random.Generator, cam: CameraConfig) -> np.ndarray:
    """Camera on a hemisphere around the table centre. Returns (4,4) camera-to-world (OpenCV)."""
    dist = rng.uniform(*cam.distance)
    elev = np.deg2rad(rng.uniform(*cam.elevation_deg))
    azim = rng.uniform(0, 2 * np.pi)
    target = np.array([rng.uniform(-1, 1) * cam.look_jitter, 0.0, rng.uniform(-1, 1) * cam.look_jitter])
    eye = target + dist * np.array([np.cos(elev) * np.cos(azim), np.sin(elev), np.cos(elev) * np.sin(azim)])
    return look_at_cv(eye, target)


def random_color(rng: np.random.Generator) -> np.ndarray:
    """A random saturated-or-pastel colour, (3,) in [0,1]."""
    h = rng.uniform(0, 1)
    s = rng.uniform(0.1, 0.9)
    v = rng.uniform(0.25, 1.0)
    i = int(h * 6) % 6
    f = h * 6 - int(h * 6)
    p, q, t = v * (1 - s), v * (1 - f * s), v * (1 - (1 - f) * s)
    return np.array([(v, t, p), (q, v, p), (p, v, t), (p, q, v), (t, p, v), (v, p, q)][i])


def sample_lights(rng: np.random.Generator) -> list[Light]:
    """One directional key light plus 1-3 point lights above the table."""
    lights = []
    eye = np.array([rng.uniform(-1, 1), rng.uniform(1.0, 2.5), rng.uniform(-1, 1)])
    T = np.eye(4)
    T[:3, :3] = look_at_cv(eye, np.zeros(3))[:3, :3] @ np.diag([1.0, -1.0, -1.0])  # GL: shines along -z
    T[:3, 3] = eye
    lights.append(Light("directional", T, 0.8 + 0.2 * rng.uniform(size=3), rng.uniform(1.5, 3.5)))
    for _ in range(int(rng.integers(1, 4))):
        P = np.eye(4)
        P[:3, 3] = [rng.uniform(-1.5, 1.5), rng.uniform(0.6, 2.0), rng.uniform(-1.5, 1.5)]
        lights.append(Light("point", P, 0.7 + 0.3 * rng.uniform(size=3), rng.uniform(2.0, 7.0)))
    return lights


def place_object(
    rng: np.random.Generator,
    hull: np.ndarray,
    scale: float,
    tilt_deg: float,
    placed: list[tuple[np.ndarray, float]],
    half_extent: float,
    min_gap: float,
    tries: int,
) -> tuple[np.ndarray, np.ndarray, float] | None:
    """Rest an object on the table without overlapping ``placed`` footprints.

    hull: (V,3) NOCS hull vertices. placed: list of (centre_xz (2,), radius).
    Returns (R (3,3), t (3,), footprint radius) or None when no free spot was found.
    """
    R = sample_upright_rotation(rng, tilt_deg)
    pts = scale * hull @ R.T  # (V,3), object origin at 0
    radius = float(np.max(np.linalg.norm(pts[:, [0, 2]], axis=1)))
    lift = -float(pts[:, 1].min())  # bottom touches y = 0
    lim = half_extent - radius
    if lim <= 0:
        return None
    for _ in range(tries):
        c = rng.uniform(-lim, lim, size=2)
        if all(np.linalg.norm(c - pc) >= radius + pr + min_gap for pc, pr in placed):
            return R, np.array([c[0], lift, c[1]]), radius
    return None


def sample_scene(
    rng: np.random.Generator,
    models: dict[int, list[ModelGeometry]],
    distractors: list[ModelGeometry],
    scales: dict[int, tuple[float, float]],
    distractor_scale: tuple[float, float],
    scene: SceneConfig,
    camera: CameraConfig,
) -> SceneSpec:
    """Sample one CAMERA-style table-top scene.

    models: category id -> candidate models. distractors: models placed as category 0.
    scales: category id -> metric diagonal range. Objects that do not fit are dropped.
    """
    table = float(rng.uniform(*scene.table_size))
    cats = sorted(models)
    n_obj = int(rng.integers(scene.objects[0], scene.objects[1] + 1))
    n_dis = int(rng.integers(scene.distractors[0], scene.distractors[1] + 1)) if distractors else 0
    wanted: list[tuple[ModelGeometry, int, float]] = []
    for _ in range(n_obj):
        cid = cats[int(rng.integers(len(cats)))]
        m = models[cid][int(rng.integers(len(models[cid])))]
        wanted.append((m, cid, float(rng.uniform(*scales[cid]))))
    for _ in range(n_dis):
        m = distractors[int(rng.integers(len(distractors)))]
        wanted.append((m, 0, float(rng.uniform(*distractor_scale))))
    placed: list[tuple[np.ndarray, float]] = []
    objects = []
    for m, cid, s in wanted:
        # Draw the appearance before placement so the RNG stream does not depend on success.
        color, metallic, rough = random_color(rng), float(rng.uniform(0, 0.4)), float(rng.uniform(0.3, 0.9))
        res = place_object(rng, m.hull, s, scene.tilt_deg, placed, table / 2 * 0.85, scene.min_gap,
                           scene.max_placement_tries)
        if res is None:
            continue
        R, t, r = res
        placed.append((t[[0, 2]], r))
        objects.append(PlacedObject(m.key, cid, s, R, t, color, metallic, rough))
    return SceneSpec(
        objects=objects,
        camera_pose=sample_camera(rng, camera),
        lights=sample_lights(rng),
        table_size=table,
        table_color=np.stack([random_color(rng), random_color(rng)]),
        table_pattern=int(rng.integers(3)),
        texture_seed=int(rng.integers(2**31)),
        background_seed=int(rng.integers(2**31)),
        ambient=np.full(3, rng.uniform(0.15, 0.4)),
    )


def object_pose_in_camera(obj: PlacedObject, camera_pose: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """(s, R (3,3), t (3,)) with x_cam = s R x_nocs + t in the OpenCV camera frame."""
    W2C = np.linalg.inv(camera_pose)
    R = W2C[:3, :3] @ obj.R
    t = W2C[:3, :3] @ obj.t + W2C[:3, 3]
    return obj.scale, R, t
