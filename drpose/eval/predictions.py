"""The evaluation interchange: ``predictions.jsonl`` (one JSON object per frame).

Fields (NOCS/SPD names), with n GTs and m predictions in the frame:

=====================  ===========  =======================================================
field                  shape        meaning
=====================  ===========  =======================================================
frame                  str | int    frame identifier, unique in the file
gt_class_ids           (n,) int     1-based into the category list
gt_RTs                 (n, 4, 4)    GT sRT (x_cam = sR x_nocs + t, metres), bottom row 0 0 0 1
gt_scales              (n, 3)       GT NOCS box extents (> 0)
gt_handle_visibility   (n,) 0/1     mug handle visible (ignored for other classes)
pred_class_ids         (m,) int     1-based into the category list
pred_RTs               (m, 4, 4)    predicted sRT; NaN/Infinity/null entries = failed fit
pred_scales            (m, 3)       predicted NOCS extents (>= 0); NaN/null = failed fit
pred_scores            (m,)         detector scores (finite)
=====================  ===========  =======================================================

Other keys (e.g. ``pred_bboxes``, ``image_path``) are allowed and ignored. A prediction
with any non-finite value in its sRT or size is kept (it counts as a detection) but can
match nothing: IoU 0 and infinite pose errors.

Every line is validated; errors name the file, the line and the field.
"""
from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterable, Iterator, Mapping

import numpy as np

from drpose.utils.errors import not_text_reason, oserror_words
from drpose.utils.io import atomic_path
from drpose.utils.safe_pickle import PICKLE_ERRORS, UnsafePickleError, load_restricted

FIELDS = ("frame", "gt_class_ids", "gt_RTs", "gt_scales", "gt_handle_visibility",
          "pred_class_ids", "pred_RTs", "pred_scales", "pred_scores")


class PredictionFormatError(ValueError):
    """A predictions file or record is malformed; the message names where and which field."""


class UntrustedPickleError(PermissionError):
    """Refusal to unpickle files without an explicit trust_pickles=True."""


# ----------------------------------------------------------------------------------------------
# Validation of one record.

def _err(where: str, fld: str | None, msg: str) -> PredictionFormatError:
    return PredictionFormatError(f"{where}: field '{fld}': {msg}" if fld else f"{where}: {msg}")


def _nan_for_none(v: Any, tail: tuple[int, ...]) -> Any:
    if v is None:
        return np.full(tail, np.nan).tolist() if tail else math.nan
    if isinstance(v, (list, tuple)):
        sub = tail[1:] if tail else ()
        return [_nan_for_none(x, sub) for x in v]
    return v


def _float_array(v: Any, tail: tuple[int, ...], n: int, fld: str, where: str, allow_nonfinite: bool
                 ) -> np.ndarray:
    if isinstance(v, (str, bytes, dict)) or v is None:
        raise _err(where, fld, f"expected a list, got {type(v).__name__}")
    if allow_nonfinite and isinstance(v, (list, tuple)) and any(x is None for x in v):
        v = _nan_for_none(list(v), (len(v),) + tail)  # a whole entry written as null
    try:
        a = np.asarray(v, dtype=np.float64)  # nested nulls become NaN here
    except (TypeError, ValueError):
        raise _err(where, fld, f"expected numbers of shape ({n}, {', '.join(map(str, tail))}); "
                   "got a ragged or non-numeric list") from None
    if a.size == 0 and n == 0:
        return np.zeros((0,) + tail)
    if a.shape != (n,) + tail:
        raise _err(where, fld, f"expected shape {(n,) + tail} (n = {n} from the class ids), got {a.shape}")
    if not allow_nonfinite and not np.isfinite(a).all():
        raise _err(where, fld, "contains NaN or infinite values")
    return a


def _int_vector(v: Any, fld: str, where: str, allow_bool: bool = False) -> np.ndarray:
    if isinstance(v, (str, bytes, dict)) or v is None:
        raise _err(where, fld, f"expected a list of integers, got {type(v).__name__}")
    try:
        a = np.asarray(v)
    except (TypeError, ValueError):
        raise _err(where, fld, "expected a flat list of integers") from None
    if a.size == 0:
        return np.zeros(0, np.int64)
    if a.ndim != 1:
        raise _err(where, fld, f"expected a flat list of integers, got shape {a.shape}")
    if a.dtype == bool and allow_bool:
        return a.astype(np.int64)
    if a.dtype == bool or not (np.issubdtype(a.dtype, np.integer) or np.issubdtype(a.dtype, np.floating)):
        raise _err(where, fld, f"expected integers, got {a.dtype}")
    if np.issubdtype(a.dtype, np.floating) and not (np.isfinite(a).all() and np.all(a == np.round(a))):
        raise _err(where, fld, "expected integers, got non-integral numbers")
    return a.astype(np.int64)


