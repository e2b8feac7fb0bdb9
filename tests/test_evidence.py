"""The evidence gate (``post.evidence_frames``): a detection needs a car-height return of a member
agent on or near its footprint within the window; the window moves with the ego."""

import json
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from world4v2x.config import ConfigError, load_config
from world4v2x.eval.evidence import EvidenceGate


def _shift(x=0.0, y=0.0, z=0.0):
    t = np.eye(4)
    t[:3, 3] = (x, y, z)
    return t


def _batch(agent_points, to_ego, motion=None, start=False, scenario="s", ego=1):
    """One sample; agent_points: per agent (N, 3) in its own frame; to_ego: per agent 4x4."""
    t = max(1, max(len(p) for p in agent_points))
    pillars, coords, counts = [], [], []
    for j, p in enumerate(agent_points):
        for q in np.asarray(p, np.float32).reshape(-1, 3):  # one point per pillar
            pil = np.zeros((t, 4), np.float32)
            pil[0, :3] = q
            pillars.append(pil)
            coords.append((j, 0, 0))
            counts.append(1)
    n = len(agent_points)
    pair = np.tile(np.eye(4), (1, n, n, 1, 1))
    for j, m in enumerate(to_ego):
        pair[0, j, 0] = m
    return SimpleNamespace(
        pillars=torch.tensor(np.array(pillars).reshape(-1, t, 4)), pillar_coords=torch.tensor(np.array(coords).reshape(-1, 3)),
        pillar_counts=torch.tensor(np.array(counts, np.int64)), record_len=torch.tensor([n]),
        pairwise_t=torch.tensor(pair, dtype=torch.float32),
        ego_motion=torch.tensor((motion if motion is not None else np.eye(4))[None], dtype=torch.float32),
        scenario_start=torch.tensor([start]), scenario=[scenario], ego_id=[ego])


def _box(x, y, size=0.4):
    return np.array([[x, y, -1.0, size, size, 1.5, 0.0]])


def _gate(frames=2, dilation=0.8):
    return EvidenceGate(load_config("demo", [f"post.evidence_frames={frames}", f"post.evidence_dilation={dilation}"]))


def test_a_detection_is_kept_only_near_a_car_height_return_of_a_member_agent():
    gate = _gate()
    # (coordinates clear of the edges of the demo grid's 0.8 m cells) the ego sees a ground return
    # only; agent 2 (20 m ahead) a car-height return at (10.2, 5) in the ego frame; a roadside
    # unit 2.6 m higher one at (-19.8, 8.2)
    ego = [[0.2, -5.0, -1.9]]
    cav = [[-9.8, 5.0, -1.0]]
    rsu = [[0.2, 8.2, -3.6]]
    gate.observe(_batch([ego, cav, rsu], [np.eye(4), _shift(20.0), _shift(-20.0, 0.0, 2.6)], start=True))
    assert gate.message_bytes(0) == 2 * gate.bytes_per_message()  # the two senders' grids
    assert gate.keep(0, _box(10.2, 5.0))[0] and gate.keep(0, _box(-19.8, 8.2))[0]
    assert not gate.keep(0, _box(0.2, -5.0))[0]  # the ground is no evidence
    assert gate.keep(0, _box(10.8, 5.0))[0]  # within the dilation (0.8 m: one cell)
    assert not gate.keep(0, _box(12.6, 5.0))[0]  # beyond it
    # a long box whose footprint reaches the return keeps it although its centre is 2 m away
    assert gate.keep(0, np.array([[12.2, 5.0, -1.0, 4.5, 1.8, 1.5, 0.0]]))[0]
    assert gate.keep(0, np.zeros((0, 7))).shape == (0,)


