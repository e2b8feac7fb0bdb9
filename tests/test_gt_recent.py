"""Ground truth that remembers (``data.gt: recent``) and the ``urban`` preset built for occlusion.

GT = visible now + occluded_recent (+ the CAVs); the vehicles no member agent hit within
``data.recent_frames`` are don't-care: a detection on one is neither TP nor FP, and in training
their heatmap footprint is neither positive nor negative.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from world4v2x.cli import main
from world4v2x.config import load_config
from world4v2x.data import CoopDataset, collate, prepare_frame
from world4v2x.data.dataset import GT_CLASSES
from world4v2x.engine.checkpoint import save_checkpoint
from world4v2x.engine.evaluate import results_from_predictions
from world4v2x.eval import evaluate
from world4v2x.models import build_model
from world4v2x.models.heads import BEVGrid, CenterPointHead
from world4v2x.models.heads.targets import dont_care_map


def _box(x, y, yaw=0.0):
    return [x, y, 0.0, 4.5, 1.9, 1.5, yaw]


def test_a_detection_on_a_dont_care_box_is_neither_tp_nor_fp():
    gt = np.array([_box(0, 0)])
    dc = np.array([_box(20, 0)])
    on_gt, on_dc, stray = _box(0.1, 0), _box(20.2, 0.1), _box(-30, 5)
    frame = {"pred_boxes": np.array([on_gt, on_dc, stray]), "pred_scores": np.array([0.6, 0.9, 0.5]), "gt_boxes": gt}
    scored = evaluate([frame])  # the standard protocol: the detection on the unseen car is an FP
    ignored = evaluate([{**frame, "dc_boxes": dc}])
    without = evaluate([{"pred_boxes": np.array([on_gt, stray]), "pred_scores": np.array([0.6, 0.5]), "gt_boxes": gt}])
    assert ignored["num_pred"] == 2 and ignored["num_gt"] == 1
    assert ignored["ap"] == without["ap"]
    assert scored["ap"]["0.5"]["global"] < ignored["ap"]["0.5"]["global"] == 1.0


def test_dont_care_never_takes_a_detection_that_overlaps_a_gt_box_more():
    gt = np.array([_box(0, 0)])
    dc = np.array([_box(2.5, 0)])  # an unseen car right behind the GT one
    det = _box(0.6, 0)  # overlaps both, the GT box more
    frame = {"pred_boxes": np.array([det]), "pred_scores": np.array([0.8]), "gt_boxes": gt, "dc_boxes": dc}
    r = evaluate([frame])
    assert r["num_pred"] == 1 and r["ap"]["0.5"]["global"] == 1.0
    far = {"pred_boxes": np.array([_box(23.5, 0)]), "pred_scores": np.array([0.8]), "gt_boxes": gt,
           "dc_boxes": np.array([_box(20, 0)])}  # IoU with the don't-care box below 0.3: an FP as ever
    assert evaluate([far])["num_pred"] == 1


def _samples(root, gt):
    cfg = load_config("urban", [f"data.root={root}", f"data.gt={gt}"])
    ds = CoopDataset(cfg.data, cfg.wild, "test", root=root)
    return cfg, [ds.sample(scn, t, ego, cfg.wild) for scn, t, ego in ds.stream()]


def test_recent_gt_is_all_but_the_unseen_which_become_dont_care(urban):
    _, every = _samples(urban, "all")
    _, recent = _samples(urban, "recent")
    unseen = GT_CLASSES.index("unseen")
    classes = np.concatenate([s.gt_class for s in every])
    for a, r in zip(every, recent):
        keep = a.gt_class != unseen
        np.testing.assert_array_equal(r.gt_boxes, a.gt_boxes[keep])
        np.testing.assert_array_equal(r.gt_class, a.gt_class[keep])
        np.testing.assert_array_equal(r.dc_boxes, a.gt_boxes[~keep])
    # the preset does what it is for: vehicles out of every agent's sight, recently seen or not
    assert (classes == GT_CLASSES.index("occluded_recent")).any() and (classes == unseen).any()


def test_occlusion_age_is_the_frames_since_a_member_agent_last_hit_the_vehicle(urban):
    """``gt_age``: 0 for a box visible now (or a CAV); for an occluded_recent one the frames back
    to the last frame a member agent's LiDAR hit it, checked against the world state by hand."""
    from world4v2x.data.dataset import load_world_state

    cfg, every = _samples(urban, "all")
    ds = CoopDataset(cfg.data, cfg.wild, "test", root=urban)
    scns = {s.name: s for s in ds.scenarios}
    occ, unseen, checked = GT_CLASSES.index("occluded_recent"), GT_CLASSES.index("unseen"), 0
    for s in every:
        assert len(s.gt_age) == len(s.gt_boxes)
        np.testing.assert_array_equal(s.gt_age == 0, ~np.isin(s.gt_class, [occ, unseen]))
        assert (s.gt_age[s.gt_class == unseen] == -1).all()
        scn = scns[s.scenario]
        world = load_world_state(scn)
        members = {str(a.agent_id) for a in s.agents} | {str(a) for a in s.dropped}
        for v, age in zip(s.gt_ids[s.gt_class == occ].tolist(), s.gt_age[s.gt_class == occ].tolist()):
            assert 1 <= age <= cfg.data.recent_frames
            hits = [members & set(world["frames"][scn.stems[s.frame - k]].get(str(v), {}).get("hits", {}))
                    for k in range(0, age + 1)]
            assert hits[age] and not any(hits[:age]), (s.scenario, s.frame, v, age)
            checked += 1
    assert checked > 0


