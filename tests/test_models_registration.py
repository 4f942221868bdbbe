"""RegistrationNet: config presets, shapes, gradients, GT through subsampling, losses, overfit."""

from __future__ import annotations

import math

import pytest
import torch

from drpose.geometry import grid_subsample, random_rotation
from drpose.models.registration import (
    RegistrationConfig,
    RegistrationLossConfig,
    RegistrationNet,
    assignment_entropy,
    coarse_nocs_targets,
    correspondence_loss,
    matching_loss,
    pad_clouds,
    prepare_registration_batch,
    registration_loss,
    target_pyramid,
)
from drpose.models.transformer import sinusoidal_encoding
from drpose.utils.config import ConfigError


def _shape(n: int, seed: int) -> torch.Tensor:
    """Ellipsoid surface in NOCS units (diagonal about 1)."""
    g = torch.Generator().manual_seed(seed)
    v = torch.randn(n, 3, generator=g)
    return v / v.norm(dim=1, keepdim=True) * torch.tensor([0.3, 0.4, 0.2])


def _observe(nocs: torch.Tensor, seed: int, s: float = 0.2):
    """Partial view of a NOCS shape placed in the camera: returns (points, nocs, R, t)."""
    g = torch.Generator().manual_seed(seed)
    part = nocs[nocs[:, 0] > -0.1]
    R = random_rotation(1, g)[0]
    t = torch.tensor([0.1, -0.05, 0.7]) + 0.05 * torch.randn(3, generator=g)
    return part @ R.T * s + t, part, R, t


def _run(net, sources, targets):
    """The network on lists of (Ni, 3) clouds, padded with pad_clouds (its inputs are padded + lengths)."""
    (src, sl), (tgt, tl) = pad_clouds(sources), pad_clouds(targets)
    return net(src, tgt, source_lengths=sl, target_lengths=tl)


def _gt(out, nocs):
    """coarse_nocs_targets of a list of per-source GT NOCS (Ni, 3)."""
    return coarse_nocs_targets(out, *pad_clouds(nocs))


@pytest.fixture(scope="module")
def small_net() -> RegistrationNet:
    torch.manual_seed(0)
    return RegistrationNet(RegistrationConfig.preset("small"))


# ---------------------------------------------------------------- config


def test_presets_and_strict_config():
    paper = RegistrationConfig.preset("paper")
    assert (paper.num_kernel_points, paper.base_radius, paper.max_neighbors) == (15, 0.0125, 30)
    assert paper.grids == [0.01, 0.02, 0.04] and paper.num_layers == 4 and paper.coarse_layer == 2
    assert (paper.d_model, paper.num_heads, paper.leaky_slope, paper.pe_voxel) == (528, 4, 0.1, 0.01)
    small = RegistrationConfig.preset("small", d_model=32)
    assert small.d_model == 32 and small.num_layers == 3
    with pytest.raises(ConfigError, match="unknown key"):
        RegistrationConfig.preset("small", d_modle=32)
    with pytest.raises(ConfigError, match="coarse_layer"):
        RegistrationConfig.preset("small", coarse_layer=3)
    with pytest.raises(ConfigError, match="base_radius"):
        RegistrationConfig.preset("small", base_radius=0.02)
    with pytest.raises(ConfigError, match="unknown preset"):
        RegistrationConfig.preset("huge")
    assert RegistrationConfig() == paper


def test_sinusoidal_encoding_layout():
    xyz = torch.tensor([[0.3, -0.2, 0.1]])
    code = sinusoidal_encoding(xyz, 528)
    assert code.shape == (1, 528)
    v = (xyz[0] - torch.tensor([-1.7, -1.8, 0.25])) / 0.01
    w = torch.exp(-(2.0 * torch.arange(88)) * math.log(10000.0) / 176)
    assert torch.allclose(code[0, :88], torch.sin(v[0] * w), atol=1e-4)
    assert torch.allclose(code[0, 88:176], torch.cos(v[0] * w), atol=1e-4)
    assert torch.allclose(code[0, 352:440], torch.sin(v[2] * w), atol=1e-4)
    odd = sinusoidal_encoding(xyz, 64)  # 2 * (64 // 6) = 20 per axis, 4 zero channels
    assert odd.shape == (1, 64) and torch.equal(odd[0, 60:], torch.zeros(4))


