"""End-to-end DR-Pose inference on one RGB-D frame (docs/networks.md; paper §III).

Per frame and detected instance:

1. **Points** (:func:`drpose.data.observed.observed_points`, the rule training uses;
   docs/networks.md): pixels with mask and depth > 0; at most ``max_source_points``
   (the registration net's, 6000 in the paper preset) of them, drawn at random without replacement, back-projected to metres in the
   camera frame ("full points", the registration source); resampled to exactly
   ``n_points`` (1024; random subset, or cyclic ``wrap`` padding) for completion and
   deformation. Fewer than ``min_points`` (32) pixels: status ``too_few_points``. With a
   :class:`drpose.camera.Camera` whose lens has distortion, the kept pixels are undistorted
   (OpenCV, docs/inference.md) before back-projection: same pixels and depths, corrected rays.
2. **Completion** (docs/networks.md, Completion), only for ``completion_categories``: centre at the centroid,
   divide by D = 2 max radius, run the completion net, map back to metres. The
   deformation net gets ``fine`` = [1152 predicted, 1024 input] points
   (``completion_output='fine'``, the CAMERA25 rule) or only the predicted ones
   (``'pred'``, the REAL275 rule); other categories get the raw 1024 points.
3. **Deformation** (docs/networks.md, Deformation): metric instance points + category prior (NOCS) ->
   deformed prior S (1024, 3); ``size`` = 2 max |S| per axis (docs/pipeline.md, `size_quantile`).
4. **Registration** (docs/networks.md, Registration): sources = full points, targets = S; per coarse source
   point a predicted NOCS coordinate (scaled by the network's factor gamma unless the
   checkpoint was trained without it) and its matched raw observed point.
5. **Pose** (docs/real-data.md, RANSAC-Umeyama): NOCS RANSAC-Umeyama from predicted NOCS to matched
   points (128 hypotheses of 5, threshold 10 % of the NOCS diameter, fail below 10 %
   inliers): x_cam = s R x_nocs + t. A failed fit is status ``ransac_failed``.

Flagged instances (``too_few_points``, ``ransac_failed``) get NaN-filled ``sRT``/``R``/
``t``/``scale`` -- never a stand-in identity pose. ``drpose.eval`` keeps such predictions
as detections that match nothing (IoU 0, infinite pose error), i.e. they count as false
positives/misses, the honest counterpart of the reference's identity pose.

Every stage runs once per frame for all valid instances (the deformation net once per
distinct input size: completed and raw instances have different point counts, and
grouping keeps each instance's result exactly what it would be alone). The networks
run in ``eval()`` under ``torch.inference_mode`` on the estimator's device; RANSAC runs in
float64 on the CPU (a few hundred correspondences). Randomness (point subsets, RANSAC
samples) comes from ``np.random.default_rng`` seeded by the estimator's ``seed`` and the
per-call ``seed``: the same inputs give the same poses.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal, Sequence

import numpy as np
import torch
from torch import Tensor, nn

from drpose.camera import Camera, backproject_pixels
from drpose.data.observed import ObservedPoints, observed_points
from drpose.geometry import ransac_umeyama, similarity_matrix
from drpose.inference import INFERENCE_SPEC, MAX_TABLE_HEIGHT, InferenceSpec, read_inference_spec
from drpose.models import (
    MODEL_REGISTRY,
    CompletionNet,
    DeformationNet,
    RegistrationNet,
    build_from_checkpoint,
    pad_clouds,
)
from drpose.models.points import denormalize_points, normalize_points
from drpose.models.prior import PriorsFileError, load_priors
from drpose.utils.device import resolve_device
from drpose.utils.errors import strip_torch_advice

if TYPE_CHECKING:
    from drpose.models.segmentation import Detections
    from drpose.segmenter import Segmenter

__all__ = [
    "InstanceResult",
    "PoseEstimator",
    "EstimatorInputError",
    "STATUSES",
    "prior_size",
]

STATUSES = ("ok", "too_few_points", "ransac_failed")
# Observed clouds whose bounding-box diagonal is below this (metres) are degenerate
# (e.g. every pixel back-projects to one point) and treated like too few points.
_MIN_EXTENT = 1e-6


class EstimatorInputError(ValueError):
    """Bad input to :class:`PoseEstimator` (shapes, dtypes, ids, files); names what is wrong."""


@dataclass
class InstanceResult:
    """One detection's estimate.

    Attributes:
        category_id: 1-based into the estimator's categories.
        category: its name.
        score: detector score (passed through).
        status: 'ok' | 'too_few_points' | 'ransac_failed'.
        sRT: (4, 4) float64 [[s R, t], [0, 1]], x_cam = s R x_nocs + t (metres); NaN
            unless status is 'ok'.
        scale: s (metres per NOCS unit; NaN unless ok). R: (3, 3), t: (3,) (NaN unless ok).
        size: (3,) NOCS box extents, 2 max |deformed prior| per axis (docs/pipeline.md `size_quantile`; the estimator's
            ``size_quantile`` < 1 takes that quantile of |deformed prior| instead of the max); for
            ``too_few_points`` the undeformed prior's extents. Metric size = s * size.
        num_points: valid pixels (mask and depth > 0) before the 6000 cap.
        deformed_prior: (Np, 3) float32 NOCS, or None when the networks did not run.
        nocs: (Nc, 3) predicted NOCS of the coarse source points, or None.
        matched_points: (Nc, 3) their matched observed points (metres), or None.
        inlier_ratio: RANSAC's best inlier ratio (0 when it did not run).
    """

    category_id: int
    category: str
    score: float
    status: str
    sRT: np.ndarray
    scale: float
    R: np.ndarray
    t: np.ndarray
    size: np.ndarray
    num_points: int
    deformed_prior: np.ndarray | None = None
    nocs: np.ndarray | None = None
    matched_points: np.ndarray | None = None
    inlier_ratio: float = 0.0

    @property
    def ok(self) -> bool:
        return self.status == "ok"

    def to_json(self) -> dict[str, Any]:
        """Plain JSON-safe dict (NaN -> None) without the point arrays."""

        def clean(a: Any) -> Any:
            if isinstance(a, np.ndarray):
                return clean(a.tolist())
            if isinstance(a, list):
                return [clean(x) for x in a]
            if isinstance(a, float) and not math.isfinite(a):
                return None
            return a

        metric = self.scale * self.size if self.ok else np.full(3, np.nan)
        return {
            "category_id": int(self.category_id),
            "category": self.category,
            "score": float(self.score),
            "status": self.status,
            "sRT": clean(self.sRT),
            "scale": clean(float(self.scale)),
            "R": clean(self.R),
            "t": clean(self.t),
            "size": clean(self.size),
            "metric_size": clean(metric),
            "num_points": int(self.num_points),
            "inlier_ratio": float(self.inlier_ratio),
        }


def prior_size(prior: Tensor | np.ndarray, quantile: float = 1.0) -> np.ndarray:
    """NOCS extents of a point set (P, 3): 2 max |p| per axis (the reference's size rule), or with
    ``quantile`` < 1, 2 * that quantile of |p| per axis, which ignores a few stray points."""
    p = np.abs(np.asarray(prior.detach().cpu() if isinstance(prior, Tensor) else prior, np.float64))
    return 2.0 * (p.max(axis=0) if quantile >= 1.0 else np.quantile(p, quantile, axis=0))


def _nan_pose() -> tuple[np.ndarray, float, np.ndarray, np.ndarray]:
    return np.full((4, 4), np.nan), math.nan, np.full((3, 3), np.nan), np.full(3, np.nan)


def _numpy_depth(depth: Tensor | np.ndarray) -> np.ndarray:
    """(H, W) depth as numpy (a tensor leaves autograd and the device), for the segmenter's code."""
    return depth.detach().cpu().numpy() if isinstance(depth, Tensor) else np.asarray(depth)


def _check_camera_size(shape: tuple[int, ...], cam: Camera) -> None:
    """Raise :class:`EstimatorInputError` unless a depth of ``shape`` (H, W) is the camera's size."""
    if (cam.height, cam.width) != tuple(shape):
        raise EstimatorInputError(f"depth is {shape[1]}x{shape[0]} but the camera ({cam.source}) is {cam.size}")


class PoseEstimator:
    """DR-Pose inference: completion -> deformation -> registration -> RANSAC-Umeyama.

    Args:
        priors: (C, Np, 3) category priors in NOCS units, row k-1 = category id k.
        categories: C names (category id k = categories[k-1]).
        completion: completion network, or None when no category uses completion.
        deformation: deformation network (``num_categories`` 1 or >= C; 0-based heads).
        registration: registration network.
        completion_categories: names that go through completion (names not in
            ``categories`` are ignored, so a config default listing all NOCS categories works).
        device: 'auto' (CUDA when available), 'cpu', 'cuda', or a torch.device.
        n_points: points for completion/deformation (1024).
        max_source_points: cap on the registration source (None: the registration net's
            ``max_source_points``, the cap it was trained with).
        min_points: fewer valid pixels -> 'too_few_points' (32; raised to the
            registration net's ``min_source_points`` if that is larger).
        completion_output: 'fine' (predicted + input copy, the CAMERA25 rule of docs/networks.md) or 'pred'
            (predicted only, the REAL275 rule).
        use_scaling_factors: fit on gamma-scaled NOCS (True) or the unscaled A @ P.
        ransac_iters, ransac_threshold, ransac_confidence, ransac_min_inlier_ratio,
        ransac_sample_size: :func:`drpose.geometry.ransac_umeyama` settings (NOCS values).
        seed: base seed of the point sampling and RANSAC.
        keep_correspondences: store ``nocs``/``matched_points`` in the results.
        size_quantile: 1 = the reference's size rule, 2 max |deformed prior| per axis; q < 1 =
            2 * the q-quantile of |deformed prior| per axis, robust to the few stray points of a
            deformed prior that the max picks up (docs/status.md).
        detected_mask_erosion: pixels :meth:`pose_masks` erodes off the segmenter's masks before
            :meth:`estimate_rgbd` (and the evaluate stage, ``predict``) take their points; 0: none.
        detected_mask_min_height: metres above the frame's table plane below which
            :meth:`pose_masks` drops a segmenter mask's pixels (before the erosion); 0: none.
    """

    def __init__(
        self,
        priors: Tensor | np.ndarray,
        categories: Sequence[str],
        completion: CompletionNet | None,
        deformation: DeformationNet,
        registration: RegistrationNet,
        *,
        completion_categories: Sequence[str] = (),
        device: str | torch.device = "auto",
        n_points: int = 1024,
        max_source_points: int | None = None,
        min_points: int = 32,
        completion_output: Literal["fine", "pred"] = "fine",
        use_scaling_factors: bool = True,
        ransac_iters: int = 128,
        ransac_threshold: float = 0.1,
        ransac_confidence: float = 0.99,
        ransac_min_inlier_ratio: float = 0.1,
        ransac_sample_size: int = 5,
        seed: int = 0,
        keep_correspondences: bool = True,
        size_quantile: float = 1.0,
        detected_mask_erosion: int = 0,
        detected_mask_min_height: float = 0.0,
    ) -> None:
        if not (isinstance(detected_mask_erosion, (int, np.integer)) and 0 <= detected_mask_erosion <= 16):
            raise EstimatorInputError(f"detected_mask_erosion must be an integer in [0, 16] pixels, "
                                      f"got {detected_mask_erosion!r}")
        if not 0.0 <= float(detected_mask_min_height) <= MAX_TABLE_HEIGHT:
            raise EstimatorInputError(f"detected_mask_min_height must be in [0, {MAX_TABLE_HEIGHT}] metres, "
                                      f"got {detected_mask_min_height!r}")
        self.device = resolve_device(device)
        pri = torch.as_tensor(priors).detach()
        if pri.dim() != 3 or pri.shape[-1] != 3 or pri.shape[1] < 3 or not pri.is_floating_point():
            raise EstimatorInputError(f"priors must be a float (C, Np, 3) tensor, got {pri.dtype} {tuple(pri.shape)}")
        if not bool(torch.isfinite(pri).all()):
            raise EstimatorInputError("priors contain NaN or inf")
        self.categories = [str(c) for c in categories]
        if len(self.categories) != pri.shape[0]:
            raise EstimatorInputError(f"{len(self.categories)} categories but {pri.shape[0]} priors")
        if len(set(self.categories)) != len(self.categories):
            raise EstimatorInputError(f"duplicate category names: {self.categories}")
        self.priors = pri.to(self.device, torch.float32)
        if max_source_points is None:
            max_source_points = int(getattr(registration.config, "max_source_points", 6000))
        for name, v in (("n_points", n_points), ("max_source_points", max_source_points), ("min_points", min_points),
                        ("ransac_iters", ransac_iters), ("ransac_sample_size", ransac_sample_size)):
            if int(v) < 1:
                raise EstimatorInputError(f"{name} must be >= 1, got {v}")
        if completion_output not in ("fine", "pred"):
            raise EstimatorInputError(f"completion_output must be 'fine' or 'pred', got {completion_output!r}")
        if not isinstance(deformation, nn.Module) or not isinstance(registration, nn.Module):
            raise EstimatorInputError("deformation and registration networks are required")
        k = int(deformation.config.num_categories)
        if k != 1 and k < len(self.categories):
            raise EstimatorInputError(
                f"the deformation net has {k} category heads for {len(self.categories)} categories")
        self.completion_categories = [c for c in self.categories if c in set(completion_categories)]
        if self.completion_categories and completion is None:
            raise EstimatorInputError(
                f"categories {self.completion_categories} use completion but no completion network was given")
        self.completion = completion.to(self.device).eval() if completion is not None else None
        self.deformation = deformation.to(self.device).eval()
        self.registration = registration.to(self.device).eval()
        self.n_points, self.max_source_points = int(n_points), int(max_source_points)
        reg_min = int(getattr(registration.config, "min_source_points", 1))
        self.min_points = max(int(min_points), reg_min)
        self.completion_output = completion_output
        self.use_scaling_factors = bool(use_scaling_factors)
        self.ransac = dict(max_iters=int(ransac_iters), threshold_ratio=float(ransac_threshold),
                           confidence=float(ransac_confidence), min_inlier_ratio=float(ransac_min_inlier_ratio),
                           sample_size=int(ransac_sample_size))
        self.seed = int(seed)
        self.keep_correspondences = bool(keep_correspondences)
        if not 0.5 <= float(size_quantile) <= 1.0:
            raise EstimatorInputError(f"size_quantile must be in [0.5, 1], got {size_quantile}")
        self.size_quantile = float(size_quantile)
        self.detected_mask_erosion = int(detected_mask_erosion)
        self.detected_mask_min_height = float(detected_mask_min_height)
        self._uses_completion = torch.tensor([c in self.completion_categories for c in self.categories])
        self.last_timings: dict[str, float] = {}
        self.spec: InferenceSpec | None = None  # set by from_run
        self.run_dir: Path | None = None  # set by from_run
        self.segmenter: Segmenter | None = None  # set by from_run when the run has a segmenter

    # ------------------------------------------------------------------ loading
    @classmethod
    def from_run(cls, run_dir: str | Path, device: str | torch.device = "auto", **kwargs: Any) -> PoseEstimator:
        """Load a trained run directory (``runs/<name>/``).

        Settings come from the run's inference spec, ``inference.json``
        (:class:`drpose.inference.InferenceSpec`: categories, completion categories, point count,
        scaling factors, size quantile); the networks from ``prior/priors.pt``,
        ``completion/model.pt`` (when a category uses completion), ``deformation/model.pt`` and
        ``registration/model.pt`` (its network config holds the source-point limits), all read
        with ``weights_only=True``. ``kwargs`` go to the constructor and override the spec (e.g.
        ``completion_output='pred'``, ``seed=1``). The spec is kept as :attr:`spec`.

        Raises:
            FileNotFoundError / drpose.models.CheckpointError / EstimatorInputError /
            drpose.inference.InferenceSpecError, naming the file.
        """
        run = Path(run_dir)
        dev = resolve_device(device)
        spec = read_inference_spec(run)
        try:
            priors, categories = load_priors(run / "prior" / "priors.pt")
        except PriorsFileError as e:  # without torch's weights_only advice (wrong for a corrupt file)
            raise EstimatorInputError(strip_torch_advice(str(e))) from None
        if list(categories) != spec.categories:
            raise EstimatorInputError(f"{run / 'prior' / 'priors.pt'}: categories {list(categories)} differ from "
                                      f"{run / INFERENCE_SPEC}'s {spec.categories} (a stale run: re-run its stages)")
        deformation, _ = build_from_checkpoint(run / "deformation" / "model.pt", MODEL_REGISTRY, dev,
                                               kind="deformation")
        registration, rckpt = build_from_checkpoint(run / "registration" / "model.pt", MODEL_REGISTRY, dev,
                                                    kind="registration")
        trained_scaling = rckpt["extra"].get("scaling_factors", spec.scaling_factors)
        if bool(trained_scaling) != spec.scaling_factors:
            raise EstimatorInputError(f"{run / 'registration' / 'model.pt'}: trained with scaling_factors="
                                      f"{bool(trained_scaling)}, {run / INFERENCE_SPEC} says {spec.scaling_factors} "
                                      "(a stale run: re-run its registration stage)")
        comp_cats = list(kwargs.get("completion_categories", spec.completion_categories))
        comp_path = run / "completion" / "model.pt"
        completion = None
        if comp_path.exists():
            completion, _ = build_from_checkpoint(comp_path, MODEL_REGISTRY, dev, kind="completion")
        elif [c for c in comp_cats if c in spec.categories]:
            raise FileNotFoundError(f"{comp_path}: missing, but {run / INFERENCE_SPEC} lists completion "
                                    f"categories {comp_cats}")
        opts: dict[str, Any] = {
            "completion_categories": spec.completion_categories,
            "use_scaling_factors": spec.scaling_factors,
            "n_points": spec.points,
            "size_quantile": spec.size_quantile,
            "detected_mask_erosion": spec.detected_mask_erosion,
            "detected_mask_min_height": spec.detected_mask_min_height,
            **kwargs,
        }
        est = cls(priors, categories, completion, deformation, registration, device=dev, **opts)
        est.spec, est.run_dir = spec, run
        seg_path = run / "segment" / "model.pt"
        if spec.segmenter is not None and seg_path.exists():
            from drpose.segmenter import Segmenter

            est.segmenter = Segmenter.from_checkpoint(seg_path, spec.categories, spec.segmenter, dev)
        return est

    @property
    def camera(self) -> Camera | None:
        """The run's camera (``inference.json`` -> ``camera``: the synthetic data's, no distortion), or
        None for an estimator not loaded by :meth:`from_run`."""
        if self.spec is None:
            return None
        c = self.spec.camera
        src = f"the run's camera, {Path(self.run_dir or '.') / INFERENCE_SPEC}"
        return Camera(c.width, c.height, c.fx, c.fy, c.cx, c.cy, source=src)

    # ------------------------------------------------------------------ inputs
    def _check_frame(
        self, depth: Any, masks: Any, category_ids: Any, scores: Any, K: Any
    ) -> tuple[Tensor, Tensor, np.ndarray, np.ndarray, Tensor, Camera | None]:
        d = torch.as_tensor(np.asarray(depth) if not isinstance(depth, Tensor) else depth).detach().cpu()
        if d.dim() != 2:
            raise EstimatorInputError(f"depth must be (H, W), got shape {tuple(d.shape)}")
        cam = K if isinstance(K, Camera) else None
        if cam is not None:
            _check_camera_size(tuple(d.shape), cam)
            K = cam.K
        if not d.is_floating_point():
            raise EstimatorInputError(f"depth must be float metres, got {d.dtype} (multiply raw depth by its unit)")
        d = d.to(torch.float64)
        ids = np.asarray(category_ids)
        if ids.ndim != 1 or (ids.size and not np.issubdtype(ids.dtype, np.integer)):
            raise EstimatorInputError(f"category_ids must be a (N,) integer array, got {ids.dtype} {ids.shape}")
        ids = ids.astype(np.int64)
        n = ids.size
        if n and (ids.min() < 1 or ids.max() > len(self.categories)):
            raise EstimatorInputError(
                f"category_ids must be 1-based in 1..{len(self.categories)} ({self.categories}), got {ids.tolist()}")
        sc = np.ones(n) if scores is None else np.asarray(scores, np.float64).reshape(-1)
        if sc.shape != (n,) or not np.isfinite(sc).all():
            raise EstimatorInputError(f"scores must be (N={n},) finite numbers, got shape {sc.shape}")
        m = torch.as_tensor(np.asarray(masks) if not isinstance(masks, Tensor) else masks).detach().cpu()
        if m.dim() == 2 and m.dtype == torch.bool and n == 1:
            m = m[None]  # one detection given as a plain (H, W) bool mask
        if m.dim() == 2:
            if m.is_floating_point() or m.dtype == torch.bool:
                raise EstimatorInputError(
                    f"a (H, W) mask must be an integer instance map (or bool for one detection), got {m.dtype}")
            if m.shape != d.shape:
                raise EstimatorInputError(f"mask shape {tuple(m.shape)} != depth shape {tuple(d.shape)}")
            m = m.long()
            lo, hi = (int(m.min()), int(m.max())) if m.numel() else (0, 0)
            if lo < 0 or hi > n:
                raise EstimatorInputError(
                    f"instance map values must be 0 (background) or 1..{n} (one per category id), got {lo}..{hi}")
            m = m[None] == torch.arange(1, n + 1)[:, None, None]
        elif m.dim() == 3:
            if m.shape[0] != n or m.shape[1:] != d.shape:
                raise EstimatorInputError(
                    f"masks must be (N={n}, H, W) = ({n}, {d.shape[0]}, {d.shape[1]}), got {tuple(m.shape)}")
            if m.dtype != torch.bool:
                if m.is_floating_point() or not bool(((m == 0) | (m == 1)).all()):
                    raise EstimatorInputError(f"(N, H, W) masks must be bool (or 0/1 integers), got {m.dtype}")
                m = m.bool()
        else:
            raise EstimatorInputError(f"masks must be (H, W) instance ids or (N, H, W) bool, got {tuple(m.shape)}")
        k = torch.as_tensor(np.asarray(K) if not isinstance(K, Tensor) else K).detach().cpu().to(torch.float64)
        if k.shape != (3, 3) or not bool(torch.isfinite(k).all()) or not (k[0, 0] > 0 and k[1, 1] > 0):
            raise EstimatorInputError(f"K must be a finite (3, 3) intrinsics matrix, got {k.tolist()}")
        return d, m, ids, sc, k, cam

    @staticmethod
    def _undistorted(obs: ObservedPoints, cam: Camera | None) -> Tensor:
        """``obs.full`` (L, 3), re-back-projected through the camera's distortion when it has one
        (same pixels, same depth, same order: only the rays change)."""
        if cam is None or cam.distortion is None or obs.full.shape[0] == 0:
            return obs.full
        pts = backproject_pixels(obs.pixels.numpy(), obs.full[:, 2].numpy(), cam)
        return torch.from_numpy(pts).to(obs.full.dtype)

    # ------------------------------------------------------------------ public API
    def estimate(
        self,
        depth: Tensor | np.ndarray,
        masks: Tensor | np.ndarray,
        category_ids: Sequence[int] | np.ndarray,
        scores: Sequence[float] | np.ndarray | None,
        K: Tensor | np.ndarray | Camera,
        *,
        seed: int | None = None,
    ) -> list[InstanceResult]:
        """Pose and size of every detection in one frame.

        Args:
            depth: (H, W) float depth in metres (0 = no depth), numpy or torch.
            masks: (H, W) integer instance map (0 background, k = detection k, 1..N),
                (N, H, W) bool (or 0/1 integers), or (H, W) bool when N = 1.
            category_ids: (N,) 1-based into :attr:`categories`.
            scores: (N,) detector scores (None: all 1).
            K: (3, 3) intrinsics, or a :class:`drpose.camera.Camera`: its size must be the depth's,
                and its lens distortion is undone on the masked pixels before back-projection.
            seed: per-call seed mixed with the estimator's (e.g. the frame index).

        Returns:
            N :class:`InstanceResult`, in detection order.
        """
        d, m, ids, sc, k, cam = self._check_frame(depth, masks, category_ids, scores, K)
        rng = np.random.default_rng(self.seed if seed is None else [self.seed, int(seed)])
        t0 = time.perf_counter()
        n = len(ids)
        full: list[Tensor] = []
        sub: list[Tensor] = []
        counts: list[int] = []
        valid: list[int] = []
        for i in range(n):
            obs = observed_points(d, m[i], k, rng, cap=self.max_source_points, n_points=self.n_points)
            f = self._undistorted(obs, cam)
            counts.append(obs.num_valid)
            full.append(f)
            sub.append(f[obs.pick])
            if f.shape[0] >= self.min_points and float((f.amax(0) - f.amin(0)).norm()) > _MIN_EXTENT:
                valid.append(i)
        timings = {"points": time.perf_counter() - t0}
        results: list[InstanceResult | None] = [None] * n
        for i in range(n):
            if i not in valid:
                results[i] = self._flagged(ids[i], sc[i], "too_few_points", counts[i])
        if valid:
            seeds = rng.integers(0, 2**62, size=len(valid))
            out = self._run_networks([sub[i] for i in valid], [full[i] for i in valid], ids[valid], timings)
            t1 = time.perf_counter()
            for j, i in enumerate(valid):
                deformed, nocs, matched = out[j]
                results[i] = self._fit(ids[i], sc[i], counts[i], nocs, matched, deformed, int(seeds[j]))
            timings["ransac"] = time.perf_counter() - t1
        timings["total"] = time.perf_counter() - t0
        self.last_timings = timings
        return results  # type: ignore[return-value]

    def detect(self, color: np.ndarray | None, depth: Tensor | np.ndarray) -> Detections:
        """Instance masks, category ids and scores of one frame from the run's segmenter
        (:class:`drpose.segmenter.Segmenter`): color (H, W, 3) uint8 RGB, depth (H, W) float metres."""
        if self.segmenter is None:
            raise EstimatorInputError("no segmenter: the run has no segment/model.pt (train its segment stage) "
                                      "or pass masks and categories")
        return self.segmenter(color, _numpy_depth(depth))

    def pose_masks(self, masks: np.ndarray, depth: Tensor | np.ndarray | None = None) -> np.ndarray:
        """The masks (N, H, W) bool of :meth:`detect` as the pose networks take them: without
        their pixels lower than ``detected_mask_min_height`` above the table plane of ``depth``
        (H, W) metres (:func:`drpose.segmenter.drop_table_pixels`), then eroded by
        ``detected_mask_erosion`` pixels (:func:`drpose.segmenter.erode_masks`; a mask that would
        keep under 16 pixels is kept whole). The networks were trained on exact masks, and a
        detected mask's edge adds table and background points (docs/status.md, "Detected masks
        and pose"). Masks from other tools and GT masks do not go through it."""
        from drpose.segmenter import drop_table_pixels, erode_masks

        if self.detected_mask_min_height > 0:
            if depth is None:
                raise EstimatorInputError("pose_masks needs the frame's depth: detected_mask_min_height is set")
            masks = drop_table_pixels(masks, _numpy_depth(depth), self.detected_mask_min_height)
        return erode_masks(masks, self.detected_mask_erosion)

    def estimate_rgbd(
        self,
        color: np.ndarray | None,
        depth: Tensor | np.ndarray,
        K: Tensor | np.ndarray | Camera,
        *,
        seed: int | None = None,
    ) -> tuple[Detections, list[InstanceResult]]:
        """A frame in, poses out: :meth:`detect`, then :meth:`estimate` on its masks, categories and
        scores (``K`` as there: a matrix or a :class:`drpose.camera.Camera`). Returns the detections
        and one :class:`InstanceResult` per detection (same order); the poses are fitted on
        :meth:`pose_masks` of the detections' masks, the detections keep the segmenter's own."""
        if isinstance(K, Camera) and np.ndim(depth) == 2:  # before the segmenter: an error even with no detection
            _check_camera_size(tuple(np.shape(depth)), K)
        dets = self.detect(color, depth)
        if not len(dets):
            return dets, []
        return dets, self.estimate(depth, self.pose_masks(dets.masks, depth), dets.class_ids, dets.scores, K,
                                   seed=seed)

    def estimate_from_nocs(
        self,
        depth: Tensor | np.ndarray,
        masks: Tensor | np.ndarray,
        nocs: Tensor | np.ndarray,
        category_ids: Sequence[int] | np.ndarray,
        scores: Sequence[float] | np.ndarray | None,
        K: Tensor | np.ndarray | Camera,
        *,
        sizes: Sequence[Sequence[float]] | np.ndarray | None = None,
        seed: int | None = None,
    ) -> list[InstanceResult]:
        """Oracle: fit each pose from per-pixel ground-truth NOCS, skipping the networks.

        Same point extraction (<= ``max_source_points`` random pixels) and the same RANSAC as
        :meth:`estimate`, with source = the pixels' NOCS and target = their back-projected
        points; it recovers the pose exactly when the NOCS are exact.

        Args:
            nocs: (H, W, 3) NOCS coordinates per pixel (values outside the masks unused).
            sizes: (N, 3) NOCS extents to report (e.g. the GT sizes); default the category
                prior's extents.
            Other arguments as :meth:`estimate`.
        """
        d, m, ids, sc, k, cam = self._check_frame(depth, masks, category_ids, scores, K)
        nc = torch.as_tensor(np.asarray(nocs) if not isinstance(nocs, Tensor) else nocs).detach().cpu()
        if nc.shape != (*d.shape, 3) or not nc.is_floating_point():
            raise EstimatorInputError(f"nocs must be a float (H, W, 3) = {(*d.shape, 3)} map, got {tuple(nc.shape)}")
        nc = nc.to(torch.float64)
        n = len(ids)
        if sizes is not None:
            sizes = np.asarray(sizes, np.float64)
            if sizes.shape != (n, 3) or not np.isfinite(sizes).all():
                raise EstimatorInputError(f"sizes must be finite (N={n}, 3), got {sizes.shape}")
        rng = np.random.default_rng(self.seed if seed is None else [self.seed, int(seed)])
        results = []
        for i in range(n):
            obs = observed_points(d, m[i], k, rng, cap=self.max_source_points, n_points=None)
            f, pix, count = self._undistorted(obs, cam), obs.pixels, obs.num_valid
            rs = int(rng.integers(0, 2**62))
            src = nc[pix[:, 0], pix[:, 1]]
            size = sizes[i] if sizes is not None else None
            if f.shape[0] < self.min_points or not bool(torch.isfinite(src).all()):
                results.append(self._flagged(ids[i], sc[i], "too_few_points", count, size))
                continue
            results.append(self._fit(ids[i], sc[i], count, src, f, None, rs, size))
        return results

    # ------------------------------------------------------------------ stages
    @torch.inference_mode()
    def _run_networks(
        self, points: list[Tensor], full: list[Tensor], ids: np.ndarray, timings: dict[str, float]
    ) -> list[tuple[Tensor, Tensor, Tensor]]:
        """(deformed prior (Np,3), predicted NOCS (Nc,3), matched points (Nc,3)) per instance."""
        dev, b = self.device, len(points)
        cat0 = torch.as_tensor(ids - 1, dtype=torch.long)
        pts = torch.stack(points).to(dev, torch.float32)  # (B, n_points, 3)
        t = time.perf_counter()
        inst_in: list[Tensor] = list(pts)
        use = self._uses_completion[cat0].nonzero().flatten().tolist()
        if use and self.completion is not None:
            p_hat, c, dd = normalize_points(pts[use])
            out = self.completion(p_hat)
            comp = denormalize_points(out.fine if self.completion_output == "fine" else out.pred, c, dd)
            for j, i in enumerate(use):
                inst_in[i] = comp[j]
        timings["completion"] = time.perf_counter() - t

        t = time.perf_counter()
        deformed: list[Tensor | None] = [None] * b
        heads = int(self.deformation.config.num_categories)
        groups: dict[int, list[int]] = {}
        for i, x in enumerate(inst_in):
            groups.setdefault(x.shape[0], []).append(i)
        for idx in groups.values():
            cats = cat0[idx].to(dev)
            prior = self.priors[cats]
            out = self.deformation(torch.stack([inst_in[i] for i in idx]), prior, cats if heads > 1 else None)
            for j, i in enumerate(idx):
                deformed[i] = out.deformed[j]
        timings["deformation"] = time.perf_counter() - t

        t = time.perf_counter()

        sources, lengths = pad_clouds([f.to(dev, torch.float32) for f in full])  # (B, Lmax, 3), (B,)
        targets = torch.stack(deformed)  # type: ignore[arg-type]
        reg = self.registration(sources, targets, source_lengths=lengths)
        res = []
        for i in range(b):
            inst = reg.instance(i)
            nocs = inst["nocs"] if self.use_scaling_factors else inst["nocs_unscaled"]
            res.append((targets[i], nocs, inst["matched_points"]))
        timings["registration"] = time.perf_counter() - t
        return res

    def _flagged(self, cid: int, score: float, status: str, count: int,
                 size: np.ndarray | None = None) -> InstanceResult:
        sRT, s, R, t = _nan_pose()
        if size is None:
            size = prior_size(self.priors[int(cid) - 1], self.size_quantile)
        return InstanceResult(int(cid), self.categories[int(cid) - 1], float(score), status, sRT, s, R, t,
                              np.asarray(size, np.float64), int(count))

    def _fit(self, cid: int, score: float, count: int, nocs: Tensor, matched: Tensor, deformed: Tensor | None,
             ransac_seed: int, size: np.ndarray | None = None) -> InstanceResult:
        src = nocs.detach().to("cpu", torch.float64)
        dst = matched.detach().to("cpu", torch.float64)
        deformed_np = deformed.detach().float().cpu().numpy() if deformed is not None else None
        if size is None:
            size = prior_size(deformed_np if deformed_np is not None else self.priors[int(cid) - 1],
                              self.size_quantile)
        keep = self.keep_correspondences and deformed is not None
        extra = dict(deformed_prior=deformed_np, nocs=src.float().numpy() if keep else None,
                     matched_points=dst.float().numpy() if keep else None)
        ok_input = src.shape[0] >= 1 and bool(torch.isfinite(src).all()) and bool(torch.isfinite(dst).all())
        res = None
        if ok_input:
            gen = torch.Generator().manual_seed(int(ransac_seed))
            res = ransac_umeyama(src, dst, generator=gen, **self.ransac)
        if res is None or not res.success:
            sRT, s, R, t = _nan_pose()
            return InstanceResult(int(cid), self.categories[int(cid) - 1], float(score), "ransac_failed", sRT, s, R,
                                  t, np.asarray(size, np.float64), int(count),
                                  inlier_ratio=float(res.inlier_ratio) if res is not None else 0.0, **extra)
        sRT = similarity_matrix(res.scale, res.R, res.t).numpy()
        return InstanceResult(int(cid), self.categories[int(cid) - 1], float(score), "ok", sRT, float(res.scale),
                              res.R.numpy(), res.t.numpy(), np.asarray(size, np.float64), int(count),
                              inlier_ratio=float(res.inlier_ratio), **extra)


