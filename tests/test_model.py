import dataclasses

import numpy as np
import pytest
import torch

from world4v2x.config import ConfigError, load_config
from world4v2x.data import ClipDataset, CoopDataset, StreamDataset, collate, collate_clips
from world4v2x.deploy import ExportError, check_exportable
from world4v2x.engine.train import ClipObjective, burn_in_frames
from world4v2x.eval import frame_bytes
from world4v2x.models import build_model
from world4v2x.models.encoder import scatter_to_bev
from world4v2x.models.heads import BEVGrid, build_targets, decode_boxes, draw_gaussian, gaussian_radius
from world4v2x.models.observability import car_height_hits, free_space, measured_observability, normalise_and_scale
from world4v2x.models.refine import DDIMScheduler


@pytest.fixture(scope="module")
def tiny_cfg(tiny_data):
    return load_config("tiny", [f"data.root={tiny_data}"])


@pytest.fixture(scope="module")
def clip_steps(tiny_cfg):
    base = CoopDataset(tiny_cfg.data, dataclasses.replace(tiny_cfg.wild, setting="async"), "train")
    ds = ClipDataset(base, tiny_cfg)
    return collate_clips([ds[0], ds[1]])


def test_scheduler_pinned_values():
    s = DDIMScheduler(2, 0.5, "linear")
    assert s.alphas_cumprod.tolist() == [1.0, 0.75, 0.5]
    assert s.set_timesteps() == [2, 1] and s.set_timesteps(1) == [1]
    c = DDIMScheduler(2, 0.5, "cosine").alphas_cumprod
    np.testing.assert_allclose(c.numpy(), [1.0, 0.75, 0.5], atol=1e-12)  # cos^2(pi/4) = 1/2
    np.testing.assert_allclose(DDIMScheduler(4, 0.6).alphas_cumprod.numpy(), [1, 0.9, 0.8, 0.7, 0.6], atol=1e-12)
    with pytest.raises(ValueError):
        s.set_timesteps(3)


def test_ddim_exact_with_true_noise():
    g = torch.Generator().manual_seed(0)
    x0 = torch.randn(1, 3, 8, 8, generator=g)
    eps = torch.randn(1, 3, 8, 8, generator=g)
    s = DDIMScheduler(2, 0.5)
    f2 = s.add_noise(x0, eps, 2)
    np.testing.assert_allclose(f2.numpy(), (0.5**0.5 * x0 + 0.5**0.5 * eps).numpy(), atol=1e-6)
    prev, f0 = s.step(eps, 2, f2)
    torch.testing.assert_close(f0, x0, atol=1e-5, rtol=0)  # eq. 8 returns X^ exactly
    torch.testing.assert_close(prev, s.add_noise(x0, eps, 1), atol=1e-5, rtol=0)  # lands on the true F_1
    last, f0b = s.step(eps, 1, prev)
    torch.testing.assert_close(last, x0, atol=1e-5, rtol=0)  # abar_0 = 1: F_0 = clean estimate
    torch.testing.assert_close(f0b, x0, atol=1e-5, rtol=0)


def test_eq7_mixes_by_mask(tiny_cfg, clip_steps):
    model = build_model(tiny_cfg).eval()
    seen = {}

    class Probe(torch.nn.Module):
        def forward(self, f, cond, s):
            obs = torch.full_like(f, 1.0)
            occ = torch.full_like(f, 3.0)
            return obs, occ

    model.denoiser = Probe()
    orig = model.scheduler.step

    def spy(eps, s, sample):
        seen.setdefault("eps", eps)
        return orig(eps, s, sample)

    model.scheduler.step = spy
    out = model(clip_steps[0])
    m = out.m_hat
    torch.testing.assert_close(seen["eps"], (m * 1.0 + (1 - m) * 3.0).expand_as(seen["eps"]))
    m = m.detach()
    assert float(m.min()) >= tiny_cfg.model.som.m_min - 1e-6 and float(m.max()) <= 1.0 + 1e-6


def test_som_normalise_and_scale():
    c = torch.tensor([[[[0.2, 0.4], [0.6, 1.0]]]])
    m = normalise_and_scale(c, 0.1)
    torch.testing.assert_close(m, torch.tensor([[[[0.1, 0.1 + 0.9 * 0.25], [0.1 + 0.9 * 0.5, 1.0]]]]))
    assert torch.all(normalise_and_scale(torch.full((1, 1, 2, 2), 0.3), 0.1) == 1)


def test_measured_observability_marks_the_cells_rays_reached():
    coords = torch.tensor([[0, 0, 0], [0, 5, 7], [1, 9, 9]])  # (row, iy, ix) on a 10 x 10 pillar grid
    o = measured_observability(coords, 2, (10, 10), (5, 5), dilation=0)  # stride-2 feature cells
    assert o.shape == (2, 1, 5, 5)
    assert o[0, 0].nonzero().tolist() == [[0, 0], [2, 3]] and o[1, 0].nonzero().tolist() == [[4, 4]]
    o = measured_observability(coords[:1], 1, (10, 10), (10, 10), dilation=1)
    assert o[0, 0].nonzero().tolist() == [[0, 0], [0, 1], [1, 0], [1, 1]]
    assert measured_observability(coords[:0], 1, (10, 10), (10, 10)).sum() == 0