def test_recall_by_age_bins_the_occluded_recent_boxes_and_compare_bootstraps_it():
    """A remembers a hidden car for 2 frames, B for none: recall 100 against 0 in the 1-2 bin,
    0 for both later; ``compare`` reads the age rows, and a result without them (written before
    the ages existed) still compares on the classes."""
    from world4v2x.engine.evaluate import run_figures
    from world4v2x.eval.bootstrap import recall_bootstrap
    from world4v2x.eval.visibility import recall_by_age

    vis, occ = GT_CLASSES.index("visible"), GT_CLASSES.index("occluded_recent")

    def run(memory, ages=True):
        frames = []
        for s in range(4):
            for t in range(8):  # the second car is seen at t = 0 and hidden from t = 1 on
                gt = np.array([_box(0, 0), _box(15, 4)])
                pred = [_box(0.1, 0)] + ([_box(15.1, 4)] if t <= memory else [])
                f = {"pred_boxes": np.array(pred), "pred_scores": np.linspace(0.9, 0.8, len(pred)), "gt_boxes": gt,
                     "gt_ids": np.array([1, 2]), "gt_class": np.array([vis, occ if t else vis]),
                     "scenario": f"s{s}", "frame": t}
                if ages:
                    f["gt_age"] = np.array([0, t])
                frames.append(f)
        return run_figures({"frames": frames, "latency_ms": [1.0] * len(frames), "bytes": [0.0] * len(frames)}, "all")

    a, b = run(2), run(0)
    assert {k: (r["objects"], r["recall@0.5"]) for k, r in a["recall_by_age"].items()} == {
        "1-2": (8, 1.0), "3-5": (12, 0.0), "6-10": (8, 0.0), "11+": (0, None)}
    assert b["recall_by_age"]["1-2"]["recall@0.5"] == 0.0
    assert a["recall_by_visibility"]["occluded_recent"]["objects"] == 28  # the age rows add no object to the classes
    out = recall_bootstrap([(a, b)], n_boot=100)
    assert out["occluded_recent 1-2 frames"]["recall@0.5"]["diff"] == 100.0
    assert out["occluded_recent 3-5 frames"]["recall@0.5"]["diff"] == 0.0 and "occluded_recent 11+ frames" not in out
    old = run(0, ages=False)
    assert "recall_by_age" not in old and recall_by_age([{"gt_age": None}]) is None
    both = recall_bootstrap([(a, old)], n_boot=100)
    assert "occluded_recent" in both and not any(k.startswith("occluded_recent ") for k in both)


def test_urban_writes_the_opv2v_format_with_buses_parked_at_the_kerb(urban):
    scn = next(p for p in (urban / "test").iterdir() if p.is_dir())
    world = json.loads((scn / "world_state.json").read_text())
    ext = [e["extent"] for f in world["frames"].values() for e in f.values()]
    assert max(e[0] for e in ext) > 5.5  # buses (12 m long), the one vehicle class
    agents = [p for p in scn.iterdir() if p.is_dir()]
    assert {p.suffix for p in agents[0].iterdir()} == {".pcd", ".yaml"}  # OPV2V's layout, nothing new