# ---------------------------------------------------------------- forward


def _check_output(out, sources, targets):
    b = len(sources)
    assert out.num_instances == b
    for i in range(b):
        inst = out.instance(i)
        n, m = inst["nocs"].shape[0], inst["target_points"].shape[0]
        assert n >= 1 and inst["assignment"].shape == (n, m) and inst["gamma"].shape == (n,)
        assert torch.allclose(inst["assignment"].sum(1), torch.ones(n), atol=1e-5)
        assert torch.allclose(inst["nocs"], inst["gamma"][:, None] * (inst["assignment"] @ inst["target_points"]), atol=1e-5)
        assert ((inst["gamma"] >= 0.6 - 1e-6) & (inst["gamma"] <= 1.4 + 1e-6)).all()
        # Matched points are raw input points; coarse points stay inside the raw bbox (metres).
        assert torch.equal(inst["matched_points"], sources[i][inst["matched_index"]])
        lo, hi = sources[i].min(0).values, sources[i].max(0).values
        assert ((inst["source_points"] >= lo - 1e-5) & (inst["source_points"] <= hi + 1e-5)).all()
        assert (inst["matched_points"] - inst["source_points"]).norm(dim=1).max() < 0.1 * (hi - lo).norm()
        lo, hi = targets[i].min(0).values, targets[i].max(0).values
        assert ((inst["target_points"] >= lo - 1e-5) & (inst["target_points"] <= hi + 1e-5)).all()
    assert not out.source_mask[0, out.source_mask[0].sum() :].any()
    for name in ("nocs", "assignment", "gamma", "log_assignment"):
        assert not torch.isnan(getattr(out, name)).any(), name


def test_forward_shapes_single_odd_instance(small_net):
    src, _, _, _ = _observe(_shape(120, 0), 1)
    src = src[:33]
    tgt = _shape(101, 2)
    with torch.no_grad():
        out = _run(small_net, [src], [tgt])
    _check_output(out, [src], [tgt])
    # The same single instance as a dense (1, N, 3) batch (lengths None: all points real).
    with torch.no_grad():
        out2 = small_net(src[None], tgt[None])
    assert torch.equal(out2.nocs, out.nocs)


def test_forward_mixed_sizes_and_batch_independence(small_net):
    sources = [_observe(_shape(n, s), s + 10)[0] for n, s in ((90, 0), (400, 1), (250, 2))]
    targets = [_shape(m, s + 20) for m, s in ((300, 0), (64, 1), (211, 2))]
    with torch.no_grad():
        out = _run(small_net, sources, targets)
        alone = _run(small_net, sources[1:2], targets[1:2])
    _check_output(out, sources, targets)
    # Per-cloud instance norm: an instance's result does not depend on its batch-mates.
    a, b = out.instance(1), alone.instance(0)
    for k in ("nocs", "assignment", "gamma", "source_points"):
        assert torch.allclose(a[k], b[k], atol=1e-4), k
    # A prepared batch gives the same result.
    (src, sl), (tgt, tl) = pad_clouds(sources), pad_clouds(targets)
    batch = prepare_registration_batch(src, tgt, small_net.config, source_lengths=sl, target_lengths=tl)
    with torch.no_grad():
        out3 = small_net(batch.to("cpu"))
    assert torch.equal(out3.nocs, out.nocs)


