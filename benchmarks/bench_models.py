"""Speed and memory of the DR-Pose networks and of end-to-end inference (random weights).

    .venv/bin/python benchmarks/bench_models.py [--presets small,paper] [--runs 5] [--threads 2]
        [--device auto|cpu|cuda] [--batch 8] [--instances 4] [--baseline REV] [--write-readme]

Per preset and network (prior, completion, deformation, registration):

* **training**: samples/s of one optimiser step (forward + loss + backward + Adam step) at
  ``--batch`` (the paper preset runs batch 1 on CPU, where its steps take seconds), median
  of ``--runs`` steps after one warm-up step. The registration step is the stage's with
  ``registration.cache_targets``: each target's neighbourhood pyramid is built once,
  outside the step, and stacked beside the sources' inside it;
* **peak memory per training step**: on CPU the growth of the process's peak resident set
  (``resource.getrusage(RUSAGE_SELF).ru_maxrss``) from just before the first step to after
  the last, measured in a fresh child process per (preset, network) so that earlier work
  does not mask it (tracemalloc does not see torch's allocator). It includes the optimiser
  state and the autograd buffers of a step; on CUDA ``torch.cuda.max_memory_allocated``
  minus the memory allocated before the step;
* **inference**: ms per instance of an eval-mode forward under ``torch.inference_mode`` for
  a batch of ``--instances`` instances (one frame's worth).

End to end: :meth:`drpose.estimator.PoseEstimator.estimate` on a synthetic 640x480 depth frame
with ``--instances`` sphere-cap objects (about 2000-5000 pixels each, completion on for
half of them), ms per instance with the per-stage split (point extraction, completion,
deformation, registration, RANSAC). Inputs are synthetic point clouds of the reference
sizes (1024 observed points, <= 6000 registration points, 1024-point priors), so the
numbers are the cost of the architecture, not of trained weights.

``--baseline REV`` also times the training steps of the same networks at git revision REV (a
temporary ``git worktree``; each baseline measurement runs just before the one of this tree,
in the same way), and adds a before/after table with the speed-up: figures from one machine
in one run.

Targets printed alongside: end-to-end <= 300 ms/instance on 2 CPU cores (small preset),
<= 25 ms/instance on an H100 (paper preset). ``--write-readme`` puts the table between the
``<!-- bench:models -->`` and ``<!-- /bench:models -->`` markers of README.md.
"""
from __future__ import annotations

import argparse
import contextlib
import json
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any, Callable, Iterator

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402
import torch  # noqa: E402

from benchmarks.readme import machine_line, replace_block  # noqa: E402
from drpose.models.neighborhood import compact_pyramid, concat_pyramids  # noqa: E402
from drpose.models.registration import target_pyramid  # noqa: E402

NETWORKS = ("prior", "completion", "deformation", "registration")
TARGETS = {"small": ("cpu", 300.0, "2 CPU cores"), "paper": ("cuda", 25.0, "an H100")}


# ----------------------------------------------------------------------------- inputs
def _sphere_cap(n: int, radius: float, centre: tuple[float, float, float], g: torch.Generator) -> torch.Tensor:
    """(n, 3) points on the camera-facing half of a sphere (metres)."""
    v = torch.randn(n, 3, generator=g)
    v = v / v.norm(dim=1, keepdim=True)
    v[:, 2] = -v[:, 2].abs()
    return v * radius + torch.tensor(centre)


def _nocs_shape(b: int, n: int, g: torch.Generator) -> torch.Tensor:
    v = torch.randn(b, n, 3, generator=g)
    return v / v.norm(dim=-1, keepdim=True) * torch.tensor([0.3, 0.4, 0.25])