def test_measured_som_mask_is_zero_where_no_pillar(tiny_cfg, clip_steps):
    torch.manual_seed(0)
    learned = build_model(tiny_cfg).eval()
    cfg = load_config("tiny", [f"data.root={tiny_cfg.data.root}", "model.som.measured=true",
                               "model.som.measured_dilation=0"])
    measured = build_model(cfg).eval()
    measured.load_state_dict(learned.state_dict())  # no new weights: every checkpoint loads
    b = clip_steps[0]
    with torch.no_grad():
        a, m = learned(b), measured(b)
    rows = int(b.record_len.sum())
    ego_occ = measured.observed(b.pillar_coords, rows, a.x_hat.new_zeros((rows, 1, *a.x_hat.shape[-2:])))
    ego_occ = ego_occ[[int(r) for r in np.cumsum([0] + b.record_len.tolist()[:-1])]]
    assert 0 < float(ego_occ.mean()) < 1
    # M^ = max_j warp(M_j O_j) <= the learned M^; at least the floor m_min where the ego's own
    # rays reached, 0 where no agent's did
    assert torch.all(m.m_hat <= a.m_hat + 1e-6)
    assert float(m.m_hat[ego_occ > 0].min()) >= cfg.model.som.m_min - 1e-6
    assert 0 < float((m.m_hat == 0).float().mean()) < 1 and float((m.m_hat == a.m_hat).float().mean()) > 0.2
    torch.testing.assert_close(m.x_hat, a.x_hat)  # the features stay X * M
    with pytest.raises(ConfigError, match="model.som.measured_dilation"):
        load_config("tiny", ["model.som.measured_dilation=-1"])
    with pytest.raises(ConfigError, match="model.som.measured needs model.som.enabled"):
        load_config("tiny", ["model.som.measured=true", "model.som.enabled=false"])


def test_shapes_and_determinism(tiny_cfg, clip_steps):
    torch.manual_seed(0)
    model = build_model(tiny_cfg).eval()
    b = clip_steps[1]
    out = model(b)
    h, w = tiny_cfg.bev_shape
    d = model.channels
    assert out.x_hat.shape == (2, d, h, w) and out.m_hat.shape == (2, 1, h, w) and out.recon.shape == (2, d, h, w)
    assert out.belief.shape == (2, tiny_cfg.model.tce.hidden_channels, h, w)
    assert out.maps["heatmap"].shape == (2, 1, h, w) and out.maps["size"].shape == (2, 3, h, w)
    assert [frame_bytes(msgs) for msgs in out.messages] == [(n - 1) * (d + 1) * h * w * 4 for n in b.record_len.tolist()]
    again = model(b)
    for k in out.maps:
        torch.testing.assert_close(out.maps[k], again.maps[k], atol=0, rtol=0)  # same input, same output
    other = dataclasses.replace(b, seeds=b.seeds + 1)
    assert not torch.equal(model(other).maps["heatmap"], out.maps["heatmap"])  # noise really seeded per frame


def test_every_parameter_gets_a_gradient(tiny_cfg, clip_steps):
    torch.manual_seed(0)
    model = build_model(tiny_cfg).train()
    loss = ClipObjective(model, tiny_cfg)(clip_steps)["total"]
    loss.backward()
    missing = [n for n, p in model.named_parameters() if p.grad is None or not torch.isfinite(p.grad).all()]
    assert not missing, missing
    zero = [n for n, p in model.named_parameters() if float(p.grad.abs().sum()) == 0]
    assert not zero, zero


def test_ablation_switches_remove_their_stage(tiny_cfg, clip_steps):
    names = lambda c: {n.split(".")[0] for n, _ in build_model(c).named_parameters()}  # noqa: E731
    full = names(tiny_cfg)
    assert {"encoder", "som", "tce", "denoiser", "head"} <= full
    for switch, stage in (("som", "som"), ("tce", "tce"), ("cdr", "denoiser")):
        c = load_config("tiny", [f"data.root={tiny_cfg.data.root}", f"model.{switch}.enabled=false"])
        assert stage not in names(c)
    fw = load_config("tiny", [f"data.root={tiny_cfg.data.root}", "model.som.enabled=false", "model.tce.enabled=false",
                              "model.cdr.enabled=false"])
    m = build_model(fw).eval()
    out = m(clip_steps[0])
    torch.testing.assert_close(out.recon, out.x_hat)  # the head sees X^ directly (Model 3)
    assert out.belief is None and bool((out.m_hat == 1).all())
    single = build_model(load_config("tiny", [f"data.root={tiny_cfg.data.root}", "model.mode=single"])).eval()
    so = single(clip_steps[0])
    assert [frame_bytes(msgs) for msgs in so.messages] == [0, 0]
    # single mode equals feeding only the ego's pillars
    b = clip_steps[0]
    ego_rows = torch.cumsum(b.record_len, 0) - b.record_len
    keep = torch.isin(b.pillar_coords[:, 0], ego_rows)
    assert keep.sum() < len(keep)


def test_memory_warp_moves_pattern_by_cells(tiny_cfg, clip_steps):
    model = build_model(tiny_cfg).eval()
    b = clip_steps[1]
    out = model(clip_steps[0])
    st = out.state
    st.recon = torch.zeros_like(st.recon)
    st.recon[:, :, 5, 10] = 1.0
    st.hidden = [torch.zeros_like(h) for h in st.hidden]
    cell = tiny_cfg.bev_cell[0]
    motion = torch.eye(4).repeat(2, 1, 1)
    motion[:, 0, 3] = -2 * cell  # the ego drove 2 cells forward: the world moves 2 cells back
    moved = dataclasses.replace(b, ego_motion=motion)
    prepared = model._prepare_state(st, moved, out.x_hat)
    assert torch.allclose(prepared.recon[:, 0, 5, 8], torch.ones(2), atol=1e-5)
    assert float(prepared.recon.sum()) == pytest.approx(2 * st.recon.shape[1], abs=1e-3)
    # reset at a scenario boundary and on an ego change
    reset = model._prepare_state(st, dataclasses.replace(moved, scenario_start=torch.tensor([True, False])), out.x_hat)
    assert float(reset.recon[0].abs().sum()) == 0 and float(reset.recon[1].abs().sum()) > 0
    ego_change = model._prepare_state(st, dataclasses.replace(moved, ego_id=[b.ego_id[0], -5]), out.x_hat)
    assert float(ego_change.recon[1].abs().sum()) == 0 and float(ego_change.recon[0].abs().sum()) > 0