def test_prebuilt_target_pyramids_give_the_same_output(small_net):
    from drpose.models.neighborhood import compact_pyramid, concat_pyramids

    sources = [_observe(_shape(n, s), s + 30)[0] for n, s in ((500, 0), (120, 1), (300, 2))]
    targets = [_shape(m, s + 40) for m, s in ((256, 0), (256, 1), (256, 2))]
    (src, sl), (tgt, _) = pad_clouds(sources), pad_clouds(targets)
    per_target = [compact_pyramid(target_pyramid(t[None], small_net.config)) for t in targets]
    with torch.no_grad():
        plain = small_net(src, tgt, source_lengths=sl)
        cached = small_net(src, tgt, source_lengths=sl, target_pyramid=concat_pyramids(per_target))
    for k in ("nocs", "assignment", "gamma", "source_points", "target_points", "matched_index"):
        assert torch.equal(getattr(plain, k), getattr(cached, k)), k
    # a pyramid of other targets (a stale cache) or of another network is an error, not other neighbours
    swapped = concat_pyramids([per_target[1], per_target[0], per_target[2]])
    with pytest.raises(ValueError, match="not of these targets"):
        small_net(src, tgt, source_lengths=sl, target_pyramid=swapped)
    other = RegistrationConfig.preset("small").model_copy(update={"base_radius": small_net.config.base_radius * 1.5})
    with pytest.raises(ValueError, match="radii"):
        small_net(src, tgt, source_lengths=sl, target_pyramid=target_pyramid(tgt, other))
    with pytest.raises(TypeError, match="Pyramid"):
        small_net(src, tgt, source_lengths=sl, target_pyramid=per_target)
    batch = small_net.prepare(src, tgt, source_lengths=sl)
    with pytest.raises(ValueError, match="either a RegistrationBatch"):
        small_net(batch, target_pyramid=concat_pyramids(per_target))


def _garbage_padded(clouds, extra: int = 0, fill: float = float("nan")):
    """pad_clouds, but with ``fill`` (never read) past each cloud's length and ``extra`` more rows."""
    zero, lengths = pad_clouds(clouds)
    out = torch.full((zero.shape[0], zero.shape[1] + extra, 3), fill)
    for i, c in enumerate(clouds):
        out[i, : c.shape[0]] = c
    return out, lengths


def test_pad_clouds():
    a, b = torch.rand(3, 3), torch.rand(5, 3)
    padded, lengths = pad_clouds([a, b])
    assert padded.shape == (2, 5, 3) and lengths.dtype == torch.int64 and lengths.tolist() == [3, 5]
    assert torch.equal(padded[0, :3], a) and torch.equal(padded[0, 3:], torch.zeros(2, 3))
    assert torch.equal(padded[1], b)
    with pytest.raises(TypeError, match="non-empty list"):
        pad_clouds([])
    with pytest.raises(TypeError, match="non-empty list"):
        pad_clouds(torch.rand(2, 5, 3))
    with pytest.raises(ValueError, match="dtype"):
        pad_clouds([a, b.double()])


def test_padded_clouds_with_lengths(small_net):
    """(B, N, 3) padded + (B,) lengths, as PyTorch3D takes them: rows past a cloud's length are
    never read, so garbage padding gives exactly the result of the unpadded clouds."""
    obs = [_observe(_shape(n, s), s + 90) for n, s in ((150, 0), (300, 1))]
    sources, nocs = [o[0] for o in obs], [o[1] for o in obs]
    targets = [_shape(m, s + 95) for m, s in ((128, 0), (64, 1))]
    (src, sl), (tgt, tl) = _garbage_padded(sources, 7), _garbage_padded(targets, 3, 1e6)
    with torch.no_grad():
        ref = _run(small_net, sources, targets)
        out = small_net(src, tgt, source_lengths=sl, target_lengths=tl)
        alone = small_net(sources[0][None], targets[0][None])  # one cloud, unpadded
        one = small_net(src[:1], tgt[:1], source_lengths=sl[:1], target_lengths=tl[:1])  # padded with garbage
    for name in ("nocs", "assignment", "gamma", "matched_index", "matched_points", "source_points"):
        assert torch.equal(getattr(out, name), getattr(ref, name)), name
    for name in ("nocs", "assignment", "gamma", "matched_index", "source_points", "target_points"):
        assert torch.equal(getattr(one, name), getattr(alone, name)), name
    gt_nocs, _ = _garbage_padded(nocs, 7)
    assert torch.equal(coarse_nocs_targets(out, gt_nocs, sl), _gt(ref, nocs))
    with pytest.raises(ValueError, match="pass the source's lengths"):
        coarse_nocs_targets(out, pad_clouds(nocs)[0])  # None: all rows real, not the source's lengths


