"""Headless rendering of a :class:`SceneSpec` with pyrender.

One SEG pass gives instance ids and depth (the only pass without multisampling, so mask
and depth agree exactly); one lit pass gives RGB (multisampled, composited over the
background with its coverage alpha). One OffscreenRenderer per process, reused.
"""
from __future__ import annotations

import os
import sys
import time
from contextlib import contextmanager
from dataclasses import dataclass

import numpy as np

from datagen.scene import SceneSpec

TABLE_SEG = 255  # seg colour of the table; maps to mask 0 but keeps its depth
GL_FROM_CV = np.diag([1.0, -1.0, -1.0, 1.0])  # OpenCV camera axes -> OpenGL camera axes


def select_platform(platform: str) -> None:
    """Set PYOPENGL_PLATFORM before pyrender/OpenGL are imported; refuse a conflicting switch."""
    current = os.environ.get("PYOPENGL_PLATFORM")
    if "OpenGL" in sys.modules and current and current != platform:
        raise RuntimeError(
            f"OpenGL was already imported with PYOPENGL_PLATFORM={current}; cannot switch to '{platform}' "
            "in the same process"
        )
    os.environ["PYOPENGL_PLATFORM"] = platform


@contextmanager
def _egl_device(device: int | None):
    """``EGL_DEVICE_ID`` = device while the block runs: pyrender reads it when an
    OffscreenRenderer creates its context, and the caller's environment is left as it was."""
    if device is None:
        yield
        return
    before = os.environ.get("EGL_DEVICE_ID")
    os.environ["EGL_DEVICE_ID"] = str(int(device))
    try:
        yield
    finally:
        if before is None:
            os.environ.pop("EGL_DEVICE_ID", None)
        else:
            os.environ["EGL_DEVICE_ID"] = before


@dataclass
class RenderResult:
    color: np.ndarray  # (H,W,3) uint8
    depth: np.ndarray  # (H,W) float32 metres, 0 = nothing
    instance: np.ndarray  # (H,W) uint8, 0 background/table, k = k-th object of the spec (1-based)
    timings: dict = None  # seconds per step: build, seg, lit


def procedural_texture(seed: int, colors: np.ndarray, pattern: int, size: int = 256) -> np.ndarray:
    """Table texture (size,size,3) uint8: two-colour noise, checker or wood-like stripes."""
    rng = np.random.default_rng(seed)
    u, v = np.meshgrid(np.linspace(0, 1, size, endpoint=False), np.linspace(0, 1, size, endpoint=False))
    noise = smooth_noise(rng, size, cells=8)
    if pattern == 1:
        n = int(rng.integers(4, 12))
        w = ((np.floor(u * n) + np.floor(v * n)) % 2).astype(float)
        w = 0.85 * w + 0.15 * noise
    elif pattern == 2:
        freq = rng.uniform(10, 30)
        w = 0.5 + 0.5 * np.sin(2 * np.pi * (freq * v + 2.0 * noise))
    else:
        w = noise
    img = colors[0][None, None] * (1 - w[..., None]) + colors[1][None, None] * w[..., None]
    img = img * (0.9 + 0.1 * rng.uniform(size=(size, size, 1)))
    return (np.clip(img, 0, 1) * 255).astype(np.uint8)


def smooth_noise(rng: np.random.Generator, size: int, cells: int = 8) -> np.ndarray:
    """Bilinearly upsampled value noise (size,size) in [0,1]."""
    g = rng.uniform(size=(cells + 1, cells + 1))
    x = np.linspace(0, cells, size, endpoint=False)
    i = x.astype(int)
    f = x - i
    f = f * f * (3 - 2 * f)
    top = g[i][:, i] * (1 - f)[None] + g[i][:, i + 1] * f[None]
    bot = g[i + 1][:, i] * (1 - f)[None] + g[i + 1][:, i + 1] * f[None]
    return top * (1 - f)[:, None] + bot * f[:, None]