def test_the_heatmap_loss_leaves_a_dont_care_footprint_alone():
    grid = BEVGrid(-25.6, -12.8, 0.8, 0.8, 32, 64)
    head = CenterPointHead(in_channels=8, channels=8)
    maps = {k: torch.zeros(1, c, 32, 64) for k, c in (("heatmap", 1), ("offset", 2), ("z", 1), ("size", 3), ("rot", 2))}
    dc = torch.tensor([[_box(10.0, 0.0)]], dtype=torch.float32)
    ign = dont_care_map(dc[0].numpy(), grid)
    iy, ix = int((0.0 + 12.8) / 0.8), int((10.0 + 25.6) / 0.8)
    assert ign[iy, ix] and ign.sum() < ign.size / 10
    maps["heatmap"][0, 0, iy - 2:iy + 3, ix - 2:ix + 3] = 4.0  # the model believes in the unseen car
    gt, gmask = torch.tensor([[_box(-10.0, 0.0)]]), torch.ones(1, 1, dtype=torch.bool)
    plain = head.get_loss(maps, gt, gmask, grid)["heatmap"]
    spared = head.get_loss(maps, gt, gmask, grid, dc, torch.ones(1, 1, dtype=torch.bool))["heatmap"]
    assert spared < plain
    maps["heatmap"][0, 0, iy - 2:iy + 3, ix - 2:ix + 3] = 0.0
    assert torch.isclose(head.get_loss(maps, gt, gmask, grid, dc, torch.ones(1, 1, dtype=torch.bool))["heatmap"],
                         head.get_loss(maps, gt, gmask, grid)["heatmap"], rtol=0.05)


def test_a_training_batch_carries_the_dont_care_boxes_into_the_loss(urban):
    cfg, recent = _samples(urban, "recent")
    cfg = load_config("tiny", [f"data.root={urban}", "data.gt=recent"])
    frames = [prepare_frame(s, cfg) for s in recent if len(s.dc_boxes)][:2]
    assert frames, "the scenario must have unseen vehicles"
    batch = collate(frames)
    assert batch.dc_boxes is not None and int(batch.dc_mask.sum()) == sum(len(f.dc_boxes) for f in frames)
    model = build_model(cfg).train()
    loss = model.get_loss(model(batch), batch)
    assert torch.isfinite(loss["total"])
    loss["total"].backward()


def test_hidden_weight_weighs_the_occluded_recent_targets_and_nothing_else():
    """``loss.hidden_weight`` w: a target out of sight now (``gt_age`` > 0) counts w times in the
    heatmap's positive term and in the regressions; a visible one and the negatives as before."""
    grid = BEVGrid(-25.6, -12.8, 0.8, 0.8, 32, 64)
    heads = {w: CenterPointHead(in_channels=8, channels=8, loss_weights={
        "heatmap_weight": 1.0, "offset_weight": 1.0, "z_weight": 1.0, "size_weight": 1.0, "rot_weight": 1.0,
        "hidden_weight": w}) for w in (1.0, 4.0)}
    maps = {k: torch.full((1, c, 32, 64), -1.0) for k, c in (("heatmap", 1), ("offset", 2), ("z", 1), ("size", 3), ("rot", 2))}
    gt, gmask = torch.tensor([[_box(-10.0, 0.0), _box(10.0, 4.0)]]), torch.ones(1, 2, dtype=torch.bool)

    def loss(w, age):
        return heads[w].get_loss(maps, gt, gmask, grid, targets=heads[w].assign(gt, gmask, grid, gt_age=age))

    visible, hidden = torch.tensor([[0, 0]]), torch.tensor([[0, 3]])
    base = loss(1.0, hidden)
    for k in ("heatmap", "offset", "size"):
        assert torch.isclose(loss(4.0, visible)[k], base[k])  # nothing hidden: the plain loss
    # the logits are the same at both peaks, so each positive adds the same focal term p0 (and the
    # same regression error r0); with 2 positives the normaliser is 2 either way
    p = torch.sigmoid(torch.tensor(-1.0))
    p0 = -torch.log(p) * (1 - p) ** 2
    assert torch.isclose(loss(4.0, hidden)["heatmap"] - base["heatmap"], 3 * p0 / 2, rtol=1e-4)
    for k in ("offset", "z", "size", "rot"):  # the two boxes' errors e1 (visible) and e2 (hidden): (e1 + 4 e2) / 2
        e = [heads[1.0].get_loss(maps, gt[:, i:i + 1], gmask[:, :1], grid)[k] for i in (0, 1)]
        assert torch.isclose(loss(4.0, hidden)[k], (e[0] + 4 * e[1]) / 2, rtol=1e-4)
    with pytest.raises(ValueError, match="occlusion ages"):
        heads[4.0].assign(gt, gmask, grid)


