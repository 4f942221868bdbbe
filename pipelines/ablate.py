"""Ablations of a run on the same data (paper Tables I-IV): ``drpose-pipeline ablate --config X``.

The base run (``runs/<name>/``) runs first, as ``all`` would. Each variant is a run of its own
under ``runs/<name>-ablate/<variant>/`` whose config differs from the base in one place; the
stages it shares with the base (same input hash: data, prior, usually completion) are
symlinks to the base run's folders, so only what the change touches is trained again.

The variants (``ablate.variants``) are :data:`pipelines.config.ABLATIONS`, with their labels
and paper tables (docs/pipeline.md, "Ablations"); :func:`variant_config` makes each one's change.
The ``joint`` baseline trains with its own stage bodies, :mod:`pipelines.stages.joint`.

A variant whose stage hashes all equal the base's (e.g. ``completion_all`` on a run that
already completes every category) is reported as identical and not run. Results go to
``runs/<name>-ablate/ablation.{md,json}``: the Chamfer table of the deformed priors per
category and the 5°2cm / 5°5cm / 10°2cm / 10°5cm (and 3D50) pose accuracies of each variant.

``ablate.masks`` scores every row's pose with GT or the run's own masks (default: the run's
``evaluate.masks``); with ``gt`` no row needs a segmenter (:func:`study_masks`).

``ablate.seeds`` repeats the study with other training seeds (the run's own seed is always the
first): seed s trains every row again with ``seed: s`` under ``runs/<name>-ablate/seed<s>/``,
on the same data. The tables then show each row's mean over the seeds and its spread (largest
minus smallest), and a line per paper claim says whether the difference of two rows' means
exceeds the larger of their spreads (:func:`paper_claims`).
"""
from __future__ import annotations

import json
import os
import shutil
from dataclasses import dataclass
from functools import partial
from pathlib import Path
from typing import Any, Callable, Optional, Sequence

import numpy as np

from drpose.utils.io import write_json_atomic, write_text_atomic
from pipelines.config import ABLATION_VARIANTS, ABLATIONS, PipelineConfig
from pipelines.runner import STAGES, prev_dir, read_marker, run_stages, stage_hashes, stage_status, upstream_of
from pipelines.stages import category_names
from pipelines.stages import deformation as deformation_stage
from pipelines.stages.joint import joint_deformation_stage, joint_registration_stage
from pipelines.training import barrier, dist_info

__all__ = ["BASE_LABEL", "POSE_KEYS", "CLAIMS", "study_masks", "masked_config", "variant_config", "scaled_config",
           "seeded_config", "study_seeds", "ablation_dir", "StudyRow", "study_rows", "study_stages",
           "link_shared_stages", "collect_results", "aggregate_runs", "paper_claims", "render_ablation", "run_ablation"]

BASE_LABEL = "two-stage (configured)"
POSE_KEYS = ("5deg2cm", "5deg5cm", "10deg2cm", "10deg5cm", "3D50")
_VARIANTS = {v.name: v for v in ABLATIONS}


def ablation_dir(cfg: PipelineConfig, runs_root: str | Path = "runs") -> Path:
    return Path(runs_root) / f"{cfg.name}-ablate"


def study_seeds(cfg: PipelineConfig) -> list[int]:
    """The study's training seeds: the run's own first, then the other ``ablate.seeds``."""
    return [cfg.seed] + [s for s in cfg.ablate.seeds if s != cfg.seed]


def seeded_config(cfg: PipelineConfig, seed: int) -> PipelineConfig:
    """``cfg`` trained with another seed (named ``<name>-seed<s>``); ``cfg`` itself for its own
    seed. The data section has its own seed, so the data stage stays shared."""
    if seed == cfg.seed:
        return cfg
    c = cfg.model_copy(deep=True)
    c.name, c.seed = f"{cfg.name}-seed{seed}", seed
    return c


def study_stages(cfg: PipelineConfig) -> list[str]:
    """What a row of the study runs: the evaluate stage and every stage it needs under ``cfg``
    (the segmenter only with ``evaluate.masks: predicted``)."""
    return [*upstream_of("evaluate", cfg), "evaluate"]