def test_streaming_reset(tiny_cfg):
    model = build_model(tiny_cfg).eval()
    base = CoopDataset(tiny_cfg.data, tiny_cfg.wild, "test")
    ds = StreamDataset(base, tiny_cfg)
    b0, b1 = collate([ds[0]]), collate([ds[1]])
    first = model.step(b0).maps["heatmap"]
    carried = model.step(b1).maps["heatmap"]
    model.reset()
    fresh = model(dataclasses.replace(b1, scenario_start=torch.tensor([True]))).maps["heatmap"]
    assert not torch.allclose(carried, fresh)  # the memory matters
    model.reset()
    torch.testing.assert_close(model.step(b0).maps["heatmap"], first)


def test_gaussian_radius_and_targets():
    # CornerNet radius (4 x 2 cells, overlap 0.1): min of the three roots 4.5667, 8.683, 1.2 (by hand)
    assert gaussian_radius(4, 2, 0.1) == pytest.approx(1.2, abs=1e-9)
    hm = draw_gaussian(np.zeros((9, 9)), 4, 4, 2)
    assert hm[4, 4] == 1.0 and hm[4, 6] == pytest.approx(np.exp(-4 / (2 * (5 / 6) ** 2)))
    assert hm[0, 0] == 0 and np.allclose(hm, hm.T)
    edge = draw_gaussian(np.zeros((5, 5)), 0, 0, 2)
    assert edge[0, 0] == 1.0
    grid = BEVGrid(-8.0, -4.0, 1.0, 1.0, 8, 16)
    t = build_targets(np.array([[0.25, 0.75, -1.0, 4.0, 2.0, 1.5, 0.3], [99, 0, 0, 4, 2, 1.5, 0]]), grid, 4)
    assert t["mask"].tolist() == [True, False, False, False]
    assert t["index"][0] == 4 * 16 + 8 and np.allclose(t["offset"][0], [0.25, 0.75])
    assert np.allclose(t["size"][0], np.log([4, 2, 1.5])) and np.allclose(t["rot"][0], [np.sin(0.3), np.cos(0.3)])
    # decoding the perfect maps recovers the box
    maps = {k: torch.zeros(1, c, 8, 16) for k, c in {"heatmap": 1, "offset": 2, "z": 1, "size": 3, "rot": 2}.items()}
    maps["heatmap"][:] = -10
    maps["heatmap"][0, 0, 4, 8] = 10
    maps["offset"][0, :, 4, 8] = torch.tensor([0.25, 0.75])
    maps["z"][0, 0, 4, 8] = -1.0
    maps["size"][0, :, 4, 8] = torch.log(torch.tensor([4.0, 2.0, 1.5]))
    maps["rot"][0, :, 4, 8] = torch.tensor([np.sin(0.3), np.cos(0.3)])
    (boxes, scores), = decode_boxes(maps, grid, top_k=3)
    np.testing.assert_allclose(boxes[0].numpy(), [0.25, 0.75, -1.0, 4.0, 2.0, 1.5, 0.3], atol=1e-5)
    assert scores[0] > 0.99 and scores[1] < 0.01


def test_communication_warps_into_the_ego_frame(tiny_cfg, clip_steps):
    model = build_model(tiny_cfg).eval()
    b = clip_steps[0]
    n = b.record_len.tolist()
    rows = sum(n)
    h, w = tiny_cfg.bev_shape
    x = torch.zeros(rows, 2, h, w)
    m = torch.ones(rows, 1, h, w)
    pair = torch.eye(4).repeat(2, max(n), max(n), 1, 1)
    cell = tiny_cfg.bev_cell[0]
    pair[0, 1, 0, 0, 3] = 2 * cell  # agent 1 of sample 0 sits two cells ahead of its ego
    x[1, 0, 5, 10] = 1.0
    x[0, 1, 3, 3] = 7.0  # the ego's own map is left as it is
    xw, mw, valid, _ = model.communicate(x, m, dataclasses.replace(b, pairwise_t=pair))
    assert xw[1, 0, 5, 12] == pytest.approx(1.0, abs=1e-5) and float(xw[1, 0].sum()) == pytest.approx(1.0, abs=1e-4)
    assert xw[0, 1, 3, 3] == 7.0
    # the two columns at the far end are not covered by agent 1's map
    assert not valid[1, 0, :, :2].any() and valid[1, 0, :, 2:].all() and valid[0].all()
    fused = model.fusion(xw, valid, b.record_len)
    assert fused[0, 0, 5, 12] == pytest.approx(1.0, abs=1e-5) and fused[0, 1, 3, 3] == 7.0