def test_the_window_moves_with_the_ego_and_forgets_after_its_frames_or_at_a_scenario_start():
    gate = _gate(frames=2)
    gate.observe(_batch([[[10.2, 5.0, -1.0]]], [np.eye(4)], start=True))
    # the ego drove 2 m forward: what was at x = 10.2 is now at x = 8.2 (T(ego t-1 -> ego t))
    gate.observe(_batch([np.zeros((0, 3))], [np.eye(4)], motion=_shift(-2.0)))
    assert gate.keep(0, _box(8.2, 5.0))[0] and not gate.keep(0, _box(10.2, 5.0))[0]
    gate.observe(_batch([np.zeros((0, 3))], [np.eye(4)], motion=_shift(-2.0)))
    assert not gate.keep(0, _box(6.2, 5.0))[0]  # two frames without it: out of the window
    longer = _gate(frames=3)
    for k, pts in enumerate([[[10.2, 5.0, -1.0]], np.zeros((0, 3)), np.zeros((0, 3))]):
        longer.observe(_batch([pts], [np.eye(4)], motion=_shift(-2.0), start=k == 0))
    assert longer.keep(0, _box(6.2, 5.0))[0]
    longer.observe(_batch([np.zeros((0, 3))], [np.eye(4)], start=True))
    assert not longer.keep(0, _box(6.2, 5.0))[0]  # a new scenario starts with no evidence


def test_the_gate_is_off_by_default_and_its_settings_are_checked():
    off = EvidenceGate(load_config("demo"))
    assert not off.enabled and off.bytes_per_message() == 0
    off.observe(None)  # nothing is read when off
    assert off.keep(0, _box(30.2, 0.2)).all() and off.message_bytes(0) == 0
    on = _gate()
    assert on.bytes_per_message() == 128 * 64 // 8  # one bit per 0.8 m pillar cell of the demo grid
    with pytest.raises(ConfigError, match="post.evidence_z"):
        load_config("demo", ["post.evidence_z=[-0.5,-1.6]"])
    with pytest.raises(ConfigError, match="post.evidence_frames"):
        load_config("demo", ["post.evidence_frames=-1"])


def test_eval_with_the_gate_drops_detections_and_counts_the_occupancy_grids(tiny_data, tmp_path):
    from world4v2x.cli import main
    from world4v2x.engine.checkpoint import save_checkpoint
    from world4v2x.models import build_model

    cfg = load_config("tiny", [f"data.root={tiny_data}"])
    torch.manual_seed(0)
    ck = save_checkpoint(tmp_path / "m.pt", model=build_model(cfg), cfg=cfg)
    res = {}  # an untrained model: its boxes lie anywhere, most with nothing under them
    for name, extra in (("plain", []), ("gated", ["post.evidence_frames=1", "post.evidence_dilation=0"])):
        assert main(["-q", "eval", str(ck), "--data", str(tiny_data), "--setting", "sync", "--out",
                     str(tmp_path / name), "post.score_threshold=0.01"] + extra) == 0
        res[name] = json.loads((tmp_path / name / "results.json").read_text())["sync"]
    assert 0 < res["gated"]["num_pred"] < res["plain"]["num_pred"]
    assert res["gated"]["post"]["evidence_frames"] == 1 and res["plain"]["post"]["evidence_frames"] == 0  # stated
    grid = EvidenceGate(load_config("tiny", ["post.evidence_frames=1"])).bytes_per_message()
    mb = {k: r["communication"]["mean_mb_per_frame"] for k, r in res.items()}
    assert mb["gated"] > mb["plain"] and (mb["gated"] - mb["plain"]) * 2**20 <= 4 * grid + 1e-6


def test_footprint_samples_turn_with_the_box_and_cover_its_inner_80_percent():
    from world4v2x.eval.evidence import footprint_points, grid_index
    x, y = footprint_points(np.array([[10.0, -3.0, 0.0, 4.0, 2.0, 1.5, np.pi / 2]]))
    assert x.shape == y.shape == (1, 45)
    # turned by 90 degrees: the length (4 m, 80 % = 3.2 m) lies along y, the width along x
    np.testing.assert_allclose([y.min(), y.max(), x.min(), x.max()], [-4.6, -1.4, 9.2, 10.8], atol=1e-9)
    ix, iy, ok = grid_index(np.array([-0.1, 0.1, 3.9, 4.1]), np.array([0.5, 0.5, 0.5, 0.5]), (0.0, 0.0), (1.0, 1.0), (2, 4))
    assert ix.tolist() == [-1, 0, 3, 4] and ok.tolist() == [False, True, True, False]