def test_lengths_are_checked(small_net):
    (src, sl), (tgt, tl) = pad_clouds([torch.rand(40, 3), torch.rand(50, 3)]), pad_clouds([_shape(64, 0)] * 2)
    with pytest.raises(ValueError, match=r"source_lengths \[41, 51\] must lie in 1\.\.50"):
        small_net(src, tgt, source_lengths=sl + 1, target_lengths=tl)
    with pytest.raises(ValueError, match="must lie in"):
        small_net(src, tgt, source_lengths=torch.tensor([0, 50]))
    with pytest.raises(TypeError, match="integer"):
        small_net(src, tgt, source_lengths=sl.float())
    with pytest.raises(TypeError, match="integer tensor or None"):
        small_net(src, tgt, source_lengths=[40, 50])
    with pytest.raises(ValueError, match=r"must be \(2,\)"):
        small_net(src, tgt, source_lengths=sl[:1])
    with pytest.raises(ValueError, match="on meta"):
        small_net(src, tgt, source_lengths=sl.to("meta"))
    out = small_net(src, tgt, source_lengths=sl.int())  # any integer dtype
    assert out.batch.source_lengths.dtype == torch.int64


def test_lists_and_stacked_clouds_are_rejected(small_net):
    """One convention at the boundary: lists and stacked (sum Ni, 3) clouds name it and pad_clouds."""
    sources, targets = [torch.rand(40, 3), torch.rand(50, 3)], [_shape(64, 0), _shape(48, 1)]
    with pytest.raises(TypeError, match=r"source must be a tensor, got a list.*\(B, N, 3\) with lengths.*pad_clouds"):
        small_net(sources, targets)
    with pytest.raises(TypeError, match="pad_clouds"):
        prepare_registration_batch(sources, targets, small_net.config)
    with pytest.raises(ValueError, match=r"\(B, N, 3\), got \(90, 3\).*pad_clouds"):
        small_net(torch.cat(sources), pad_clouds(targets)[0], source_lengths=torch.tensor([40, 50]))
    with pytest.raises(ValueError, match=r"target must be \(B, N, 3\), got \(64, 3\)"):
        small_net(sources[0][None], targets[0])
    out = _run(small_net, sources, targets)
    with pytest.raises(TypeError, match="pad_clouds"):
        coarse_nocs_targets(out, sources)


def test_forward_rejects_bad_input(small_net):
    tgt = _shape(64, 0)
    with pytest.raises(ValueError, match="fewer than 32"):
        _run(small_net, [torch.rand(31, 3)], [tgt])
    with pytest.raises(ValueError, match="NaN"):
        _run(small_net, [torch.full((40, 3), float("nan"))], [tgt])
    with pytest.raises(ValueError, match="target clouds"):
        _run(small_net, [torch.rand(40, 3), torch.rand(40, 3)], [tgt])
    with pytest.raises(ValueError, match="degenerate"):
        _run(small_net, [torch.ones(40, 3)], [tgt])
    with pytest.raises(ValueError, match="last dim 3"):
        _run(small_net, [torch.rand(40, 2)], [tgt])


def test_paper_preset_forward_tiny_batch():
    torch.manual_seed(0)
    net = RegistrationNet(RegistrationConfig.preset("paper"))
    src, _, _, _ = _observe(_shape(150, 3), 4)
    sources = [src[:40], src[40:100]]
    targets = [_shape(64, 5), _shape(48, 6)]
    with torch.no_grad():
        out = _run(net, sources, targets)
    _check_output(out, sources, targets)
    assert out.assignment.shape[2] == max(int(m) for m in out.target_mask.sum(1))


# ---------------------------------------------------------------- gradients / training


def test_gradients_reach_every_parameter(small_net):
    obs = [_observe(_shape(300, s), s + 30) for s in (0, 1)]
    targets = [_shape(200, 40), _shape(256, 41)]
    out = _run(small_net, [o[0] for o in obs], targets)
    gt = _gt(out, [o[1] for o in obs])
    small_net.zero_grad()
    registration_loss(out, gt)["loss"].backward()
    for name, p in small_net.named_parameters():
        assert p.grad is not None, name
        assert p.grad.abs().sum() > 0, name
        assert torch.isfinite(p.grad).all(), name
    small_net.zero_grad()