def _check_bottom_row(a: np.ndarray, fld: str, where: str, rows: np.ndarray) -> None:
    bad = rows & ~np.all(np.abs(a[:, 3, :] - [0.0, 0.0, 0.0, 1.0]) <= 1e-6, axis=1)
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        raise _err(where, fld, f"entry {i}: bottom row must be [0, 0, 0, 1], got {a[i, 3].tolist()}")


@dataclass
class FrameRecord:
    """One validated frame (arrays as documented in the module docstring)."""

    frame: str | int
    gt_class_ids: np.ndarray
    gt_RTs: np.ndarray
    gt_scales: np.ndarray
    gt_handle_visibility: np.ndarray
    pred_class_ids: np.ndarray
    pred_RTs: np.ndarray
    pred_scales: np.ndarray
    pred_scores: np.ndarray

    def to_json(self) -> dict[str, Any]:
        out: dict[str, Any] = {"frame": self.frame}
        for k in FIELDS[1:]:
            v = getattr(self, k)
            out[k] = v.astype(int).tolist() if k == "gt_handle_visibility" else v.tolist()
        return out


def validate_record(obj: Any, where: str, num_categories: int | None = None) -> FrameRecord:
    """Validate one frame object; raise :class:`PredictionFormatError` naming ``where`` and the field."""
    if not isinstance(obj, Mapping):
        raise _err(where, None, f"expected a JSON object, got {type(obj).__name__}")
    missing = [k for k in FIELDS if k not in obj]
    if missing:
        raise _err(where, missing[0], "required field is missing"
                   + (f" (also missing: {', '.join(missing[1:])})" if len(missing) > 1 else ""))
    frame = obj["frame"]
    if isinstance(frame, bool) or not isinstance(frame, (str, int, np.integer)):
        raise _err(where, "frame", f"expected a string or integer, got {type(frame).__name__}")
    frame = int(frame) if isinstance(frame, np.integer) else frame

    gcls = _int_vector(obj["gt_class_ids"], "gt_class_ids", where)
    n = len(gcls)
    grt = _float_array(obj["gt_RTs"], (4, 4), n, "gt_RTs", where, allow_nonfinite=False)
    gsc = _float_array(obj["gt_scales"], (3,), n, "gt_scales", where, allow_nonfinite=False)
    ghv = _int_vector(obj["gt_handle_visibility"], "gt_handle_visibility", where, allow_bool=True)
    if len(ghv) != n:
        raise _err(where, "gt_handle_visibility", f"expected {n} entries (one per GT), got {len(ghv)}")
    if not np.all((ghv == 0) | (ghv == 1)):
        raise _err(where, "gt_handle_visibility", "entries must be 0/1 or false/true")
    if np.any(gsc <= 0):
        raise _err(where, "gt_scales", "GT extents must be > 0")
    _check_bottom_row(grt, "gt_RTs", where, np.ones(n, bool))

    pcls = _int_vector(obj["pred_class_ids"], "pred_class_ids", where)
    m = len(pcls)
    prt = _float_array(obj["pred_RTs"], (4, 4), m, "pred_RTs", where, allow_nonfinite=True)
    psc = _float_array(obj["pred_scales"], (3,), m, "pred_scales", where, allow_nonfinite=True)
    pscore = _float_array(obj["pred_scores"], (), m, "pred_scores", where, allow_nonfinite=True)
    if not np.isfinite(pscore).all():
        raise _err(where, "pred_scores", "scores must be finite numbers")
    if np.any(psc < 0):  # NaN compares False: failed fits pass through
        raise _err(where, "pred_scales", "predicted extents must be >= 0 (use NaN for a failed fit)")
    _check_bottom_row(prt, "pred_RTs", where, np.isfinite(prt).all(axis=(1, 2)))

    if num_categories is not None:
        for fld, ids in (("gt_class_ids", gcls), ("pred_class_ids", pcls)):
            bad = (ids < 1) | (ids > num_categories)
            if bad.any():
                raise _err(where, fld, f"class id {int(ids[bad][0])} outside 1..{num_categories} "
                           "(ids are 1-based into the category list)")
    return FrameRecord(frame, gcls, grt, gsc, ghv.astype(bool), pcls, prt, psc, pscore)