def study_masks(cfg: PipelineConfig) -> str:
    """The masks the study scores every row with: ``ablate.masks``, else ``evaluate.masks``."""
    return cfg.ablate.masks or str(cfg.evaluate.masks)


def masked_config(cfg: PipelineConfig, masks: str) -> PipelineConfig:
    """``cfg`` evaluated with ``masks`` ('gt' or 'predicted'); ``cfg`` itself when it already is."""
    if str(cfg.evaluate.masks) == masks:
        return cfg
    c = cfg.model_copy(deep=True)
    c.evaluate.masks = masks
    return c


def variant_config(cfg: PipelineConfig, variant: str) -> PipelineConfig:
    """The base config with the one change of ``variant`` (named ``<name>-<variant>``)."""
    if variant not in ABLATION_VARIANTS:
        raise ValueError(f"unknown ablation variant '{variant}' (choose from {', '.join(ABLATION_VARIANTS)})")
    c = cfg.model_copy(deep=True)
    c.name = f"{cfg.name}-{variant}"
    names = category_names(cfg)
    if variant == "no_completion":
        c.deformation.completion_categories = []
    elif variant == "completion_all":
        c.completion.enabled_categories = list(names)
        c.deformation.completion_categories = list(names)
    elif variant == "no_scaling":
        c.registration.scaling_factors = False
    elif variant == "joint":
        # the joint row's deformation stage trains on ablate.joint_train: put the recipe where the
        # stage hash sees it, so editing joint_train re-runs the row
        c.deformation.train = cfg.ablate.joint_train_config(cfg.deformation.train)
    return c


SCALED_STAGES = ("completion", "deformation", "registration")


def _scaled_train(train: Any, scale: float) -> Any:
    """``train`` with steps (and the checkpoint/validation/log intervals) times ``scale``, >= 1."""
    def mul(n: int) -> int:
        return max(1, int(round(n * scale)))

    upd = {"steps": mul(train.steps), "checkpoint_every": mul(train.checkpoint_every),
           "log_every": mul(train.log_every)}
    if train.val_every:
        upd["val_every"] = mul(train.val_every)
    return train.model_copy(update=upd)


def scaled_config(cfg: PipelineConfig) -> PipelineConfig:
    """The base config with the ablation's ``train_scale`` applied (named ``<name>-base``); the
    config itself when the scale is 1. Data and prior are untouched, so they stay shared."""
    scale = cfg.ablate.train_scale
    if scale == 1.0:
        return cfg
    c = cfg.model_copy(deep=True)
    c.name = f"{cfg.name}-base"
    for s in SCALED_STAGES:
        sec = getattr(c, s)
        sec.train = _scaled_train(sec.train, scale)
    joint = cfg.ablate.joint_train_config(cfg.deformation.train)
    c.ablate.joint_train = _scaled_train(joint, scale).model_dump()
    return c


@dataclass(frozen=True)
class StudyRow:
    """One row of an ablation study: its config and the run folder its stages live in."""
    name: str  # "base" or a variant
    cfg: PipelineConfig
    run_dir: Path
    identical: bool = False  # a variant whose stage hashes equal the base row's: not run, reported from it


def study_rows(cfg: PipelineConfig, runs_root: str | Path = "runs",
               variants: Optional[Sequence[str]] = None, seed: Optional[int] = None) -> list[StudyRow]:
    """The rows of ``cfg``'s ablation for one training seed, base row first, as
    :func:`run_ablation` runs them.

    For the run's own seed (``seed`` None or ``cfg.seed``) the base row is ``runs_root/<name>``
    itself, or ``<name>-ablate/base`` on the shortened schedules when ``ablate.train_scale`` < 1,
    and the variants live in ``<name>-ablate/<variant>``. For another seed every row lives in
    ``<name>-ablate/seed<s>/`` (``base``, ``<variant>``) with that seed. Variants are derived from
    their base row's config. Every row but the run itself is evaluated with :func:`study_masks`
    (the run keeps its own evaluate stage; :func:`collect_results` reads the masks asked for).
    """
    variants = list(cfg.ablate.variants if variants is None else variants)
    root = Path(runs_root)
    out_dir = ablation_dir(cfg, root)
    own = seed is None or seed == cfg.seed
    masks = study_masks(cfg)
    ref = scaled_config(cfg) if cfg.ablate.train_scale < 1 else cfg
    if not own:
        out_dir = out_dir / f"seed{seed}"
        base = StudyRow("base", masked_config(seeded_config(ref, seed), masks), out_dir / "base")
    elif cfg.ablate.train_scale < 1:
        base = StudyRow("base", masked_config(ref, masks), out_dir / "base")
    else:
        scored = str(cfg.evaluate.masks)
        if masks != scored and not (masks == "gt" and scored == "predicted"):
            raise ValueError(f"ablate.masks: {masks}: with ablate.train_scale 1 the base row is the run itself, "
                             f"scored with evaluate.masks: {scored}; set ablate.masks to that, or train_scale below 1")
        base = StudyRow("base", cfg, root / cfg.name)
    hb = stage_hashes(base.cfg)
    rows = [base]
    for v in variants:
        vcfg = variant_config(base.cfg, v)  # raises on an unknown variant
        same = v != "joint" and stage_hashes(vcfg) == hb
        rows.append(StudyRow(v, masked_config(vcfg, masks), base.run_dir if same else out_dir / v, identical=same))
    return rows