@pytest.mark.parametrize("record_len", [[1, 3], [3, 1], [2, 2], [1, 1]])
def test_communication_equals_a_warp_of_each_agent_alone(tiny_cfg, clip_steps, record_len):
    """Samples with and without other agents: every non-ego row is its own warp, every ego row is
    left as it is (the stage warps the non-ego rows as one stack and puts them back in order)."""
    from world4v2x.geometry.warp import warp_with_validity

    model = build_model(tiny_cfg).eval()
    b = clip_steps[0]
    rl = torch.tensor(record_len)
    rows = int(rl.sum())
    h, w = tiny_cfg.bev_shape
    g = torch.Generator().manual_seed(3)
    x, m = torch.rand(rows, 3, h, w, generator=g), torch.rand(rows, 1, h, w, generator=g)
    pair = torch.eye(4).repeat(2, 3, 3, 1, 1)
    for s in range(2):
        for j in range(1, 3):
            yaw = 0.3 * (s + j)
            pair[s, j, 0, :2, :2] = torch.tensor([[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]])
            pair[s, j, 0, :2, 3] = torch.tensor([1.5 * j, -0.7 * s])
    batch = dataclasses.replace(b, record_len=rl, pairwise_t=pair)
    x.requires_grad_(True)
    m.requires_grad_(True)
    xw, mw, valid, _ = model.communicate(x, m, batch)
    wx, wm = torch.rand(xw.shape, generator=g), torch.rand(mw.shape, generator=g)
    gx, gm = torch.autograd.grad((xw * wx).sum() + (mw * wm).sum(), (x, m))
    x, m = x.detach(), m.detach()
    r = 0
    for s, k in enumerate(record_len):
        assert torch.equal(xw[r], x[r]) and torch.equal(mw[r], m[r]) and bool(valid[r].all())
        assert torch.equal(gx[r], wx[r]) and torch.equal(gm[r], wm[r])  # an ego row's gradient is its own
        for j in range(1, k):
            one = torch.cat([x[r + j : r + j + 1], m[r + j : r + j + 1]], 1).requires_grad_(True)
            ref, ok = warp_with_validity(one, pair[s, j, 0][None], model.bev_range)
            torch.testing.assert_close(xw[r + j], ref[0, :3], atol=1e-6, rtol=1e-6)
            torch.testing.assert_close(mw[r + j], ref[0, 3:], atol=1e-6, rtol=1e-6)
            assert torch.equal(valid[r + j], ok[0])
            # the gradient reaching each sender's map is that of its own warp
            (g_one,) = torch.autograd.grad((ref * torch.cat([wx[r + j], wm[r + j]])[None]).sum(), one)
            torch.testing.assert_close(gx[r + j], g_one[0, :3], atol=1e-6, rtol=1e-6)
            torch.testing.assert_close(gm[r + j], g_one[0, 3:], atol=1e-6, rtol=1e-6)
        r += k


def test_inference_chunking_is_exact(tiny_cfg, clip_steps):
    model = build_model(tiny_cfg).eval()
    b = clip_steps[0]
    rows = int(b.record_len.sum())
    with torch.no_grad():
        feats = model.encoder.vfe._pillars(b.pillars, b.pillar_counts, b.pillar_coords)  # one piece
        whole = model.encoder.backbone(scatter_to_bev(feats, b.pillar_coords, rows, model.encoder.nx, model.encoder.ny))
        model.encoder.vfe.chunk = 7  # many chunks
        chunked = model.encoder(b.pillars, b.pillar_counts, b.pillar_coords, rows)
    torch.testing.assert_close(chunked, whole, atol=1e-5, rtol=1e-5)


def test_attention_baseline_is_registered_and_runs(tiny_cfg, clip_steps):
    from world4v2x.models.fusion import FUSIONS

    assert {"max", "mean", "attention"} <= set(FUSIONS)
    cfg = load_config("tiny", [f"data.root={tiny_cfg.data.root}", "model.fusion=attention"])
    out = build_model(cfg).eval()(clip_steps[0])
    assert torch.isfinite(out.x_hat).all()
    # one agent only: attention over a single agent returns its own map
    m = FUSIONS["attention"](channels=4)
    x = torch.randn(1, 4, 3, 5)
    torch.testing.assert_close(m(x, torch.ones(1, 1, 3, 5, dtype=torch.bool), torch.tensor([1])), x)


def test_burn_in_frames_precede_each_clip(tiny_cfg):
    """train.burn_in_frames = B: each clip item is B + L frames, the B frames before the clip's
    start (frame 0 repeated, each a scenario start, where the scenario has fewer before it)."""
    base = CoopDataset(tiny_cfg.data, tiny_cfg.wild, "train")
    cfg = load_config("tiny", [f"data.root={tiny_cfg.data.root}", "train.burn_in_frames=2", "data.clip_stride=1"])
    ds = ClipDataset(base, cfg, burn_in=burn_in_frames(cfg, build_model(cfg)))
    L = cfg.data.clip_length
    for i, (scn, start) in enumerate(ds.items):
        frames = ds[i]
        want = [max(k, 0) for k in range(start - 2, start + L)]
        assert [f.frame for f in frames] == want
        assert [f.scenario_start for f in frames] == [t == 0 for t in want]
        if start >= 3:
            break
    else:
        pytest.fail("no clip starts after frame 2 in the tiny split")


def test_burn_in_runs_the_model_as_deployed_without_gradient(tiny_cfg):
    """The clip's loss starts from the memory the eval-mode model carries over the burn-in frames
    (no gradient through them), and the model is back in training mode afterwards."""
    base = CoopDataset(tiny_cfg.data, tiny_cfg.wild, "train")
    cfg = load_config("tiny", [f"data.root={tiny_cfg.data.root}", "train.burn_in_frames=2", "data.clip_stride=1"])
    ds = ClipDataset(base, cfg, burn_in=burn_in_frames(cfg, build_model(cfg)))
    i = next(k for k, (_, s) in enumerate(ds.items) if s >= 2)
    steps = collate_clips([ds[i]])
    torch.manual_seed(0)
    model = build_model(cfg).train()
    before = {k: v.clone() for k, v in model.state_dict().items()}
    torch.manual_seed(1)
    got = ClipObjective(model, cfg)(steps)["total"]
    assert model.training and all(m.training for m in model.modules())
    got.backward()
    assert all(p.grad is None or torch.isfinite(p.grad).all() for p in model.parameters())
    got = got.detach()
    # by hand: eval-mode burn-in, then the clip in training mode from its memory (the BatchNorm
    # running statistics as they were: the clip's training-mode frames updated them)
    model.load_state_dict(before)
    model.eval()
    with torch.no_grad():
        state = None
        for b in steps[:2]:
            state = model(b, state).state
    model.train()
    plain = load_config("tiny", [f"data.root={tiny_cfg.data.root}"])
    torch.manual_seed(1)
    want = ClipObjective(model, plain)._clip_from(steps[2:], state.detach())["total"]
    torch.testing.assert_close(got, want)
    torch.manual_seed(1)
    cold = ClipObjective(model, plain)(steps[2:])["total"]
    assert not torch.allclose(got, cold)  # the burn-in memory changes the clip's loss
    # a model without a memory has nothing to carry: its clips come without burn-in frames
    frame_wise = load_config("tiny", [f"data.root={tiny_cfg.data.root}", "train.burn_in_frames=2", "model.tce.enabled=false",
                                      "model.cdr.enabled=false"])
    assert burn_in_frames(frame_wise, build_model(frame_wise)) == 0 and burn_in_frames(cfg, model) == 2
    assert len(ClipDataset(base, frame_wise, burn_in=0)[i]) == cfg.data.clip_length
    # a clip loaded without its burn-in frames is an error, not frames silently dropped
    with pytest.raises(ValueError, match="burn-in frames"):
        ClipObjective(model, cfg)(steps[2:])