# ----------------------------------------------------------------------------------------------
# A whole prediction set as flat arrays.

@dataclass
class PredictionSet:
    """All frames of an evaluation as flat arrays (frame = row into ``frames``)."""

    frames: list
    gt_frame: np.ndarray  # (Ng,) int
    gt_class_ids: np.ndarray  # (Ng,) int, 1-based
    gt_RTs: np.ndarray  # (Ng, 4, 4)
    gt_scales: np.ndarray  # (Ng, 3)
    gt_handle_visibility: np.ndarray  # (Ng,) bool
    pred_frame: np.ndarray  # (Np,)
    pred_class_ids: np.ndarray  # (Np,)
    pred_RTs: np.ndarray  # (Np, 4, 4)
    pred_scales: np.ndarray  # (Np, 3)
    pred_scores: np.ndarray  # (Np,)
    source: str = "<memory>"

    def __len__(self) -> int:
        return len(self.frames)

    @classmethod
    def from_records(cls, records: Iterable[FrameRecord | Mapping], source: str = "<records>",
                     num_categories: int | None = None) -> "PredictionSet":
        recs = [validate_record(vars(r) if isinstance(r, FrameRecord) else r, f"{source}: record {i}", num_categories)
                for i, r in enumerate(records)]
        return cls._from_validated(recs, [f"{source}: record {i}" for i in range(len(recs))], source)

    @classmethod
    def _from_validated(cls, recs: list[FrameRecord], wheres: list[str], source: str) -> "PredictionSet":
        seen: dict[Any, str] = {}
        for r, w in zip(recs, wheres):
            if r.frame in seen:
                raise PredictionFormatError(f"{w}: field 'frame': duplicate frame {r.frame!r} "
                                            f"(first at {seen[r.frame]})")
            seen[r.frame] = w

        def cat(name: str, tail: tuple[int, ...], dtype) -> np.ndarray:
            parts = [getattr(r, name) for r in recs]
            return np.concatenate(parts).astype(dtype) if parts else np.zeros((0,) + tail, dtype)

        ng = [len(r.gt_class_ids) for r in recs]
        npr = [len(r.pred_class_ids) for r in recs]
        return cls(
            frames=[r.frame for r in recs],
            gt_frame=np.repeat(np.arange(len(recs)), ng).astype(np.int64),
            gt_class_ids=cat("gt_class_ids", (), np.int64),
            gt_RTs=cat("gt_RTs", (4, 4), np.float64),
            gt_scales=cat("gt_scales", (3,), np.float64),
            gt_handle_visibility=cat("gt_handle_visibility", (), bool),
            pred_frame=np.repeat(np.arange(len(recs)), npr).astype(np.int64),
            pred_class_ids=cat("pred_class_ids", (), np.int64),
            pred_RTs=cat("pred_RTs", (4, 4), np.float64),
            pred_scales=cat("pred_scales", (3,), np.float64),
            pred_scores=cat("pred_scores", (), np.float64),
            source=source,
        )

    def records(self) -> Iterator[FrameRecord]:
        """The frames back as records (frame order)."""
        gb = np.searchsorted(self.gt_frame, np.arange(len(self.frames) + 1))
        pb = np.searchsorted(self.pred_frame, np.arange(len(self.frames) + 1))
        for f, fid in enumerate(self.frames):
            g, p = slice(gb[f], gb[f + 1]), slice(pb[f], pb[f + 1])
            yield FrameRecord(fid, self.gt_class_ids[g], self.gt_RTs[g], self.gt_scales[g],
                              self.gt_handle_visibility[g], self.pred_class_ids[p], self.pred_RTs[p],
                              self.pred_scales[p], self.pred_scores[p])

    def check_categories(self, num_categories: int) -> None:
        """Raise PredictionFormatError if a class id is outside 1..num_categories (names the frame)."""
        for fld, ids, fr in (("gt_class_ids", self.gt_class_ids, self.gt_frame),
                             ("pred_class_ids", self.pred_class_ids, self.pred_frame)):
            bad = (ids < 1) | (ids > num_categories)
            if bad.any():
                k = int(np.flatnonzero(bad)[0])
                raise PredictionFormatError(
                    f"{self.source}: frame {self.frames[fr[k]]!r}: field '{fld}': class id {int(ids[k])} "
                    f"outside 1..{num_categories} (ids are 1-based into the category list)")