def build(network: str, preset: str, device: torch.device, seed: int = 0):
    """(model, make_batch(b) -> inputs, loss_fn(model, inputs) -> loss, infer(model, inputs))."""
    from drpose import models as M

    torch.manual_seed(seed)
    g = torch.Generator().manual_seed(seed)
    if network == "prior":
        net = M.ShapePriorAE(M.ShapePriorConfig.preset(preset))

        def make(b):
            return {"x": _nocs_shape(b, 1024, g)}

        def loss(m, x):
            return M.prior_loss(m(x["x"]).points, x["x"])["loss"]

        def infer(m, x):
            return m(x["x"])
    elif network == "completion":
        net = M.CompletionNet(M.CompletionConfig.preset(preset))

        def make(b):
            full = torch.stack([_sphere_cap(2048, 0.08, (0, 0, 0.7), g) for _ in range(b)])
            full[..., 2] = 2 * 0.7 - full[..., 2]  # the back half: the "missing" part
            part = torch.stack([_sphere_cap(1024, 0.08, (0, 0, 0.7), g) for _ in range(b)])
            p_hat, c, d = M.normalize_points(part)
            return {"x": p_hat, "gt": M.apply_normalization(torch.cat([part, full], 1), c, d)}

        def loss(m, x):
            return M.completion_loss(m(x["x"]), x["gt"])["loss"]

        def infer(m, x):
            return m(x["x"])
    elif network == "deformation":
        cc = M.CompletionConfig.preset(preset)
        n_in = 1024 + cc.num_pred  # completed instance: predicted + input copy (CAMERA rule)
        net = M.DeformationNet(M.DeformationConfig.preset(preset))
        k = net.config.num_categories

        def make(b):
            pts = torch.stack([_sphere_cap(n_in, 0.08, (0, 0, 0.7), g) for _ in range(b)])
            return {"x": pts, "prior": _nocs_shape(b, 1024, g), "cat": torch.arange(b) % k,
                    "gt": _nocs_shape(b, 1024, g)}

        def loss(m, x):
            return M.deformation_loss(m(x["x"], x["prior"], x["cat"]), x["gt"])["loss"]

        def infer(m, x):
            return m(x["x"], x["prior"], x["cat"])
    elif network == "registration":
        net = M.RegistrationNet(M.RegistrationConfig.preset(preset))

        def make(b):
            src = [_sphere_cap(int(n), 0.08, (0.05 * i, 0, 0.7), g) for i, n in
                   enumerate(torch.randint(2000, 6001, (b,), generator=g))]
            nocs, _ = M.pad_clouds([(s - s.mean(0)) / 0.4 for s in src])
            src, lengths = M.pad_clouds(src)
            tgt = _nocs_shape(b, 1024, g)
            # the training stage keeps each cached target's pyramid (registration.cache_targets)
            pyramids = [compact_pyramid(target_pyramid(tgt[i:i + 1].to(device), net.config))
                        for i in range(b)]
            return {"src": src, "lengths": lengths, "tgt": tgt, "nocs": nocs, "pyramids": pyramids}

        def loss(m, x):
            out = m(x["src"].to(device), x["tgt"].to(device), source_lengths=x["lengths"].to(device),
                    target_pyramid=concat_pyramids(x["pyramids"]))
            gt = M.coarse_nocs_targets(out, x["nocs"].to(device), x["lengths"].to(device))
            losses = M.registration_loss(out, gt)
            return losses["loss"] if "loss" in losses else losses["total"]

        def infer(m, x):
            return m(x["src"].to(device), x["tgt"].to(device), source_lengths=x["lengths"].to(device))
    else:
        raise ValueError(f"unknown network {network!r}")
    return net.to(device), make, loss, infer


def _to(x: Any, device: torch.device) -> Any:
    if isinstance(x, torch.Tensor):
        return x.to(device)
    if isinstance(x, dict):
        return {k: _to(v, device) for k, v in x.items()}
    if isinstance(x, list):
        return [_to(v, device) for v in x]
    return x


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def _timed(fn: Callable[[], Any], device: torch.device) -> float:
    _sync(device)
    t = time.perf_counter()
    fn()
    _sync(device)
    return time.perf_counter() - t