def test_backward_is_reproducible_with_two_threads(small_net):
    """Training resumes bit-identically only if a step's gradients do not depend on how threads
    interleave: every gather in the net uses index_select, whose backward sums in a fixed order
    (advanced indexing's index_put_ backward did not, on CPU, with 2 threads)."""
    obs = [_observe(_shape(3000, s), s) for s in range(4)]
    targets = [_shape(1024, 10 + s) for s in range(4)]
    before = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        grads = []
        for _ in range(2):
            small_net.zero_grad()
            out = _run(small_net, [o[0] for o in obs], targets)
            registration_loss(out, _gt(out, [o[1] for o in obs]))["loss"].backward()
            grads.append({n: p.grad.clone() for n, p in small_net.named_parameters()})
    finally:
        torch.set_num_threads(before)
        small_net.zero_grad()
    assert [n for n in grads[0] if not torch.equal(grads[0][n], grads[1][n])] == []


def test_overfits_one_small_batch():
    torch.manual_seed(0)
    net = RegistrationNet(RegistrationConfig.preset("small"))
    targets = [_shape(300, 50), _shape(250, 51)]
    obs = [_observe(t, 60 + i) for i, t in enumerate(targets)]
    (src, sl), (tgt, tl) = pad_clouds([o[0] for o in obs]), pad_clouds(targets)
    batch = net.prepare(src, tgt, source_lengths=sl, target_lengths=tl)
    gt = _gt(batch, [o[1] for o in obs])
    opt = torch.optim.Adam(net.parameters(), lr=1e-3)
    first, last, steps = None, None, 0  # at most 300 steps; speed is benchmarks/bench_models.py's business
    while steps < 300:
        loss = registration_loss(net(batch), gt)["loss"]
        opt.zero_grad()
        loss.backward()
        opt.step()
        steps += 1
        first = loss.item() if first is None else first
        last = loss.item()
        if last <= 0.1 * first:
            break
    assert last <= 0.1 * first, (first, last, steps)


# ---------------------------------------------------------------- ground truth and losses


def test_coarse_gt_equals_hand_barycentres(small_net):
    cfg = small_net.config
    g = torch.Generator().manual_seed(7)
    sources = [torch.rand(150, 3, generator=g) * 0.3, torch.rand(80, 3, generator=g) * 0.2 + 1.0]
    nocs = [torch.randn(150, 3, generator=g), torch.randn(80, 3, generator=g)]
    targets = [_shape(64, 8), _shape(64, 9)]
    (src, sl), (tgt, tl) = pad_clouds(sources), pad_clouds(targets)
    batch = prepare_registration_batch(src, tgt, cfg, source_lengths=sl, target_lengths=tl)
    gt = _gt(batch, nocs)
    assert cfg.coarse_layer == 1  # one voxel level between raw points and coarse points
    for i in range(2):
        # By hand: normalise like the network, group by voxel, average NOCS.
        x = (sources[i] - batch.source_center[i]) / batch.source_scale[i]
        origin = torch.floor(x.min(0).values / cfg.base_grid) * cfg.base_grid
        keys = torch.floor((x - origin) / cfg.base_grid).long()
        uniq, inv = torch.unique(keys, dim=0, return_inverse=True)
        cnt = torch.bincount(inv).float()[:, None]
        bary_x = torch.zeros(len(uniq), 3).index_add_(0, inv, x) / cnt
        bary_n = torch.zeros(len(uniq), 3).index_add_(0, inv, nocs[i]) / cnt
        sub, _ = grid_subsample(x, torch.tensor([x.shape[0]]), cfg.base_grid)
        match = torch.cdist(sub, bary_x).argmin(1)
        assert torch.allclose(sub, bary_x[match], atol=1e-6)
        n = sub.shape[0]
        assert int(batch.pyramid.lengths[1][i]) == n
        assert torch.allclose(gt[i, :n], bary_n[match], atol=1e-5)
        assert torch.equal(gt[i, n:], torch.zeros_like(gt[i, n:]))
    with pytest.raises(ValueError, match="lengths"):
        _gt(batch, [nocs[0], nocs[1][:-1]])