def test_a_training_batch_carries_the_occlusion_ages_to_the_hidden_weight(urban):
    from world4v2x.config import ConfigError

    cfg = load_config("tiny", [f"data.root={urban}", "data.gt=recent", "loss.hidden_weight=4"])
    _, recent = _samples(urban, "recent")
    frames = [prepare_frame(s, cfg) for s in recent if (s.gt_age > 0).any()][:2]
    assert frames, "the fixture must have occluded_recent vehicles"
    batch = collate(frames)
    for i, f in enumerate(frames):
        np.testing.assert_array_equal(batch.gt_age[i, :len(f.gt_age)].numpy(), f.gt_age)
    model = build_model(cfg).train()
    out = model(batch)
    plain = build_model(load_config("tiny", [f"data.root={urban}", "data.gt=recent"])).train()
    plain.load_state_dict(model.state_dict())
    assert model.get_loss(out, batch)["heatmap"] > plain.get_loss(out, batch)["heatmap"]
    with pytest.raises(ConfigError, match="hidden_weight"):
        load_config("tiny", [f"data.root={urban}", "loss.hidden_weight=4"])


def test_eval_gt_recent_states_it_and_saved_predictions_keep_the_dont_care(urban, tmp_path, capsys):
    cfg = load_config("tiny", [f"data.root={urban}"])
    ck = save_checkpoint(tmp_path / "m.pt", model=build_model(cfg), cfg=cfg)
    out = tmp_path / "ev"
    assert main(["-q", "eval", str(ck), "--data", str(urban), "--gt", "recent", "--setting", "sync", "--out", str(out),
                 "--save-predictions", "data.eval_range=[-50,-25,-3,50,25,1]", "data.recent_frames=7"]) == 0
    res = json.loads((out / "results.json").read_text())["sync"]
    assert res["ground_truth"] == "recent" and res["recent_frames"] == 7  # the window is part of the GT
    assert res["dont_care"]["boxes"] > 0
    assert "occluded_recent" in res["recall_by_visibility"]
    assert "Ground truth that remembers" in (out / "results.md").read_text()
    assert sum(r["objects"] for r in res["recall_by_age"].values()) == res["recall_by_visibility"]["occluded_recent"]["objects"]
    assert "frames out of sight" in (out / "results.md").read_text()
    again = results_from_predictions(out / "predictions" / "sync")
    assert again["ap"] == res["ap"] and again["num_pred"] == res["num_pred"]
    assert again["recall_by_age"] == res["recall_by_age"]  # the ages travel with the saved predictions


def test_compare_bootstraps_recall_by_visibility_class():
    """A remembers the occluded car of every scenario, B does not: recall of occluded_recent
    differs by 100 points in every replicate; of the visible cars, which both find, by 0."""
    from world4v2x.engine.evaluate import run_figures
    from world4v2x.eval.bootstrap import recall_bootstrap

    vis, occ = GT_CLASSES.index("visible"), GT_CLASSES.index("occluded_recent")

    def run(remembers):
        frames = []
        for s in range(5):
            for t in range(3):
                gt = np.array([_box(0, 0), _box(15, 4)])
                pred = [_box(0.1, 0)] + ([_box(15.1, 4)] if remembers else [])
                frames.append({"pred_boxes": np.array(pred), "pred_scores": np.linspace(0.9, 0.8, len(pred)),
                               "gt_boxes": gt, "gt_ids": np.array([1, 2]), "gt_class": np.array([vis, occ]),
                               "scenario": f"s{s}", "frame": t})
        return run_figures({"frames": frames, "latency_ms": [1.0] * len(frames), "bytes": [0.0] * len(frames)}, "all")

    out = recall_bootstrap([(run(True), run(False))], n_boot=200)
    o = out["occluded_recent"]["recall@0.7"]
    assert out["occluded_recent"]["objects"] == 15 and o["diff"] == 100.0 and o["low"] == o["high"] == 100.0
    v = out["visible"]["recall@0.5"]
    assert v["diff"] == 0.0 and v["excludes_zero"] is False
    assert "unseen" not in out and out["scenarios"] == 5