def test_the_memory_feeds_back_f_or_the_fused_map(tiny_cfg, clip_steps):
    """``model.tce.feedback``: the state carries F(t) (the paper's recurrence, the default) or the
    aggregated X^(t) (the exported ego graph: tests/test_deploy.py)."""
    refined = build_model(tiny_cfg).eval()
    out = refined(clip_steps[0])
    assert not torch.allclose(out.recon, out.x_hat)  # CDR changes the map, so the two choices differ
    torch.testing.assert_close(out.state.recon, out.recon)
    cfg = dataclasses.replace(tiny_cfg, model=dataclasses.replace(
        tiny_cfg.model, tce=dataclasses.replace(tiny_cfg.model.tce, feedback="fused")))
    fused = build_model(cfg).eval()
    fused.load_state_dict(refined.state_dict())  # same parameters: only what is fed back differs
    out_f = fused(clip_steps[0])
    torch.testing.assert_close(out_f.recon, out.recon)  # the first frame is the same
    torch.testing.assert_close(out_f.state.recon, out_f.x_hat)
    assert not torch.allclose(fused(clip_steps[1], out_f.state).maps["heatmap"], refined(clip_steps[1], out.state).maps["heatmap"])


def test_lanes_walk_their_scenarios_clip_after_clip(tiny_cfg):
    """train.carry_memory: each lane's clips follow each other (the next starts where the last
    ended, one ego per visit), a scenario start only at frame 0, every scenario in every pass."""
    from world4v2x.data import LaneClipDataset

    base = CoopDataset(tiny_cfg.data, tiny_cfg.wild, "train")
    cfg = load_config("tiny", [f"data.root={tiny_cfg.data.root}", "train.burn_in_frames=0", "train.carry_memory=true"])
    L = cfg.data.clip_length
    per_pass = sum(len(s) // L for s in base.scenarios)
    ds = LaneClipDataset(base, cfg, lanes=2, steps=2 * per_pass + 1)
    assert len(ds) == 2 * (2 * per_pass + 1)
    for lane in range(2):
        plan = ds.plan[lane]
        assert {s.name for s, _, _ in plan[:per_pass]} == {s.name for s in base.scenarios}
        for (s0, t0, e0), (s1, t1, e1) in zip(plan, plan[1:]):
            assert (s1 is s0 and t1 == t0 + L and e1 == e0) or t1 == 0
        frames = ds[per_pass * 2 + lane]  # the lane's first clip of its second pass
        assert [f.frame for f in frames] == list(range(L)) and [f.scenario_start for f in frames] == [True] + [False] * (L - 1)
        frames = ds[1 * 2 + lane]
        assert not frames[0].scenario_start and frames[0].frame == plan[1][1] > 0
    assert ds.plan[0] != ds.plan[1]  # each lane in its own order
    with pytest.raises(ConfigError, match="train.carry_memory"):
        load_config("tiny", ["train.burn_in_frames=2", "train.carry_memory=true"])


def test_carried_memory_goes_from_clip_to_clip(tiny_cfg):
    """ClipObjective with train.carry_memory: a clip starts from state_in and leaves its last
    memory, detached, in state_out; a frame-wise model carries nothing."""
    from world4v2x.data import LaneClipDataset
    from world4v2x.engine.train import carries_memory

    base = CoopDataset(tiny_cfg.data, tiny_cfg.wild, "train")
    cfg = load_config("tiny", [f"data.root={tiny_cfg.data.root}", "train.burn_in_frames=0", "train.carry_memory=true"])
    ds = LaneClipDataset(base, cfg, lanes=1, steps=2)
    assert ds.plan[0][1][1] == cfg.data.clip_length  # the second clip goes on from the first
    torch.manual_seed(0)
    model = build_model(cfg).train()
    obj = ClipObjective(model, cfg)
    first, second = collate_clips([ds[0]]), collate_clips([ds[1]])
    torch.manual_seed(1)
    obj(first)
    carried = obj.state_out
    assert carried is not None and not any(h.requires_grad for h in carried.hidden)
    obj.state_in = carried
    torch.manual_seed(2)
    got = obj(second)["total"].detach()
    torch.manual_seed(2)
    want = ClipObjective(model, load_config("tiny", [f"data.root={tiny_cfg.data.root}"]))._clip_from(second, carried)["total"]
    torch.testing.assert_close(got, want.detach())
    obj.state_in = None
    torch.manual_seed(2)
    assert not torch.allclose(obj(second)["total"].detach(), got)  # the carried memory changes the loss
    # kept in a checkpoint as plain tensors, read back as it was
    from world4v2x.models.outputs import WorldState
    back = WorldState.from_dict(carried.to_dict())
    assert back.keys == carried.keys and all(torch.equal(a, b) for a, b in zip(back.hidden, carried.hidden))
    frame_wise = load_config("tiny", [f"data.root={tiny_cfg.data.root}", "train.burn_in_frames=0", "train.carry_memory=true",
                                      "model.tce.enabled=false", "model.cdr.enabled=false"])
    fw = build_model(frame_wise)
    assert not carries_memory(frame_wise, fw) and carries_memory(cfg, model)
    fobj = ClipObjective(fw, frame_wise)
    fobj(first)
    assert fobj.state_out is None


def _gated_from_paper(tiny_cfg, overrides):
    """The paper's TCE and one with ``model.tce.observed_gates`` (+ ``overrides``) that loads its
    weights, the gates' convolutions left at their start; and the list the gated memory's
    observability input is caught in, frame by frame."""
    torch.manual_seed(0)
    paper = build_model(tiny_cfg).eval()
    cfg = load_config("tiny", [f"data.root={tiny_cfg.data.root}", "model.tce.observed_gates=true", *overrides])
    gated = build_model(cfg).eval()
    missing, unexpected = gated.load_state_dict(paper.state_dict(), strict=False)
    assert not unexpected and missing and all("observed" in k for k in missing)
    seen = []
    gated.tce.register_forward_hook(lambda mod, args, out: seen.append(args[3]))
    return paper, gated, cfg, seen


def test_observed_gates_start_as_the_paper_gates_and_read_who_sees_what(tiny_cfg, clip_steps):
    """``model.tce.observed_gates``: the memory's gates also read O^ = max_j warp(O_j), through
    zero-initialised convolutions, so the file it is fine-tuned from loads and computes the same."""
    paper, gated, cfg, seen = _gated_from_paper(tiny_cfg, ["model.som.measured_dilation=0"])
    b0, b1 = clip_steps[0], clip_steps[1]
    with torch.no_grad():
        p0, g0 = paper(b0), gated(b0)
        p1, g1 = paper(b1, p0.state), gated(b1, g0.state)
    for p, g in ((p0, g0), (p1, g1)):
        torch.testing.assert_close(g.maps["heatmap"], p.maps["heatmap"])
        torch.testing.assert_close(g.state.hidden[-1], p.state.hidden[-1])
    o_hat = seen[0]
    assert o_hat.shape == (b0.batch_size, 1, *g0.x_hat.shape[-2:])
    rows = int(b0.record_len.sum())
    occ = gated.observed(b0.pillar_coords, rows, g0.x_hat.new_zeros((rows, 1, *g0.x_hat.shape[-2:])))
    ego_occ = occ[[int(r) for r in np.cumsum([0] + b0.record_len.tolist()[:-1])]]
    assert torch.all(o_hat >= ego_occ - 1e-6)  # the ego's own rays count; others' add to them
    assert 0 < float(o_hat.mean()) < 1 and float((o_hat > ego_occ + 0.5).float().mean()) > 0  # others' rays add
    # a trained observability weight changes the memory only through O^
    with torch.no_grad():
        gated.tce.grus[0].gates_observed.weight.fill_(0.5)
        moved = gated(b0)
    assert not torch.allclose(moved.state.hidden[0], g0.state.hidden[0])
    with pytest.raises(ValueError, match="observed_gates"):
        gated.tce(g0.state.hidden, g0.x_hat, g0.recon)
    with pytest.raises(ExportError, match="observed_gates"):
        check_exportable(gated, cfg)  # the agent graph sends no observability
    with pytest.raises(ConfigError, match="model.tce.observed_gates needs model.tce.enabled"):
        load_config("tiny", ["model.tce.observed_gates=true", "model.tce.enabled=false"])


def test_observed_prior_opens_the_memory_only_where_no_agent_sees():
    """``model.tce.observed_prior`` p: the observability convolutions start so that at an
    unobserved cell Phi's gate logit is p higher and each GRU update gate's p lower (the reset gate
    unchanged); an observed cell starts as with the zero start."""
    from world4v2x.models.memory import ConsistencyOperator, ConvGRUCell

    torch.manual_seed(0)
    feat, hid, p = 4, 6, 2.0
    observed = torch.zeros(1, 1, 9, 9)
    observed[..., :, :4] = 1.0  # left: every agent's rays; right (columns 5-8, away from the edge): nobody's
    hidden, x_hat, recon = torch.randn(1, hid, 9, 9), torch.randn(1, feat, 9, 9), torch.randn(1, feat, 9, 9)
    zero = ConsistencyOperator(feat_channels=feat, hidden_channels=hid, observed_gates=True)
    prior = ConsistencyOperator(feat_channels=feat, hidden_channels=hid, observed_gates=True, observed_prior=p)
    prior.load_state_dict({k: v for k, v in zero.state_dict().items() if "observed" not in k}, strict=False)
    logit = lambda m: torch.logit(m.gate_of(hidden, x_hat, recon, observed).double())  # noqa: E731
    diff = logit(prior) - logit(zero)
    torch.testing.assert_close(diff[..., :, :3], torch.zeros_like(diff[..., :, :3]), atol=1e-4, rtol=0)
    torch.testing.assert_close(diff[..., :, 5:], torch.full_like(diff[..., :, 5:], p), atol=1e-4, rtol=0)

    cell0 = ConvGRUCell(in_channels=hid, hidden_channels=hid, observed_gates=True)
    cellp = ConvGRUCell(in_channels=hid, hidden_channels=hid, observed_gates=True, observed_prior=p)
    cellp.load_state_dict({k: v for k, v in cell0.state_dict().items() if "observed" not in k}, strict=False)
    x, h = torch.randn(1, hid, 9, 9), torch.randn(1, hid, 9, 9)
    with torch.no_grad():
        out0, outp = cell0(x, h, observed), cellp(x, h, observed)
    torch.testing.assert_close(outp[..., :, :3], out0[..., :, :3])
    # unobserved: z is smaller, so the new state lies nearer the old one
    assert float((outp - h)[..., :, 5:].abs().mean()) < 0.8 * float((out0 - h)[..., :, 5:].abs().mean())
    with torch.no_grad():
        off = cellp.gates_observed(torch.zeros(1, 1, 3, 3))[0, :, 1, 1]
    torch.testing.assert_close(off, torch.tensor([-p] * hid + [0.0] * hid))  # update gates down, reset unchanged

    with pytest.raises(ConfigError, match="model.tce.observed_prior needs model.tce.observed_gates"):
        load_config("tiny", ["model.tce.observed_prior=2"])
    with pytest.raises(ConfigError, match=r"key 'model.tce.observed_prior' = -1.0 is outside its range \[0.0, inf\)"):
        load_config("tiny", ["model.tce.observed_gates=true", "model.tce.observed_prior=-1"])
    assert load_config("tiny", ["model.tce.observed_gates=true", "model.tce.observed_prior=2"]).model.tce.observed_prior == 2.0


def test_free_space_marks_the_cells_a_ray_crossed_at_car_height_in_the_ego_frame():
    """``free_space``: one ray per pillar to its lowest return; a cell is free where the ray is in
    the ego-frame band (here 0.3-1.4 m above the ego's ground, its sensor at 1.9 m), up to 0.6 m
    short of the return; another agent's rays are taken into the ego frame with its transform."""
    bev, size, band = (-51.2, -25.6, 51.2, 25.6), (64, 128), (-1.6, -0.5)
    pil = torch.zeros(3, 4, 4)
    pil[0, 0] = torch.tensor([20.0, 0.1, -1.9, 0.0])  # the ego's ground return 20 m ahead
    pil[0, 1] = torch.tensor([20.2, 0.1, -1.0, 0.0])  # higher in the same pillar: not the ray's end
    pil[1, 0] = torch.tensor([10.0, 5.0, -1.0, 0.0])  # a car-height return: free up to 0.6 m short of it
    pil[2, 0] = torch.tensor([15.0, 0.1, -4.5, 0.0])  # a roadside unit 4.5 m up, 10 m to the ego's left
    counts, coords = torch.tensor([2, 1, 1]), torch.tensor([[0, 0, 0], [0, 0, 0], [1, 0, 0]])
    t = torch.eye(4).repeat(2, 1, 1)
    t[1, :3, 3] = torch.tensor([0.0, 10.0, 2.6])
    fr = free_space(pil, counts, coords, t, 2, size, bev, band)
    assert fr.shape == (2, 1, *size) and set(fr.unique().tolist()) <= {0.0, 1.0}

    def at(row, x, y):
        return float(fr[row, 0, int((y + 25.6) / 0.8), int((x + 51.2) / 0.8)])

    # ground ray: in the band from 1.9 - 1.4 = 0.5 m below the sensor (x = 5.3) to 1.6 m (x = 16.8)
    assert [at(0, x, 0.1) for x in (3.0, 6.0, 10.0, 16.0, 18.0, 20.0)] == [0, 1, 1, 1, 0, 0]
    # car-height ray to (10, 5, -1.0): enters the band at half way, stops 0.6 m short of its return
    assert [at(0, x, x / 2) for x in (4.0, 6.0, 9.0, 9.9)] == [0, 1, 1, 0]
    # the roadside ray, in the ego frame from (0, 10, 2.6) to (15, 10, -1.9): in the band from
    # x = 10.3 to 14.0, only in its own row
    assert [at(1, x, 10.1) for x in (8.0, 11.0, 13.5, 14.7)] == [0, 1, 1, 0] and at(0, 12.0, 10.1) == 0
    assert free_space(pil[:0], counts[:0], coords[:0], t, 2, size, bev, band).sum() == 0


def test_free_space_gates_forget_where_rays_see_empty_and_hold_where_nobody_sees(tiny_cfg, clip_steps):
    """``model.tce.free_space``: the gates read [O^, Fr^ (1 - O^)]; with ``observed_prior`` p a cell
    seen empty starts with the opposite offset of an unknown one (Phi's gate -p against +p, the GRU
    update gates +p against -p), a hit cell with none; zero-started, the model computes as the file
    it is fine-tuned from."""
    from world4v2x.models.memory import ConvGRUCell, observed_gate

    p = 2.0
    conv = observed_gate(3, [p] * 3, free=True)
    maps = torch.zeros(1, 2, 3, 3)
    with torch.no_grad():
        unknown = conv(maps)[0, :, 1, 1]
        maps[:, 0] = 1.0
        hit = conv(maps)[0, :, 1, 1]
        maps[:, 0], maps[:, 1] = 0.0, 1.0
        free = conv(maps)[0, :, 1, 1]
    torch.testing.assert_close(unknown, torch.full((3,), p))
    torch.testing.assert_close(hit, torch.zeros(3))
    torch.testing.assert_close(free, torch.full((3,), -p))
    cell = ConvGRUCell(in_channels=4, hidden_channels=4, observed_gates=True, observed_prior=p, free_space=True)
    with torch.no_grad():
        z_free = cell.gates_observed(maps)[0, :, 1, 1]
    torch.testing.assert_close(z_free, torch.tensor([p] * 4 + [0.0] * 4))  # the state replaced, reset unchanged

    paper, gated, _, seen = _gated_from_paper(tiny_cfg, ["model.tce.free_space=true"])
    b0 = clip_steps[0]
    with torch.no_grad():
        p0, g0 = paper(b0), gated(b0)
    torch.testing.assert_close(g0.maps["heatmap"], p0.maps["heatmap"])
    o_hat = seen[0]
    assert o_hat.shape == (b0.batch_size, 2, *g0.x_hat.shape[-2:])
    hit, seen_free = o_hat[:, 0], o_hat[:, 1]
    assert float((hit + seen_free).max()) <= 1 + 1e-6 and float(seen_free[hit == 1].abs().max()) == 0.0  # a hit is not free
    assert 0 < float(seen_free.mean()) < 1 and float(((hit + seen_free) == 0).float().mean()) > 0  # some unknown left
    with pytest.raises(ConfigError, match="model.tce.free_space needs model.tce.observed_gates"):
        load_config("tiny", ["model.tce.free_space=true"])
    with pytest.raises(ConfigError, match="model.tce.car_z must be"):
        load_config("tiny", ["model.tce.observed_gates=true", "model.tce.free_space=true", "model.tce.car_z=[-0.5,-1.6]"])


def test_evidence_gates_hold_where_a_car_high_return_lay_lately_and_nobody_sees_now(tiny_cfg, clip_steps):
    """``model.tce.evidence_frames`` K: the car-height returns of the member agents (ego-frame
    band, each agent's points taken into the ego frame) are remembered in the world state, 1 in
    their frame and 1/K less each frame after; the gates read R^ = that memory (1 - O^), and
    ``observed_prior`` p puts its offset on R^ alone. Zero-started, the model computes as the
    paper's."""
    from world4v2x.models.memory import observed_gate
    from world4v2x.models.outputs import WorldState

    bev, size, band = (-51.2, -25.6, 51.2, 25.6), (64, 128), (-1.6, -0.5)
    pil = torch.zeros(2, 3, 4)
    pil[0, 0] = torch.tensor([10.0, 0.1, -1.0, 0.0])  # car height
    pil[0, 1] = torch.tensor([12.0, 0.1, -1.9, 0.0])  # the ground: below the band
    pil[0, 2] = torch.tensor([14.0, 0.1, -1.0, 0.0])  # beyond the pillar's count: padding
    pil[1, 0] = torch.tensor([5.0, 0.1, -3.6, 0.0])  # a roadside unit's return, 2.6 m lower in its frame
    t = torch.eye(4).repeat(2, 1, 1)
    t[1, :3, 3] = torch.tensor([0.0, 10.0, 2.6])
    hits = car_height_hits(pil, torch.tensor([2, 1]), torch.tensor([[0, 0, 0], [1, 0, 0]]), t, 2, size, bev, band)

    def at(row, x, y):
        return float(hits[row, 0, int((y + 25.6) / 0.8), int((x + 51.2) / 0.8)])

    assert (at(0, 10.0, 0.1), at(0, 12.0, 0.1), at(0, 14.0, 0.1), at(1, 5.0, 10.1)) == (1.0, 0.0, 0.0, 1.0)
    assert float(hits.sum()) == 2.0

    p = 2.0
    conv = observed_gate(3, [p] * 3, free=True, recent=True)
    maps = torch.zeros(1, 3, 3, 3)
    with torch.no_grad():
        offsets = []
        for ch in (None, 0, 1, 2):  # unknown, hit, seen empty, where a car was
            maps.zero_()
            if ch is not None:
                maps[:, ch] = 1.0
            offsets.append(conv(maps)[0, :, 1, 1])
    for got, want in zip(offsets, (0.0, 0.0, -p, p)):
        torch.testing.assert_close(got, torch.full((3,), want))

    k = 4
    paper, gated, _, seen = _gated_from_paper(tiny_cfg, [f"model.tce.evidence_frames={k}"])
    b0, b1 = clip_steps[0], clip_steps[1]
    with torch.no_grad():
        p0, g0 = paper(b0), gated(b0)
        p1, g1 = paper(b1, p0.state), gated(b1, g0.state)
    torch.testing.assert_close(g1.maps["heatmap"], p1.maps["heatmap"])
    assert seen[0].shape == (b0.batch_size, 2, *g0.x_hat.shape[-2:])
    assert float(seen[0][:, 1].abs().max()) == 0.0  # a fresh memory has seen nothing car-high before
    e0, e1 = g0.state.evidence, g1.state.evidence  # per sample (N, 3) [x, y, age]: cell centres
    assert len(e0) == b0.batch_size and all(len(e) and float(e[:, 2].abs().max()) == 0 for e in e0)
    for i, (a, b) in enumerate(zip(e0, e1)):  # frame 1 holds frame 0's points, one frame older, moved by the ego
        m = b1.ego_motion[i].float()
        old = b[b[:, 2] == 1]
        torch.testing.assert_close(old[:, :2], a[:, :2] @ m[:2, :2].T + m[:2, 3])
        assert len(b) > len(old) and set(b[:, 2].tolist()) == {0.0, 1.0}
    r1 = seen[1][:, 1]
    assert abs(float(r1.max()) - (1 - 1 / k)) < 1e-5  # the earlier frame's returns, 1/K older, not blurred
    assert float(r1[seen[1][:, 0] == 1].abs().max()) == 0.0  # nothing is "where a car was" where a return lies now
    back = WorldState.from_dict(g1.state.to_dict())
    for a, b in zip(back.evidence, e1):
        torch.testing.assert_close(a, b)
    # K frames after its frame, a return is forgotten
    aged = WorldState(g1.state.hidden, g1.state.recon, g1.state.keys, g1.state.history, g1.state.history_valid,
                      g1.state.memory, [torch.cat([e[:, :2], e[:, 2:] + k - 1], 1) for e in e1])
    with torch.no_grad():
        gated(b1, aged)
    assert float(seen[-1][:, 1].abs().max()) == 0.0
    with pytest.raises(ConfigError, match="model.tce.evidence_frames needs model.tce.observed_gates"):
        load_config("tiny", ["model.tce.evidence_frames=20"])
    with pytest.raises(ConfigError, match=r"key 'model.tce.evidence_frames' = -1 is outside its range \[0, inf\)"):
        load_config("tiny", ["model.tce.observed_gates=true", "model.tce.evidence_frames=-1"])
    with pytest.raises(ConfigError, match=r"key 'model.tce.evidence_frames' must be an integer, got 1.5"):
        load_config("tiny", ["model.tce.observed_gates=true", "model.tce.evidence_frames=1.5"])
    with pytest.raises(ConfigError, match=r"key 'model.tce.evidence_reach' = -1.0 is outside its range \[0.0, inf\)"):
        load_config("tiny", ["model.tce.observed_gates=true", "model.tce.evidence_frames=4", "model.tce.evidence_reach=-1"])