def test_evidence_memory_clears_the_memory_where_the_gate_finds_nothing(tiny_data):
    from world4v2x.data import CoopDataset, StreamDataset, collate
    from world4v2x.engine.inference import boxes_from_output, forget_unobserved
    from world4v2x.models import build_model

    with pytest.raises(ConfigError, match="post.evidence_memory"):
        load_config("tiny", ["post.evidence_memory=true"])
    cfg = load_config("tiny", [f"data.root={tiny_data}", "post.evidence_frames=2", "post.evidence_memory=true"])
    torch.manual_seed(0)
    net = build_model(cfg).eval()
    net.reset()
    stream = StreamDataset(CoopDataset(cfg.data, cfg.wild, "test", root=tiny_data), cfg, cfg.wild, max_frames=2)
    gate = EvidenceGate(cfg)
    with torch.no_grad():
        for k in range(2):
            batch = collate([stream[k]])
            out = net.step(batch)
            before = [h.clone() for h in out.state.hidden] + [out.state.recon.clone()]
            boxes_from_output(out, net, cfg, gate, batch)
    after = list(net._state.hidden) + [net._state.recon]
    h, w = after[0].shape[-2:]
    ev = torch.from_numpy(gate.evidence_map(0))[None, None].float()
    keep = torch.nn.functional.adaptive_max_pool2d(ev, (h, w))[0, 0].bool()
    assert 0 < int(keep.sum()) < keep.numel()  # some cells with evidence, some without
    for b, a in zip(before, after):
        assert (a[..., ~keep] == 0).all()  # forgotten where nothing was seen
        assert torch.equal(a[..., keep], b[..., keep]) and (b[..., ~keep] != 0).any()  # kept elsewhere
    # a frame-wise model has no memory to clear; a backend that hides its memory is refused
    frame_wise = build_model(load_config("tiny", [f"data.root={tiny_data}", "model.tce.enabled=false",
                                                  "model.cdr.enabled=false"])).eval()
    with torch.no_grad():
        frame_wise.step(collate([stream[0]]))
    assert forget_unobserved(frame_wise, gate) == 0
    with pytest.raises(ValueError, match="torch backend"):
        forget_unobserved(SimpleNamespace(stateful=True), gate)


def test_the_gate_tells_the_current_frame_from_its_window():
    gate = _gate(frames=3)
    gate.observe(_batch([[[10.2, 5.0, -1.0]]], [np.eye(4)], start=True))
    assert gate.keep(0, _box(10.2, 5.0), now=True)[0]
    gate.observe(_batch([[[-9.8, 5.0, -1.0]]], [np.eye(4)]))
    # the first return is the window's only: evidence, but not of the current frame
    assert gate.keep(0, _box(10.2, 5.0))[0] and not gate.keep(0, _box(10.2, 5.0), now=True)[0]
    assert gate.keep(0, _box(-9.8, 5.0), now=True)[0]


def test_peak_within_reads_the_highest_cell_within_the_radius():
    from world4v2x.eval.evidence import peak_within
    from world4v2x.models.heads import BEVGrid

    grid = BEVGrid(0.0, 0.0, 1.0, 1.0, 10, 10)
    prob = np.zeros((10, 10))
    prob[5, 7] = 0.9  # the cell whose centre is (7.5, 5.5)
    prob[0, 0] = 0.3
    got = peak_within(prob, grid, np.array([[7.5, 7.4], [7.5, 7.6], [0.1, 0.1], [-5.0, -5.0]]), 2.0)
    np.testing.assert_allclose(got, [0.9, 0.0, 0.3, 0.0])  # 1.9 m away, 2.1 m away, own cell, off the map
    np.testing.assert_allclose(peak_within(prob, grid, np.array([[7.9, 5.1]]), 0.0), [0.9])  # radius 0: its own cell
    assert peak_within(prob, grid, np.zeros((0, 2)), 2.0).shape == (0,)