def test_coarse_gt_consistent_with_known_similarity(small_net):
    """source = s R target + t with NOCS = target: coarse GT = R^T (coarse - t) / s."""
    target = _shape(400, 11)
    R = random_rotation(1, torch.Generator().manual_seed(12))[0]
    s, t = 0.25, torch.tensor([0.05, 0.1, 0.8])
    source = target @ R.T * s + t
    with torch.no_grad():
        out = small_net(source[None], target[None])
    gt = coarse_nocs_targets(out, target[None])[0, : int(out.source_mask[0].sum())]
    coarse = out.instance(0)["source_points"]
    assert torch.allclose(gt, (coarse - t) @ R / s, atol=1e-4)
    # Coarse targets are the subsampled prior, in NOCS units: same geometry as the GT.
    assert torch.cdist(gt, out.instance(0)["target_points"]).min(1).values.max() < 0.1


def test_correspondence_loss_piecewise_and_entropy():
    pred = torch.zeros(1, 2, 3)
    gt = torch.tensor([[[0.05, 0.0, 0.0], [0.3, 0.0, -0.1]]])
    mask = torch.tensor([[True, True]])
    # Point 0: 5 * 0.05^2; point 1: (0.3 - 0.05) + 5 * 0.1^2; mean over the two points.
    expect = (5 * 0.05**2 + (0.25 + 0.05)) / 2
    assert correspondence_loss(pred, gt, mask).item() == pytest.approx(expect, rel=1e-6)
    assert correspondence_loss(pred, gt, torch.tensor([[True, False]])).item() == pytest.approx(5 * 0.05**2)
    # Uniform rows over 4 real targets (a fifth is padding): entropy log 4.
    log_a = torch.full((1, 2, 5), math.log(0.25))
    log_a[..., 4] = -math.inf
    assert assignment_entropy(log_a, mask).item() == pytest.approx(math.log(4), rel=1e-6)


def test_registration_loss_components(small_net):
    obs = _observe(_shape(200, 13), 14)
    out = small_net(obs[0][None], _shape(128, 15)[None])
    gt = coarse_nocs_targets(out, obs[1][None])
    cfg = RegistrationLossConfig()
    loss = registration_loss(out, gt, cfg)
    assert set(loss) == {"loss", "corr0", "corr1", "corr", "entropy"}
    m = out.source_mask
    assert loss["corr0"].item() == pytest.approx(correspondence_loss(out.nocs_unscaled, gt, m).item(), rel=1e-6)
    assert loss["corr1"].item() == pytest.approx(correspondence_loss(out.nocs, gt, m).item(), rel=1e-6)
    assert loss["corr"].item() == pytest.approx(0.6 * loss["corr0"].item() + 0.4 * loss["corr1"].item(), rel=1e-6)
    assert loss["loss"].item() == pytest.approx(loss["corr"].item() + 1e-4 * loss["entropy"].item(), rel=1e-6)
    # Before training A is spread out: entropy close to log(number of coarse targets).
    assert 0 < loss["entropy"].item() <= math.log(int(out.target_mask.sum())) + 1e-4
    with pytest.raises(ValueError, match="coarse_gt"):
        registration_loss(out, gt[:, :-1])


def test_checkpoint_roundtrip(tmp_path):
    from drpose.models import MODEL_REGISTRY, build_from_checkpoint, save_checkpoint

    net = RegistrationNet(RegistrationConfig.preset("small", d_model=48))
    save_checkpoint(tmp_path / "reg.pt", net, net.config, "registration")
    loaded, _ = build_from_checkpoint(tmp_path / "reg.pt", MODEL_REGISTRY, kind="registration")
    assert loaded.config == net.config
    state, other = net.state_dict(), loaded.state_dict()
    assert state.keys() == other.keys() and all(torch.equal(state[k], other[k]) for k in state)
    assert "backbone.encoder_blocks.0.KPConv.kernel_points" in state  # the kernel is saved