def test_the_longest_disappearance_is_found_and_animated_with_the_maps(urban, tmp_path):
    """The main job's moving Fig. 6: the run of frames in which a vehicle, seen just before, is
    in range but hit by no member agent, checked frame by frame against ``data.gt: all``."""
    import dataclasses
    from pathlib import Path

    from world4v2x.data.stats import longest_disappearance
    from world4v2x.engine.animate import animate_disappearance

    cfg = load_config("tiny", [f"data.root={urban}"])
    where = longest_disappearance(cfg)
    assert where is not None and where["frames"] >= 1
    sync = dataclasses.replace(cfg.wild, setting="sync")
    ds = CoopDataset(dataclasses.replace(cfg.data, gt="all"), sync, "test")
    scn = ds.find_scenario(where["scenario"])
    ego = ds.test_ego(scn)

    def cls(t):
        s = ds.sample(scn, t, ego, sync)
        c = dict(zip(s.gt_ids.tolist(), s.gt_class.tolist())).get(where["vehicle"])
        return None if c is None else GT_CLASSES[c]

    first, n = where["first_frame"], where["frames"]
    assert cls(first - 1) == "visible"
    assert all(cls(t) in ("occluded_recent", "unseen") for t in range(first, first + n))
    if first + n < len(scn):
        assert (cls(first + n) == "visible") == where["seen_again"]
    ck = save_checkpoint(tmp_path / "m.pt", model=build_model(cfg), cfg=cfg)
    occ = animate_disappearance(ck, urban, tmp_path / "occ.gif", max_frames=3, progress=False)
    assert occ["scenario"] == where["scenario"] and Path(occ["file"]).stat().st_size > 5000
    # drawn from 10 frames before the vehicle disappears, capped at 3 frames here
    assert occ["drawn"] == [max(0, first - 10), max(0, first - 10) + 3]


def test_gt_within_memory_makes_what_the_clips_memory_never_saw_dont_care(urban):
    """``train.gt_within_memory``: in a training clip, an occluded_recent vehicle last hit before
    the first frame the model's memory took in (the burn-in's first frame, or frame 0) becomes a
    don't-care box; the rest of the ground truth is untouched. A model without memory keeps only
    what the current frame shows."""
    from world4v2x.config import ConfigError
    from world4v2x.data import ClipDataset

    over = [f"data.root={urban}", "data.gt=recent", "data.clip_stride=1", "data.clip_length=2", "train.burn_in_frames=2"]
    plain_cfg = load_config("urban", over)
    cfg = load_config("urban", over + ["train.gt_within_memory=true"])
    base = CoopDataset(cfg.data, cfg.wild, "test", root=urban)
    plain = ClipDataset(base, plain_cfg, burn_in=2)
    within, blind = ClipDataset(base, cfg, burn_in=2), ClipDataset(base, cfg, burn_in=0, memory=False)
    occ = GT_CLASSES.index("occluded_recent")
    moved = kept_old = 0
    for i, (scn, start) in enumerate(plain.items):
        last_of_scenario = i + 1 == len(plain.items) or plain.items[i + 1][0] != scn
        if i % 4 and not last_of_scenario:  # every fourth clip and each scenario's last (where occlusions pile up)
            continue
        first = max(start - 2, 0)
        for a, b in zip(plain[i], within[i]):
            t = a.frame
            late = a.gt_age > t - first
            assert not (late & (a.gt_class != occ)).any()  # only occluded_recent vehicles can be late
            np.testing.assert_array_equal(b.gt_boxes, a.gt_boxes[~late])
            np.testing.assert_array_equal(b.dc_boxes, np.concatenate([a.dc_boxes.reshape(-1, 7), a.gt_boxes[late]]))
            moved += int(late.sum())
            kept_old += int(((a.gt_class == occ) & ~late).sum())
        last = blind[i][-1]
        assert not (last.gt_class == occ).any()  # frame-wise: nothing occluded stays a target
    assert moved > 0 and kept_old > 0  # the fixture has both kinds, so the rule is exercised
    with pytest.raises(ConfigError, match="gt_within_memory"):
        load_config("tiny", [f"data.root={urban}", "train.gt_within_memory=true"])