def link_shared_stages(base_dir: Path, var_dir: Path, base_cfg: PipelineConfig, var_cfg: PipelineConfig,
                       own: Sequence[str] = ()) -> list[str]:
    """Symlink ``var_dir/<stage>`` -> ``base_dir/<stage>`` for every done base stage whose input
    hash the variant shares (except ``own``). A real folder in the way moves to ``<stage>.prev``.
    Returns the linked stages."""
    hb, hv = stage_hashes(base_cfg), stage_hashes(var_cfg)
    status = stage_status(base_dir, base_cfg)
    var_dir.mkdir(parents=True, exist_ok=True)
    linked = []
    for s in STAGES:
        if s in own or hb[s] != hv[s] or status[s] != "done":
            continue
        target = (base_dir / s).resolve()
        link = var_dir / s
        if link.is_symlink():
            if Path(os.readlink(link)) == target:
                linked.append(s)
                continue
            link.unlink()
        elif link.exists():
            prev = prev_dir(link)
            if prev.is_symlink() or prev.is_file():
                prev.unlink()
            elif prev.exists():
                shutil.rmtree(prev)
            link.rename(prev)
        link.symlink_to(target, target_is_directory=True)
        linked.append(s)
    return linked


# ---------------------------------------------------------------------------- results
def _read_json(path: Path) -> Optional[dict]:
    try:
        return json.loads(Path(path).read_text())
    except (OSError, json.JSONDecodeError):
        return None


def collect_results(run_dir: Path, masks: Optional[str] = None) -> dict[str, Any]:
    """Chamfer table, pose accuracies (both IoU conventions) and stage seconds of a finished run.

    The Chamfer table is the evaluate stage's (the estimator's deformed priors on the evaluated
    split) when present, else the deformation stage's validation table. ``masks`` 'gt' takes
    the pose of a run evaluated with its own masks from the GT-mask pass beside them
    (``evaluate/gt_masks/``; its Chamfer table is already the headline one); ``masks`` records
    which masks the pose was scored with.
    """
    run_dir = Path(run_dir)
    ev = _read_json(run_dir / "evaluate" / "metrics.json") or {}
    chamfer, source = ev.get("chamfer"), "evaluate"
    if chamfer is None:
        chamfer, source = deformation_stage.read_chamfer(run_dir / "deformation"), "deformation (val)"
    scored = (ev.get("estimator") or {}).get("masks")
    mean = ev.get("mean") or {}
    if masks == "gt" and scored == "predicted":
        mean, scored = (_read_json(run_dir / "evaluate" / "gt_masks" / "metrics.json") or {}).get("mean") or {}, "gt"
    pose = {conv: {k: vals.get(k) for k in POSE_KEYS} for conv, vals in mean.items()}
    seconds = {}
    for s in STAGES:
        m = read_marker(run_dir / s / "DONE.json")
        if m is not None:
            seconds[s] = m.get("seconds")
    return {"run_dir": str(run_dir), "chamfer": chamfer, "chamfer_source": source if chamfer else None,
            "pose": pose, "masks": scored, "oracle": (ev.get("oracle") or {}).get("mean"), "seconds": seconds}