def test_state_dict_names_are_the_checkpoints():
    """The heads are modules of their own; their weights keep the checkpoint names."""
    net = RegistrationNet(RegistrationConfig.preset("small", d_model=48))
    tops = list(dict.fromkeys(k.split(".")[0] for k in net.state_dict()))
    assert tops == ["log_logit_scale", "backbone", "coarse_transformer", "inst_global", "category_global",
                    "scale_net", "mlp_s", "mlp_t"]
    assert {"inst_global.0.weight", "inst_global.2.weight", "scale_net.4.bias"} <= set(net.state_dict())


def test_matching_loss_picks_the_nearest_target():
    targets = torch.tensor([[[0.0, 0, 0], [0.3, 0, 0], [0.0, 0.3, 0], [9.0, 9, 9]]])
    tmask = torch.tensor([[True, True, True, False]])  # the far point is padding
    gt = torch.tensor([[[0.25, 0.02, 0.0], [0.01, 0.2, 0.0], [0.0, 8.0, 0.0]]])
    a = torch.tensor([[[0.1, 0.7, 0.2, 0.0], [0.5, 0.1, 0.4, 0.0], [0.2, 0.3, 0.5, 0.0]]])
    log_a = a.log()  # -inf on the padded column
    mask = torch.tensor([[True, True, True]])
    # nearest real targets: 1, 2 and (padding excluded) 2 for the far GT
    expect = -(math.log(0.7) + math.log(0.4) + math.log(0.5)) / 3
    assert matching_loss(log_a, targets, tmask, gt, mask).item() == pytest.approx(expect, rel=1e-6)
    mask = torch.tensor([[True, True, False]])
    expect = -(math.log(0.7) + math.log(0.4)) / 2
    assert matching_loss(log_a, targets, tmask, gt, mask).item() == pytest.approx(expect, rel=1e-6)


def test_match_weight_and_learnt_temperature(small_net):
    assert small_net.config.learn_temperature and hasattr(small_net, "log_logit_scale")
    paper = RegistrationNet(RegistrationConfig.preset("paper", d_model=24, first_feats_dim=16, global_dim=8,
                                                      scale_hidden=[8]))
    assert not hasattr(paper, "log_logit_scale")  # the reference has no temperature
    obs = _observe(_shape(200, 13), 14)
    target = _shape(128, 15)
    out = small_net(obs[0][None], target[None])
    gt = coarse_nocs_targets(out, obs[1][None])
    plain = registration_loss(out, gt)
    both = registration_loss(out, gt, RegistrationLossConfig(match_weight=0.5))
    assert "match" not in plain and both["match"].item() > 0
    m = matching_loss(out.log_assignment, out.target_points, out.target_mask, gt, out.source_mask)
    assert both["loss"].item() == pytest.approx(plain["loss"].item() + 0.5 * m.item(), rel=1e-6)
    # a larger logit scale sharpens A (lower entropy) without changing its argmax
    with torch.no_grad():
        small_net.log_logit_scale.fill_(2.0)
        sharp = small_net(obs[0][None], target[None])
        small_net.log_logit_scale.fill_(0.0)
    ent = lambda o: assignment_entropy(o.log_assignment, o.source_mask).item()  # noqa: E731
    assert ent(sharp) < ent(out)
    assert torch.equal(sharp.assignment.argmax(-1), out.assignment.argmax(-1))


def test_a_differentiable_target_gets_the_loss_gradient(small_net):
    """Joint training: A @ P is differentiable in the deformed prior; the neighbourhoods are not."""
    obs = [_observe(_shape(300, s), s + 70) for s in (0, 1)]
    targets = [_shape(200, 80).requires_grad_(True), _shape(256, 81).requires_grad_(True)]
    out = _run(small_net, [o[0] for o in obs], targets)  # pad_clouds keeps the targets' graph
    with torch.no_grad():
        ref = _run(small_net, [o[0] for o in obs], [t.detach() for t in targets])
    assert out.batch.target_raw is not None and ref.batch.target_raw is None
    assert torch.allclose(out.nocs, ref.nocs, atol=1e-6) and torch.allclose(out.target_points, ref.target_points)
    gt = _gt(out, [o[1] for o in obs])
    small_net.zero_grad()
    registration_loss(out, gt)["loss"].backward()
    for t in targets:
        assert t.grad is not None and t.grad.abs().sum() > 0 and torch.isfinite(t.grad).all()
    small_net.zero_grad()