def procedural_background(seed: int, width: int, height: int) -> np.ndarray:
    """Background (H,W,3) uint8: a vertical gradient 'room' with soft blotches.

    Drawn at quarter resolution and upsampled: it is smooth, and full-size noise costs ~15 ms.
    """
    from PIL import Image

    rng = np.random.default_rng(seed)
    w, h = max(2, width // 4), max(2, height // 4)
    c0, c1 = rng.uniform(0.1, 0.9, size=3), rng.uniform(0.1, 0.9, size=3)
    t = np.linspace(0, 1, h)[:, None, None]
    grad = c0 * (1 - t) + c1 * t
    n = smooth_noise(rng, max(w, h), cells=int(rng.integers(3, 10)))[:h, :w]
    img = (np.clip(grad * (0.75 + 0.5 * n[..., None]), 0, 1) * 255).astype(np.uint8)
    return np.asarray(Image.fromarray(img).resize((width, height), Image.BILINEAR))


class SceneRenderer:
    """Owns one OffscreenRenderer and a cache of pyrender meshes, one per model key."""

    def __init__(self, width: int, height: int, K: np.ndarray, platform: str = "egl",
                 znear: float = 0.05, zfar: float = 20.0, egl_device: int | None = None):
        """egl_device: the EGL device to render on (``EGL_DEVICE_ID``, datagen.cluster); None: as set."""
        select_platform(platform)
        import pyrender  # noqa: deferred until the platform is chosen

        self._pr = pyrender
        self.width, self.height = width, height
        # pyrender samples pixel u at u + 0.5; the NOCS convention puts pixel centres at integer u,
        # so shift the principal point by half a pixel (measured, see docs/shard-format.md).
        self.camera = pyrender.IntrinsicsCamera(
            fx=K[0, 0], fy=K[1, 1], cx=K[0, 2] + 0.5, cy=K[1, 2] + 0.5, znear=znear, zfar=zfar
        )
        try:
            with _egl_device(egl_device if platform == "egl" else None):
                self.renderer = pyrender.OffscreenRenderer(width, height)
        except ValueError as e:  # pyrender's words for an index past EGL's device list
            if egl_device is None or "Invalid device ID" not in str(e):
                raise
            raise ValueError(f"render.egl_devices / EGL_DEVICE_ID: EGL device {egl_device} does not exist here "
                             f"(pyrender: {e})") from None

        resident: set = set()
        self._resident = resident

        class OrderedScene(pyrender.Scene):
            # pyrender keeps lights in a set, so their summation order (and the last bit of the
            # colour) would follow memory addresses; a fixed order makes renders reproducible.
            @property
            def light_nodes(self):
                return sorted(super().light_nodes, key=lambda n: n.name)

            # pyrender deletes the GL buffers of every mesh absent from the frame being drawn and
            # re-uploads them when it returns (~40 ms a frame); reporting every mesh created so far
            # keeps them resident. Only mesh *nodes* are drawn, so this changes no pixel.
            @property
            def meshes(self):
                return super().meshes | resident

        self._scene_cls = OrderedScene
        self._geometry: dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}
        self._meshes: dict[str, object] = {}
        self._table = None

    def add_model(self, key: str, vertices: np.ndarray, faces: np.ndarray, normals: np.ndarray) -> None:
        """Register a canonical model: vertices (V,3), faces (F,3), vertex normals (V,3)."""
        self._geometry[key] = (np.asarray(vertices, np.float32), np.asarray(faces, np.int64),
                               np.asarray(normals, np.float32))

    def _mesh(self, key: str):
        if key not in self._meshes:
            if key not in self._geometry:
                raise KeyError(f"model '{key}' was not registered with the renderer")
            v, f, n = self._geometry[key]
            # Double-sided: a reversed copy with flipped normals, so SEG (always back-face
            # culled) has no holes on open or badly wound meshes.
            pos = np.concatenate([v, v])
            nor = np.concatenate([n, -n])
            idx = np.concatenate([f, f[:, ::-1] + len(v)]).astype(np.uint32)
            mat = self._pr.MetallicRoughnessMaterial(baseColorFactor=[0.5, 0.5, 0.5, 1.0])
            prim = self._pr.Primitive(positions=pos, normals=nor, indices=idx, material=mat)
            self._meshes[key] = self._pr.Mesh([prim])
            self._resident.add(self._meshes[key])
        return self._meshes[key]

    def _table_mesh(self, texture: np.ndarray):
        """The unit table quad (scaled by its node), with this frame's texture."""
        pr = self._pr
        mat = pr.MetallicRoughnessMaterial(
            baseColorTexture=pr.Texture(source=texture, source_channels="RGB"),
            metallicFactor=0.0, roughnessFactor=0.8,
        )
        if self._table is None:
            pos = np.array([[-0.5, 0, -0.5], [0.5, 0, -0.5], [0.5, 0, 0.5], [-0.5, 0, 0.5]], np.float32)
            uv = np.array([[0, 0], [1, 0], [1, 1], [0, 1]], np.float32)
            idx = np.array([[0, 2, 1], [0, 3, 2]], np.uint32)  # facing +y
            nor = np.tile(np.array([[0, 1, 0]], np.float32), (4, 1))
            self._table = pr.Mesh([pr.Primitive(positions=pos, normals=nor, texcoord_0=uv, indices=idx,
                                                material=mat)])
        else:
            self._table.primitives[0].material = mat
        return self._table

    def render(self, spec: SceneSpec, background: np.ndarray | None = None) -> RenderResult:
        pr = self._pr
        t0 = time.perf_counter()
        scene = self._scene_cls(bg_color=[0.0, 0.0, 0.0, 0.0], ambient_light=spec.ambient)
        seg_map = {}
        for k, obj in enumerate(spec.objects, start=1):
            mesh = self._mesh(obj.key)
            mesh.primitives[0].material = pr.MetallicRoughnessMaterial(
                baseColorFactor=[*obj.color, 1.0], metallicFactor=obj.metallic, roughnessFactor=obj.roughness
            )
            pose = np.eye(4)
            pose[:3, :3] = obj.scale * obj.R
            pose[:3, 3] = obj.t
            node = scene.add(mesh, pose=pose)
            seg_map[node] = (k, k, k)
        tex = procedural_texture(spec.texture_seed, spec.table_color, spec.table_pattern)
        table_node = scene.add(self._table_mesh(tex), pose=np.diag([spec.table_size, 1.0, spec.table_size, 1.0]))
        seg_map[table_node] = (TABLE_SEG,) * 3
        scene.add(self.camera, pose=spec.camera_pose @ GL_FROM_CV)
        for i, light in enumerate(spec.lights):
            cls = pr.DirectionalLight if light.kind == "directional" else pr.PointLight
            scene.add(cls(color=light.color, intensity=light.intensity), pose=light.pose, name=f"light-{i:02d}")

        t1 = time.perf_counter()
        seg, depth = self.renderer.render(scene, flags=pr.RenderFlags.SEG, seg_node_map=seg_map)
        inst = seg[..., 0].copy()
        inst[inst == TABLE_SEG] = 0
        t2 = time.perf_counter()
        rgba, _ = self.renderer.render(scene, flags=pr.RenderFlags.RGBA)
        t3 = time.perf_counter()
        color = np.ascontiguousarray(rgba[..., :3])
        if background is not None:
            if rgba.shape[-1] == 4:
                alpha = rgba[..., 3:4].astype(np.uint16)
            else:  # OSMesa ignores RGBA (and has no multisampling): coverage is the SEG silhouette
                alpha = np.where(seg[..., :1] > 0, 255, 0).astype(np.uint16)
            # pyrender's output is premultiplied by coverage: out = rgb + bg * (1 - a), in integers.
            rgb = color.astype(np.uint16) + (background.astype(np.uint16) * (255 - alpha) + 127) // 255
            color = np.minimum(rgb, 255).astype(np.uint8)
        timings = {"scene_build": t1 - t0, "seg_pass": t2 - t1, "lit_pass": t3 - t2,
                   "composite": time.perf_counter() - t3}
        return RenderResult(color=color, depth=depth.astype(np.float32), instance=inst, timings=timings)

    def close(self) -> None:
        if self.renderer is not None:
            self.renderer.delete()
            self.renderer = None