def _spread(values: list[Any]) -> Optional[float]:
    """max - min of the values, None when any is missing."""
    return None if any(v is None for v in values) else float(max(values) - min(values))


def _mean(values: list[Any]) -> Optional[float]:
    return None if not values or any(v is None for v in values) else float(np.mean(values))


def aggregate_runs(runs: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """One row's :func:`collect_results` over its seeds -> the row's ``chamfer`` and ``pose``
    (means; per IoU convention and key), ``chamfer_spread`` / ``pose_spread`` (max - min, with
    two or more seeds) and ``oracle``/``seconds`` of the first seed. ``runs``: in seed order."""
    first = {k: v for k, v in runs[0].items() if k != "seed"}  # the row's seeds are in its ``runs``
    if len(runs) == 1:
        return first
    chamfer = None
    if all(r.get("chamfer") for r in runs):
        cats = list((runs[0]["chamfer"].get("per_class") or {}))
        chamfer = {**runs[0]["chamfer"], "mean": _mean([r["chamfer"].get("mean") for r in runs]),
                   "per_class": {c: _mean([(r["chamfer"].get("per_class") or {}).get(c) for r in runs]) for c in cats}}
    convs = [c for c in (runs[0].get("pose") or {}) if all(c in (r.get("pose") or {}) for r in runs)]
    pose = {c: {k: _mean([r["pose"][c].get(k) for r in runs]) for k in POSE_KEYS} for c in convs}
    spread = {c: {k: _spread([r["pose"][c].get(k) for r in runs]) for k in POSE_KEYS} for c in convs}
    cd_spread = _spread([r["chamfer"].get("mean") for r in runs]) if chamfer else None
    return {**first, "chamfer": chamfer, "pose": pose, "pose_spread": spread, "chamfer_spread": cd_spread}


# (variant, claim, paper) per paper claim the study can test: the base row is the paper's method
CLAIMS = (
    ("no_completion", "completion helps", "Tables II–III"),
    ("completion_all", "completing four categories beats completing all", "§4.4"),
    ("no_scaling", "scaling factors help", "Table IV"),
    ("joint", "two stages beat one joint stage", "Table I"),
)


def paper_claims(rows: dict[str, Any], conv: str = "legacy", key: str = "10deg5cm") -> list[dict[str, Any]]:
    """One entry per paper claim whose variant row the study has: the base row's and the
    variant's mean ``key`` (legacy IoU 10°5cm by default), their difference (base - variant, so
    > 0 agrees with the paper), the spread (the larger of the two rows' max - min over the
    seeds; None with one seed) and whether the difference exceeds it."""
    out = []
    base = rows.get("base") or {}
    for variant, claim, paper in CLAIMS:
        r = rows.get(variant)
        if r is None:
            continue
        a = ((base.get("pose") or {}).get(conv) or {}).get(key)
        b = ((r.get("pose") or {}).get(conv) or {}).get(key)
        sa = ((base.get("pose_spread") or {}).get(conv) or {}).get(key)
        sb = ((r.get("pose_spread") or {}).get(conv) or {}).get(key)
        diff = None if a is None or b is None else a - b
        spread = None if sa is None or sb is None else max(sa, sb)
        label = key.replace("deg", "°")
        out.append({"variant": variant, "claim": claim, "paper": paper, "metric": f"{label}, {conv} IoU", "base": a,
                    "variant_value": b, "difference": diff, "spread": spread,
                    "identical": bool(r.get("identical_to_base")),
                    "exceeds_spread": None if diff is None or spread is None else abs(diff) > spread})
    return out


def _claim_line(c: dict[str, Any], seeds: int) -> str:
    head = f"* **{c['claim']}** ({c['paper']}; {c['metric']}): "
    if c["identical"]:
        return head + "the variant is the configured run itself (nothing to compare)."
    if c["difference"] is None:
        return head + "n/a (a row has no result)."
    d = c["difference"]
    agree = "as the paper" if d > 0 else "against the paper" if d < 0 else "no difference"
    text = head + f"base {c['base']:.2f} against {c['variant_value']:.2f}, difference {d:+.2f} ({agree}); "
    if c["spread"] is None:
        return text + f"{seeds} seed: no spread measured, so nothing can be said about it."
    verdict = "exceeds" if c["exceeds_spread"] else "does not exceed"
    return text + f"it {verdict} the spread over {seeds} seeds ({c['spread']:.2f})."


def _fmt(v: Any) -> str:
    return "n/a" if v is None or (isinstance(v, float) and not np.isfinite(v)) else f"{v:.2f}" if isinstance(
        v, float) else str(v)


def render_ablation(results: dict[str, Any]) -> str:
    """ablation.md: the CD table and one pose table per IoU convention, a row per variant."""
    rows = results["variants"]
    names = results["categories"]
    lines = [f"# Ablations of `{results['base']}`", "",
             f"Same data for every variant (`{results['split']}` split). Variants differ from the base run in one "
             "place; stages they share with it are links to the base run's folders.", ""]
    if results.get("train_scale", 1.0) < 1:
        lines += [f"Every row trained completion, deformation and registration for {results['train_scale']:g} "
                  "of the configured steps (`ablate.train_scale`), the base row included; compare rows with "
                  "each other, not with the full run.", ""]
    if results.get("masks"):
        which = {"gt": "ground-truth masks", "predicted": "the run's own segmenter's masks"}.get(
            results["masks"], f"the detections of `{results['masks']}`")
        lines += [f"Pose scored with {which} in every row (`ablate.masks`, else `evaluate.masks`).", ""]
    seeds = results.get("seeds") or []
    many = len(seeds) > 1
    if many:
        lines += [f"Every row trained with each of the seeds {', '.join(map(str, seeds))} (`ablate.seeds`, same data): "
                  "a cell is the mean over the seeds and, in brackets, its spread (largest minus smallest).", ""]
    lines += ["| variant | change |", "|---|---|"]
    for v, r in rows.items():
        note = r.get("changes") or ("—" if v == "base" else "")
        if r.get("identical_to_base"):
            note += " (identical to the base run: not run)"
        lines.append(f"| {r['label']} | {note} |")
    lines += ["", "## Reconstruction: Chamfer distance of the deformed prior (×10⁻³)", "",
              "| variant | " + " | ".join(names) + " | mean |", "|---|" + "---:|" * (len(names) + 1)]
    for v, r in rows.items():
        t = r.get("chamfer") or {}
        per = t.get("per_class") or {}
        mean = _fmt(t.get("mean")) + (f" ({_fmt(r.get('chamfer_spread'))})" if many else "")
        lines.append(f"| {r['label']} | " + " | ".join(_fmt(per.get(n)) for n in names) + f" | {mean} |")
    convs = sorted({c for r in rows.values() for c in (r.get("pose") or {})}, key=lambda c: (c != "legacy", c))
    heads = {"5deg2cm": "5°2cm", "5deg5cm": "5°5cm", "10deg2cm": "10°2cm", "10deg5cm": "10°5cm", "3D50": "3D50"}
    for conv in convs:
        lines += ["", f"## Pose accuracy (%), {conv} IoU convention", "",
                  "| variant | " + " | ".join(heads[k] for k in POSE_KEYS) + " |", "|---|" + "---:|" * len(POSE_KEYS)]
        for v, r in rows.items():
            p = (r.get("pose") or {}).get(conv) or {}
            sp = (r.get("pose_spread") or {}).get(conv) or {}
            cells = [_fmt(p.get(k)) + (f" ({_fmt(sp.get(k))})" if many else "") for k in POSE_KEYS]
            lines.append(f"| {r['label']} | " + " | ".join(cells) + " |")
    claims = results.get("claims") or []
    if claims:
        lines += ["", "## The paper's claims", ""] + [_claim_line(c, max(len(seeds), 1)) for c in claims]
    lines += ["", "Chamfer: SPD's squared-L2 CD between each deformed prior and its instance's complete model "
              "points (NOCS units), mean per category. Pose: NOCS-protocol AP at the thresholds; the IoU "
              "conventions differ only in the 3D IoU (and the IoU > 0.1 match gate), see docs/evaluation.md.", ""]
    return "\n".join(lines)


def run_ablation(cfg: PipelineConfig, runs_root: str | Path = "runs", variants: Optional[Sequence[str]] = None, *,
                 workers: int = 1, progress: bool = True,
                 echo: Optional[Callable[[str], None]] = None) -> dict[str, Any]:
    """Run the base run and every variant, then write ``ablation.md`` and ``ablation.json``.

    Args:
        cfg: the base config (its ``ablate`` section lists the default variants).
        runs_root: folder holding ``<name>/`` and ``<name>-ablate/``.
        variants: overrides ``cfg.ablate.variants``.
        workers, progress: as for :func:`pipelines.registry.build_registry`.
        echo: receives one line per stage event (rank 0).

    Returns:
        the ablation.json object.
    """
    from pipelines.registry import build_registry

    def make(overrides=None):
        return build_registry(workers=workers, progress=progress, overrides=overrides)

    root = Path(runs_root)
    out_dir = ablation_dir(cfg, root)
    main = dist_info().is_main
    say = echo or (lambda m: None)
    scale = cfg.ablate.train_scale
    run_dir = root / cfg.name
    masks = study_masks(cfg)
    # on the short schedules the run gives the rows only what they share with it
    shared = [s for s in ("data", "prior", "segment") if s in study_stages(masked_config(cfg, masks))]
    say(f"== base run {run_dir}" + (f" ({', '.join(shared)}; training steps x {scale:g} below)" if scale < 1 else ""))
    run_stages(cfg, run_dir, STAGES if scale == 1.0 else shared, registry=make(), echo=echo)
    joint_bodies = {"deformation": partial(joint_deformation_stage, progress=progress),
                    "registration": joint_registration_stage}
    seeds = study_seeds(cfg)
    runs: dict[str, list[dict[str, Any]]] = {}
    identical: set[str] = set()
    ref: Optional[PipelineConfig] = None  # the run's own seed's base row config (the study's name)
    for seed in seeds:
        study = study_rows(cfg, root, variants, seed)
        base = study[0]
        ref = ref or base.cfg
        if base.run_dir != run_dir:  # the shortened base, or another seed's: what it shares comes from the run
            if main:
                linked = link_shared_stages(run_dir, base.run_dir, cfg, base.cfg)
                say(f"== base (seed {seed}" + (f", steps x {scale:g}" if scale < 1 else "") + f") in {base.run_dir} "
                    f"(shared with the run: {', '.join(linked) or 'nothing'})")
            barrier()
            run_stages(base.cfg, base.run_dir, study_stages(base.cfg), registry=make(), echo=echo)
        runs.setdefault("base", []).append({"seed": seed, **collect_results(base.run_dir, masks)})
        for r in study[1:]:
            if r.identical:
                identical.add(r.name)
                runs.setdefault(r.name, []).append({"seed": seed, **collect_results(base.run_dir, masks)})
                say(f"== {r.name} (seed {seed}): identical to the base run, not run")
                continue
            joint = r.name == "joint"
            if main:
                own = ("deformation", "registration", "evaluate") if joint else ()
                linked = link_shared_stages(base.run_dir, r.run_dir, base.cfg, r.cfg, own=own)
                say(f"== variant {r.name} (seed {seed}) in {r.run_dir} "
                    f"(shared with the base: {', '.join(linked) or 'nothing'})")
            barrier()
            run_stages(r.cfg, r.run_dir, study_stages(r.cfg), registry=make(joint_bodies if joint else None),
                       echo=echo)
            runs.setdefault(r.name, []).append({"seed": seed, **collect_results(r.run_dir, masks)})
    names = category_names(ref)
    rows: dict[str, Any] = {"base": {"label": BASE_LABEL + (f", steps x {scale:g}" if scale < 1 else ""),
                                     "changes": "", **aggregate_runs(runs["base"]), "runs": runs["base"]}}
    for name in [n for n in runs if n != "base"]:
        v = _VARIANTS[name]
        rows[name] = {"label": v.label, "changes": v.change.format(categories=names),
                      **({"identical_to_base": True} if name in identical else {}),
                      **aggregate_runs(runs[name]), "runs": runs[name]}
    result = {"base": ref.name, "split": ref.evaluate.split, "categories": names, "train_scale": scale,
              "seeds": seeds, "masks": masks, "variants": rows}
    result["claims"] = paper_claims(rows)
    if main:
        write_json_atomic(out_dir / "ablation.json", result)
        write_text_atomic(out_dir / "ablation.md", render_ablation(result))
    return result