def _scripted_output(boxes, logits):
    """A stand-in network and output for ``boxes_from_output``: every frame decodes ``boxes``
    (score 0.9 each) and carries the current-frame heatmap ``logits`` (H, W) on the demo grid."""
    from world4v2x.models.heads import BEVGrid

    cfg = load_config("demo")
    r, (cx, cy), (h, w) = cfg.data.lidar_range, cfg.bev_cell, cfg.bev_shape
    b = torch.tensor(np.concatenate(boxes), dtype=torch.float32)
    net = SimpleNamespace(decode=lambda out: [(b, torch.full((len(b),), 0.9))], grid=BEVGrid(r[0], r[1], cx, cy, h, w))
    return net, SimpleNamespace(current=torch.as_tensor(logits, dtype=torch.float32)[None, None])


def test_confirmation_drops_the_current_boxes_the_current_heatmap_does_not_hold():
    from world4v2x.engine.inference import boxes_from_output

    cfg = load_config("demo", ["model.head.current=true", "post.evidence_frames=3", "post.confirm_score=0.5",
                               "post.evidence_dilation=0.8"])
    car = lambda x, y: np.array([[x, y, -1.0, 4.0, 1.8, 1.5, 0.0]])  # noqa: E731
    boxes = [car(10.2, 5.0), car(-9.8, 5.0), car(30.2, -10.0)]
    h, w = cfg.bev_shape
    low = np.full((h, w), -6.0)
    net, out = _scripted_output(boxes, low)
    gate = EvidenceGate(cfg)
    # frame 1: returns at both first boxes; frame 2: at the first only. The third box never has one
    boxes_from_output(out, net, cfg, gate, _batch([[[10.2, 5.0, -1.0], [-9.8, 5.0, -1.0]]], [np.eye(4)], start=True))
    kept, _ = boxes_from_output(out, net, cfg, gate, _batch([[[10.2, 5.0, -1.0]]], [np.eye(4)]))[0]
    # the current box is not confirmed by the low heatmap; the memory's box (no return now) stays
    np.testing.assert_allclose(kept[:, :2], [[-9.8, 5.0]], atol=1e-5)
    # the current heatmap high near the first box (1.2 m from its centre, inside the radius): kept too
    high = low.copy()
    g = net.grid
    high[int((5.0 - g.ymin) / g.cell_y), int((11.4 - g.xmin) / g.cell_x)] = 6.0
    net, out = _scripted_output(boxes, high)
    kept, _ = boxes_from_output(out, net, cfg, gate, _batch([[[10.2, 5.0, -1.0]]], [np.eye(4)]))[0]
    assert sorted(kept[:, 0].round(1).tolist()) == [-9.8, 10.2]
    # the settings are checked, and a model without the heatmap is a clear error
    for bad in (["post.evidence_frames=3", "post.confirm_score=0.5"], ["model.head.current=true", "post.confirm_score=0.5"]):
        with pytest.raises(ConfigError, match="post.confirm_score"):
            load_config("demo", bad)
    with pytest.raises(ConfigError, match="post.confirm_radius"):
        load_config("demo", ["post.confirm_radius=0"])
    with pytest.raises(ValueError, match="no current-frame heatmap"):
        boxes_from_output(SimpleNamespace(current=None), net, cfg, gate, _batch([np.zeros((0, 3))], [np.eye(4)]))
    with pytest.raises(ValueError, match="enabled gate"):
        boxes_from_output(out, net, cfg, None, _batch([np.zeros((0, 3))], [np.eye(4)]))