# ----------------------------------------------------------------------------- measurements
def measure_training(network: str, preset: str, device: torch.device, batch: int, runs: int) -> dict[str, Any]:
    """One network's training step: samples/s (median) and peak memory growth of a step."""
    net, make, loss_fn, _ = build(network, preset, device)
    net.train()
    opt = torch.optim.Adam(net.parameters(), lr=1e-4)
    x = _to(make(batch), device)

    def step() -> None:
        opt.zero_grad(set_to_none=True)
        loss_fn(net, x).backward()
        opt.step()

    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats(device)
        base = torch.cuda.memory_allocated(device)
    else:
        base = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
    times = [_timed(step, device) for _ in range(runs + 1)]  # the first includes lazy allocations
    if device.type == "cuda":
        peak = torch.cuda.max_memory_allocated(device) - base
    else:
        peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024 - base
    med = statistics.median(times[1:]) if runs > 0 else times[0]
    return {"batch": batch, "step_s": med, "samples_per_s": batch / med, "steps_timed": max(runs, 1),
            "peak_step_mib": peak / 2**20, "params_m": sum(p.numel() for p in net.parameters()) / 1e6}


@torch.inference_mode()
def measure_inference(network: str, preset: str, device: torch.device, instances: int, runs: int) -> dict[str, Any]:
    net, make, _, infer = build(network, preset, device)
    net.eval()
    x = _to(make(instances), device)
    infer(net, x)  # warm-up
    times = [_timed(lambda: infer(net, x), device) for _ in range(max(runs, 1))]
    return {"instances": instances, "ms_per_instance": 1e3 * statistics.median(times) / instances}


def synthetic_frame(instances: int, seed: int = 0, h: int = 480, w: int = 640):
    """Depth (H, W) metres and instance map of ``instances`` sphere caps in a row."""
    rng = np.random.default_rng(seed)
    K = np.array([[577.5, 0, 319.5], [0, 577.5, 239.5], [0, 0, 1.0]])
    depth, inst = np.zeros((h, w)), np.zeros((h, w), np.uint8)
    vv, uu = np.mgrid[0:h, 0:w].astype(np.float64)
    for k in range(instances):
        z0, r = rng.uniform(0.7, 1.0), rng.uniform(0.05, 0.08)
        u0 = (k + 0.5) * w / instances
        x = (uu - u0) / K[0, 0] * z0
        y = (vv - 240) / K[1, 1] * z0
        rho2 = x * x + y * y
        sel = rho2 < r * r
        depth[sel] = (z0 - np.sqrt(np.maximum(r * r - rho2, 0)))[sel]
        inst[sel] = k + 1
    return depth.astype(np.float32), inst, K


def measure_end_to_end(preset: str, device: torch.device, instances: int, runs: int,
                       full_points: int = 6000) -> dict[str, Any]:
    from drpose import models as M
    from drpose.estimator import PoseEstimator

    torch.manual_seed(0)
    cats = ["bottle", "bowl", "camera", "can", "laptop", "mug"]
    est = PoseEstimator(
        _nocs_shape(6, 1024, torch.Generator().manual_seed(0)), cats,
        M.CompletionNet(M.CompletionConfig.preset(preset)), M.DeformationNet(M.DeformationConfig.preset(preset)),
        M.RegistrationNet(M.RegistrationConfig.preset(preset)), completion_categories=cats[:4], device=device,
        max_source_points=full_points)
    depth, inst, K = synthetic_frame(instances)
    ids = np.array([1 + (k * 5) % 6 for k in range(instances)])  # alternates completion / raw categories
    est.estimate(depth, inst, ids, None, K)  # warm-up
    totals, stages = [], []
    for r in range(max(runs, 1)):
        t = _timed(lambda: est.estimate(depth, inst, ids, None, K, seed=r), device)
        totals.append(t)
        stages.append(dict(est.last_timings))
    med = statistics.median(totals)
    split = {k: 1e3 * statistics.median(s.get(k, 0.0) for s in stages) / instances
             for k in ("points", "completion", "deformation", "registration", "ransac")}
    return {"instances": instances, "pixels": int((inst > 0).sum()), "full_points": full_points,
            "ms_per_instance": 1e3 * med / instances,
            "stages_ms_per_instance": split}