# ----------------------------------------------------------------------------------------------
# Files.

def read_predictions(path: str | Path, num_categories: int | None = None) -> PredictionSet:
    """Read and validate ``predictions.jsonl``; blank lines are skipped."""
    path = Path(path)
    try:
        fh = open(path, "rb")  # decoded per line, so a binary file is reported with its line
    except OSError as e:
        raise PredictionFormatError(f"{path}: cannot read predictions: {oserror_words(e)}") from None
    recs, wheres = [], []
    with fh:
        for lineno, raw in enumerate(fh, 1):
            try:
                line = raw.decode("utf-8")
            except UnicodeDecodeError as e:
                raise PredictionFormatError(f"{path}: {not_text_reason(e, lineno)}") from None
            if "\x00" in line:
                raise PredictionFormatError(f"{path}: not a text file (line {lineno} contains NUL bytes)")
            if not line.strip():
                continue
            where = f"{path}:{lineno}"
            try:
                obj = json.loads(line)
            except json.JSONDecodeError as e:
                raise PredictionFormatError(f"{where}: invalid JSON: {e.msg} (column {e.colno})") from None
            recs.append(validate_record(obj, where, num_categories))
            wheres.append(where)
    return PredictionSet._from_validated(recs, wheres, str(path))


def write_predictions(path: str | Path, records: Iterable[FrameRecord | Mapping]) -> int:
    """Validate and write records as JSON lines (atomically). Returns the number of frames.

    Non-finite prediction values are written as NaN/Infinity tokens (Python's json reads them).
    """
    path = Path(path)
    recs = [validate_record(vars(r) if isinstance(r, FrameRecord) else r, f"record {i}")
            for i, r in enumerate(records)]
    PredictionSet._from_validated(recs, [f"record {i}" for i in range(len(recs))], str(path))  # duplicates
    with atomic_path(path) as tmp:
        with open(tmp, "w", encoding="utf-8") as f:
            for r in recs:
                f.write(json.dumps(r.to_json(), separators=(",", ":")) + "\n")
    return len(recs)


def read_result_pickles(directory: str | Path, *, trust_pickles: bool = False, pattern: str = "results_*.pkl",
                        num_categories: int | None = None) -> PredictionSet:
    """Read NOCS/SPD/DR-Pose per-image result pickles (``results_*.pkl``) into a PredictionSet.

    Unpickling can run code, so this refuses unless ``trust_pickles=True``; even then only
    numpy arrays and scalars are unpickled (:mod:`drpose.utils.safe_pickle`). Files
    are read in sorted name order (as the published evaluator does); a file may hold a
    dict or a list of dicts. A missing ``gt_handle_visibility`` becomes all ones.
    """
    directory = Path(directory)
    if not trust_pickles:
        raise UntrustedPickleError(
            f"{directory}: refusing to unpickle result files: pickle can execute arbitrary code. "
            "Pass trust_pickles=True (CLI: --trust-pickles) only for files you trust.")
    files = sorted(directory.glob(pattern))
    if not files:
        raise PredictionFormatError(f"{directory}: no files matching {pattern!r}")
    recs, wheres = [], []
    for fpath in files:
        try:  # even trusted: numpy types only, so a file never runs code (drpose.utils.safe_pickle)
            data = load_restricted(fpath)
        except UnsafePickleError as e:
            raise PredictionFormatError(f"{fpath}: refused: the pickle {e}") from None
        except PICKLE_ERRORS as e:
            raise PredictionFormatError(f"{fpath}: unusable pickle ({type(e).__name__}: {e})") from None
        items = data if isinstance(data, list) else [data]
        for k, item in enumerate(items):
            where = f"{fpath}" + (f"[{k}]" if isinstance(data, list) else "")
            if not isinstance(item, Mapping):
                raise _err(where, None, f"expected a dict, got {type(item).__name__}")
            obj = {key: (np.asarray(item[key]).tolist() if key in item and key != "frame" else item.get(key))
                   for key in FIELDS}
            obj["frame"] = str(item.get("image_path", fpath.stem + (f"#{k}" if isinstance(data, list) else "")))
            if item.get("gt_handle_visibility") is None:
                obj["gt_handle_visibility"] = [1] * len(obj["gt_class_ids"] or [])
            obj = {k2: v for k2, v in obj.items() if v is not None}
            recs.append(validate_record(obj, where, num_categories))
            wheres.append(where)
    return PredictionSet._from_validated(recs, wheres, str(directory))