# ----------------------------------------------------------------------------- driver
def _child(spec: dict[str, Any]) -> dict[str, Any]:
    torch.set_num_threads(spec["threads"])
    device = torch.device(spec["device"])
    if spec["what"] == "train":
        return measure_training(spec["network"], spec["preset"], device, spec["batch"], spec["runs"])
    if spec["what"] == "infer":
        return measure_inference(spec["network"], spec["preset"], device, spec["instances"], spec["runs"])
    return measure_end_to_end(spec["preset"], device, spec["instances"], spec["runs"], spec.get("full_points", 6000))


REPO = Path(__file__).resolve().parents[1]


def run_child(spec: dict[str, Any], timeout: float, tree: Path = REPO) -> dict[str, Any]:
    """Each measurement in a fresh interpreter: clean peak-RSS and no warm caches between them.
    ``tree``: the checkout whose benchmark (and so whose ``drpose``) runs it."""
    cmd = [sys.executable, str(tree / "benchmarks" / "bench_models.py"), "--child", json.dumps(spec)]
    try:
        p = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout)
    except subprocess.TimeoutExpired:
        return {"error": f"timed out after {timeout:.0f} s"}
    if p.returncode != 0:
        return {"error": (p.stderr.strip().splitlines() or ["failed"])[-1]}
    return json.loads(p.stdout.strip().splitlines()[-1])


@contextlib.contextmanager
def revision_tree(rev: str) -> Iterator[Path]:
    """A temporary detached ``git worktree`` of ``rev`` (removed afterwards)."""
    with tempfile.TemporaryDirectory(prefix="bench-baseline-") as tmp:
        tree = Path(tmp) / "tree"
        subprocess.run(["git", "-C", str(REPO), "worktree", "add", "--detach", str(tree), rev], check=True,
                       capture_output=True, text=True)
        try:
            yield tree
        finally:
            subprocess.run(["git", "-C", str(REPO), "worktree", "remove", "--force", str(tree)],
                           capture_output=True, text=True)


def baseline_table(results: dict[str, Any]) -> str:
    """Training samples/s at the baseline revision and in this tree, and the speed-up."""
    rev = results["baseline"]
    lines = ["", f"Training step against `{rev}` (the same machine, measured alternately in this run):", "",
             f"| preset | network | `{rev}` samples/s | this tree samples/s | speed-up |", "|---|---|---:|---:|---:|"]
    for preset, per in results["presets"].items():
        for net, old in per.get("train_baseline", {}).items():
            a, b = old.get("samples_per_s"), per["train"].get(net, {}).get("samples_per_s")
            ratio = f"{b / a:.2f}x" if a and b else "n/a"
            lines.append(f"| {preset} | {net} | {'n/a' if a is None else f'{a:.2f}'} | "
                         f"{'n/a' if b is None else f'{b:.2f}'} | {ratio} |")
    return "\n".join(lines)


def table(results: dict[str, Any]) -> str:
    dev = results["device"]
    lines = [f"Random-weight networks on {results['machine']} ({dev}, {results['threads']} threads; "
             f"median of {results['runs']} runs; `benchmarks/bench_models.py`).", "",
             "| preset | network | train batch | train samples/s | peak memory / train step | inference ms/instance |",
             "|---|---|---:|---:|---:|---:|"]
    fmt = lambda v, f: "n/a" if v is None else format(v, f)  # noqa: E731
    for preset, per in results["presets"].items():
        for net in NETWORKS:
            tr, inf = per["train"].get(net, {}), per["infer"].get(net, {})
            lines.append(f"| {preset} | {net} | {tr.get('batch', 'n/a')} | {fmt(tr.get('samples_per_s'), '.2f')} | "
                         f"{fmt(tr.get('peak_step_mib'), '.0f')} MiB | {fmt(inf.get('ms_per_instance'), '.1f')} |")
        tgt = TARGETS.get(preset)
        target = f" (target <= {tgt[1]:.0f} ms on {tgt[2]})" if tgt else ""
        for e2e in [per["end_to_end"], *per.get("end_to_end_extra", [])]:
            st = e2e.get("stages_ms_per_instance", {})
            split = ", ".join(f"{k} {v:.1f}" for k, v in st.items())
            pts = f", <= {e2e['full_points']} registration points" if "full_points" in e2e else ""
            lines.append(f"| {preset} | **end to end**{target}{pts} | | | | "
                         f"**{fmt(e2e.get('ms_per_instance'), '.1f')}** |")
            if split:
                lines.append(f"| | stages (ms/instance) | | | | {split} |")
    if results.get("baseline"):
        lines.append(baseline_table(results))
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--presets", default="small,paper")
    ap.add_argument("--networks", default=",".join(NETWORKS))
    ap.add_argument("--runs", type=int, default=5)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--device", default="auto", choices=("auto", "cpu", "cuda"))
    ap.add_argument("--batch", type=int, default=8, help="training batch (paper preset on CPU: 1)")
    ap.add_argument("--instances", type=int, default=4, help="instances per inference batch / frame")
    ap.add_argument("--paper-cpu-runs", type=int, default=1, help="timed steps of the paper preset on CPU")
    ap.add_argument("--timeout", type=float, default=1800.0, help="seconds per measurement")
    ap.add_argument("--full-points", default="6000,2000",
                    help="registration point caps for the end-to-end rows (6000 = reference, 2000 = configs/small.yaml)")
    ap.add_argument("--baseline", metavar="REV", help="also time the training steps at this git revision")
    ap.add_argument("--write-readme", action="store_true")
    ap.add_argument("--child", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.child:
        print(json.dumps(_child(json.loads(args.child))))
        return 0
    with contextlib.ExitStack() as stack:
        baseline = stack.enter_context(revision_tree(args.baseline)) if args.baseline else None
        return _measure(args, baseline)


def _measure(args: argparse.Namespace, baseline: Path | None) -> int:

    device = "cuda" if args.device == "auto" and torch.cuda.is_available() else args.device
    device = "cpu" if device == "auto" else device
    results: dict[str, Any] = {"machine": machine_line(), "device": device, "threads": args.threads,
                               "runs": args.runs, "presets": {}, "baseline": args.baseline}
    for preset in [p for p in args.presets.split(",") if p]:
        slow = preset == "paper" and device == "cpu"
        runs = args.paper_cpu_runs if slow else args.runs
        batch = 1 if slow else args.batch
        per: dict[str, Any] = {"train": {}, "infer": {}}
        if baseline is not None:
            per["train_baseline"] = {}
        base = {"preset": preset, "device": device, "threads": args.threads}
        for net in [n for n in args.networks.split(",") if n]:
            train = {**base, "what": "train", "network": net, "batch": batch, "runs": runs}
            if baseline is not None:
                per["train_baseline"][net] = run_child(train, args.timeout, baseline)
            per["train"][net] = run_child(train, args.timeout)
            per["infer"][net] = run_child({**base, "what": "infer", "network": net, "instances": args.instances,
                                           "runs": runs}, args.timeout)
            print(f"[{preset}] {net}: train {per['train'][net]} | infer {per['infer'][net]}", file=sys.stderr)
        caps = [int(c) for c in args.full_points.split(",") if c]
        per["end_to_end"] = run_child({**base, "what": "e2e", "instances": args.instances, "runs": runs,
                                       "full_points": caps[0]}, args.timeout)
        per["end_to_end_extra"] = [
            run_child({**base, "what": "e2e", "instances": args.instances, "runs": runs, "full_points": c},
                      args.timeout) for c in caps[1:]]
        e2e = per["end_to_end"].get("ms_per_instance")
        tgt = TARGETS.get(preset)
        if tgt and e2e is not None:
            per["target"] = {"device": tgt[0], "ms_per_instance": tgt[1], "where": tgt[2],
                             "met_here": bool(e2e <= tgt[1]) if device == tgt[0] else None}
        print(f"[{preset}] end to end: {per['end_to_end']}", file=sys.stderr)
        results["presets"][preset] = per
    print(json.dumps(results, indent=1))
    text = table(results)
    print(text, file=sys.stderr)
    if args.write_readme:
        readme = Path(__file__).resolve().parents[1] / "README.md"
        replace_block(readme, "bench:models", text)
        print(f"updated {readme}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