# ----------------------------------------------------------------------------------------------
# Synthetic predictions (benchmarks and tests).

def _random_rotations(rng: np.random.Generator, n: int) -> np.ndarray:
    q = rng.normal(size=(n, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    w, x, y, z = q.T
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
        np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
        np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1)], 1)


def _small_rotations(rng: np.random.Generator, n: int, sigma_deg: float) -> np.ndarray:
    axis = rng.normal(size=(n, 3))
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    ang = np.deg2rad(np.abs(rng.normal(scale=sigma_deg, size=n)))
    K = np.zeros((n, 3, 3))
    K[:, 0, 1], K[:, 0, 2], K[:, 1, 2] = -axis[:, 2], axis[:, 1], -axis[:, 0]
    K = K - np.swapaxes(K, 1, 2)
    s, c = np.sin(ang)[:, None, None], np.cos(ang)[:, None, None]
    return np.eye(3) + s * K + (1 - c) * (K @ K)


def synthetic_predictions(n_frames: int, n_instances: int = 5, n_categories: int = 6, *, seed: int = 0,
                          detect_prob: float = 0.9, false_positives: float = 0.3,
                          rot_noise_deg: float = 4.0, trans_noise_cm: float = 1.5, scale_noise: float = 0.05,
                          handle_visible_prob: float = 0.7, nan_prob: float = 0.0,
                          spread: float = 0.3) -> list[FrameRecord]:
    """Seeded synthetic frames: n_instances GTs each, noisy detections, false positives.

    GTs: random class, random rotation, scale 0.1-0.4 m, random unit-diagonal extents,
    centre within +-spread m of (0, 0, 1). Each GT is detected with detect_prob (pose
    noise rot_noise_deg / trans_noise_cm, relative scale noise); a Poisson(false_positives)
    number of random boxes is added per frame; nan_prob of predictions get a NaN pose.
    """
    rng = np.random.default_rng(seed)
    out = []
    for f in range(n_frames):
        n = n_instances
        cls = rng.integers(1, n_categories + 1, size=n)
        R = _random_rotations(rng, n)
        s = rng.uniform(0.1, 0.4, size=n)
        ext = rng.uniform(0.3, 1.0, size=(n, 3))
        ext /= np.linalg.norm(ext, axis=1, keepdims=True)
        t = np.array([0.0, 0.0, 1.0]) + rng.uniform(-spread, spread, size=(n, 3))
        gRT = np.tile(np.eye(4), (n, 1, 1))
        gRT[:, :3, :3] = s[:, None, None] * R
        gRT[:, :3, 3] = t
        hv = rng.random(n) < handle_visible_prob
        det = rng.random(n) < detect_prob
        k = int(det.sum())
        pR = _small_rotations(rng, k, rot_noise_deg) @ R[det]
        ps = s[det] * (1 + scale_noise * rng.normal(size=k))
        pRT = np.tile(np.eye(4), (k, 1, 1))
        pRT[:, :3, :3] = ps[:, None, None] * pR
        pRT[:, :3, 3] = t[det] + rng.normal(scale=trans_noise_cm / 100, size=(k, 3))
        psz = ext[det] * (1 + scale_noise * rng.normal(size=(k, 3)))
        pcls = cls[det]
        nfp = int(rng.poisson(false_positives))
        if nfp:
            fR = _random_rotations(rng, nfp)
            fRT = np.tile(np.eye(4), (nfp, 1, 1))
            fRT[:, :3, :3] = rng.uniform(0.1, 0.4, size=(nfp, 1, 1)) * fR
            fRT[:, :3, 3] = np.array([0.0, 0.0, 1.0]) + rng.uniform(-spread, spread, size=(nfp, 3))
            fsz = rng.uniform(0.3, 1.0, size=(nfp, 3))
            fsz /= np.linalg.norm(fsz, axis=1, keepdims=True)
            pRT = np.concatenate([pRT, fRT])
            psz = np.concatenate([psz, fsz])
            pcls = np.concatenate([pcls, rng.integers(1, n_categories + 1, size=nfp)])
        m = len(pcls)
        scores = np.clip(rng.beta(5, 2, size=m), 1e-3, 1.0)
        if nan_prob > 0:
            bad = rng.random(m) < nan_prob
            pRT[bad] = np.nan
        perm = rng.permutation(m)
        out.append(FrameRecord(f, cls.astype(np.int64), gRT, ext, hv, pcls[perm].astype(np.int64), pRT[perm],
                               psz[perm], scores[perm]))
    return out
