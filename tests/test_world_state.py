"""The simulator's world state, --gt all with recall by visibility, and the robustness sweeps."""

import dataclasses
import json
import shutil

import numpy as np
import pytest

from world4v2x.config import load_config
from world4v2x.data import CoopDataset, StreamDataset
from world4v2x.data.dataset import GT_CLASSES, DatasetError, load_world_state


def _cfg(root, *extra):
    return load_config("tiny", [f"data.root={root}", *extra])


def test_world_state_round_trip(tiny_data):
    ds = CoopDataset(_cfg(tiny_data).data, _cfg(tiny_data).wild, "train")
    for scn in ds.scenarios:
        world = load_world_state(scn)
        assert world is not None and set(world["agents"]) == set(scn.agents)
        for t, stem in enumerate(scn.stems):
            frame = world["frames"][stem]
            for a in scn.agents:
                listed = ds._meta(scn, a, t)["vehicles"]
                for v in listed:  # every vehicle an agent's yaml lists, the world state has, with its hits
                    assert frame[str(v)]["hits"].get(str(a), 0) > 0
                    assert frame[str(v)]["location"] == pytest.approx(listed[v]["location"])
            cavs = {int(v) for v, e in frame.items() if e["cav"]}
            assert cavs == {a for a in scn.agents if a >= 0}  # CAVs are in the world, never in `vehicles`


def _all_and_visible(tiny_data, split="test", setting="sync"):
    out = []
    cv, ca = _cfg(tiny_data), _cfg(tiny_data, "data.gt=all")
    vis = CoopDataset(cv.data, dataclasses.replace(cv.wild, setting=setting), split)
    al = CoopDataset(ca.data, dataclasses.replace(ca.wild, setting=setting), split)
    for scn in vis.scenarios:
        ego = vis.test_ego(scn)
        for t in range(len(scn)):
            out.append((vis.sample(scn, t, ego), al.sample(scn, t, ego)))
    return out


def test_all_gt_contains_the_visible_gt_and_more(tiny_data):
    cav = 0
    for split in ("train", "test"):
        for v, a in _all_and_visible(tiny_data, split):
            cls = dict(zip(a.gt_ids.tolist(), a.gt_class.tolist()))
            visible_ids = {i for i, c in cls.items() if c == GT_CLASSES.index("visible")}
            assert visible_ids == set(v.gt_ids.tolist())  # the "visible" class is exactly today's protocol
            assert v.ego_id not in cls  # the ego itself is never ground truth
            j = {i: k for k, i in enumerate(a.gt_ids.tolist())}
            for k, i in enumerate(v.gt_ids.tolist()):
                np.testing.assert_allclose(a.gt_boxes[j[i]], v.gt_boxes[k], atol=1e-9)
            cav += sum(c == GT_CLASSES.index("cav") for c in cls.values())
    assert cav > 0  # the other CAVs are ground truth in `all`, never in `visible`


def test_hidden_cars_are_in_all_but_not_in_visible(tiny_data, tmp_path):
    """A car 12 m ahead of the ego that the ego's LiDAR hits in frames 0-1 and nobody hits after
    (as behind a building: the ray caster gives such a car no return, tests/test_sim.py), and a
    parked car nobody ever hits: in `all` as occluded_recent / unseen, never in `visible`."""
    root = tmp_path / "d"
    shutil.copytree(tiny_data / "test", root / "test")
    cfg = _cfg(root, "data.gt=all")
    ds = CoopDataset(cfg.data, cfg.wild, "test")
    scn = ds.scenarios[0]
    ego = ds.test_ego(scn)
    path = scn.path / "world_state.json"
    doc = json.loads(path.read_text())
    for t, stem in enumerate(scn.stems):
        p = ds._meta(scn, ego, t)["lidar_pose"]
        yaw = np.radians(p[4])
        car = {"location": [p[0] + 12 * np.cos(yaw), p[1] + 12 * np.sin(yaw), 0.0], "center": [0, 0, 0.75],
               "angle": [0, p[4], 0], "extent": [2.2, 1.0, 0.75], "speed": 20.0, "cav": False,
               "hits": {str(ego): 30} if t < 2 else {}}
        parked = dict(car, location=[p[0] - 15 * np.cos(yaw), p[1] - 15 * np.sin(yaw), 0.0], hits={})
        doc["frames"][stem]["99998"] = car
        doc["frames"][stem]["99999"] = parked
    path.write_text(json.dumps(doc))
    ds = CoopDataset(cfg.data, cfg.wild, "test")  # the world state is read when the split is opened
    vis = CoopDataset(_cfg(root).data, cfg.wild, "test")
    for t in range(len(scn)):
        s = ds.sample(scn, t, ego)
        cls = dict(zip(s.gt_ids.tolist(), s.gt_class.tolist()))
        assert GT_CLASSES[cls[99999]] == "unseen"
        assert GT_CLASSES[cls[99998]] == ("visible" if t < 2 else "occluded_recent")
        assert not {99998, 99999} & set(vis.sample(scn, t, ego).gt_ids.tolist())
    short = CoopDataset(_cfg(root, "data.gt=all", "data.recent_frames=1").data, cfg.wild, "test")
    s = short.sample(scn, 3, ego)  # last hit at frame 1: two frames ago, beyond a 1-frame memory
    assert GT_CLASSES[dict(zip(s.gt_ids.tolist(), s.gt_class.tolist()))[99998]] == "unseen"


def test_recall_classes_partition_the_all_gt(tiny_data, tmp_path):
    from world4v2x.engine.checkpoint import save_checkpoint
    from world4v2x.engine.evaluate import evaluate_checkpoint
    from world4v2x.models import build_model

    cfg = _cfg(tiny_data)
    save_checkpoint(tmp_path / "m.pt", model=build_model(cfg), cfg=cfg, step=1)
    res = evaluate_checkpoint(tmp_path / "m.pt", tiny_data, "test", ("async",), ["data.gt=all", "post.score_threshold=0.0"],
                              out_dir=tmp_path / "e", progress=False)["async"]
    rv = res["recall_by_visibility"]
    assert set(rv) == set(GT_CLASSES) and sum(r["objects"] for r in rv.values()) == res["num_gt"]
    assert sum(r["num_gt"] for r in res["ap_by_distance"].values()) == res["num_gt"]
    assert res["ground_truth"] == "all"
    assert "recall@0.7" in (tmp_path / "e" / "results.md").read_text() or "| visible |" in (tmp_path / "e" / "results.md").read_text()


def test_all_gt_needs_the_world_state(tiny_data, tmp_path):
    root = tmp_path / "real_like"
    shutil.copytree(tiny_data / "test", root / "test")
    for f in (root / "test").glob("*/world_state.json"):
        f.unlink()
    cfg = _cfg(root, "data.gt=all")
    # refused when the split is opened, before any frame is read
    with pytest.raises(DatasetError, match="only data.gt=visible"):
        CoopDataset(cfg.data, cfg.wild, "test")
    CoopDataset(_cfg(root).data, cfg.wild, "test")  # the standard GT needs no world state
    bad = tmp_path / "bad"
    shutil.copytree(tiny_data / "test", bad / "test")
    wf = next((bad / "test").glob("*/world_state.json"))
    wf.write_text(json.dumps({"format": "something-else"}))
    with pytest.raises(DatasetError, match="world-state"):
        CoopDataset(_cfg(bad, "data.gt=all").data, cfg.wild, "test")


def test_sweep_reproduces_the_async_evaluation_at_its_default_level(tiny_data, tmp_path):
    from world4v2x.engine.checkpoint import save_checkpoint
    from world4v2x.engine.evaluate import evaluate_checkpoint
    from world4v2x.engine.inference import load_trained
    from world4v2x.engine.sweep import SWEEPS, plot_sweep, sweep, wild_at
    from world4v2x.models import build_model

    cfg = _cfg(tiny_data, "post.score_threshold=0.0")
    save_checkpoint(tmp_path / "m.pt", model=build_model(cfg), cfg=cfg, step=1)
    ref = evaluate_checkpoint(tmp_path / "m.pt", tiny_data, "test", ("async",), out_dir=tmp_path / "e", progress=False)["async"]
    model, c, _ = load_trained(tmp_path / "m.pt", data_root=str(tiny_data))
    for kind, default in (("delay", 200.0), ("loss", 0.0), ("noise", 0.2)):
        res = sweep({"m": (model, c, "m.pt")}, tiny_data, kind, levels=(default,), progress=False)
        assert res["m"][0]["ap"] == ref["ap"], kind
    assert wild_at(c.wild, "delay", 400.0).delay_frames == 4 and wild_at(c.wild, "delay", 0.0).delay_frames == 0
    assert len(SWEEPS["loss"][0]) == 4
    res = sweep({"m": (model, c, "m.pt")}, tiny_data, "loss", levels=(0.0, 1.0), progress=False)
    plot_sweep(res, "loss", tmp_path / "s.png")
    assert (tmp_path / "s.png").stat().st_size > 5000


def test_sweep_saves_each_points_predictions_for_compare(tiny_data, tmp_path):
    """``sweep --save-predictions``: every point is an evaluation folder that ``compare`` reads, with
    the point's AP; a second run into the folder is refused, and two curves of one name too."""
    from world4v2x.cli import main
    from world4v2x.engine.checkpoint import save_checkpoint
    from world4v2x.engine.evaluate import ResultsExistError, read_results
    from world4v2x.engine.sweep import run_sweep_cli
    from world4v2x.models import build_model

    cfg = _cfg(tiny_data, "post.score_threshold=0.0")
    ck = save_checkpoint(tmp_path / "m.pt", model=build_model(cfg), cfg=cfg, step=1)
    out = tmp_path / "sw"
    res = run_sweep_cli([str(ck)], tiny_data, "loss", out=out, progress=False, max_frames=6, save_predictions=True)
    for p in res["m"]:
        again = read_results(out / f"m_loss{p['level']:g}")["async"]
        assert again["ap"] == p["ap"] and again["setting"]["message_loss"] == p["level"]
    assert main(["-q", "compare", str(out / "m_loss0"), str(out / "m_loss0.5")]) == 0
    with pytest.raises(ResultsExistError):
        run_sweep_cli([str(ck)], tiny_data, "loss", out=out, progress=False, max_frames=6, save_predictions=True)
    (tmp_path / "b").mkdir()
    twin = save_checkpoint(tmp_path / "b" / "m.pt", model=build_model(cfg), cfg=cfg, step=1)
    with pytest.raises(ValueError, match="two checkpoints are named 'm'"):
        run_sweep_cli([str(ck), str(twin)], tiny_data, "loss", out=tmp_path / "sw2", progress=False, max_frames=6)


def test_kept_runs_serve_visibility_sweeps_and_bandwidth_exactly(tiny_data, tmp_path):
    """The main job's reuse: the async run relabelled against every vehicle, and served (whole or
    its first frames) to the sweeps' default level and the bandwidth curve's own level, gives what
    streaming again gives; any other key is streamed."""
    from world4v2x.engine.bandwidth import bandwidth_curve
    from world4v2x.engine.checkpoint import save_checkpoint
    from world4v2x.engine.inference import load_trained
    from world4v2x.engine.evaluate import StreamCache, relabel, results_dict, run_stream, wild_for
    from world4v2x.engine.sweep import sweep
    from world4v2x.models import build_model

    cfg = _cfg(tiny_data, "post.score_threshold=0.0")
    ck = tmp_path / "m.pt"
    save_checkpoint(ck, model=build_model(cfg), cfg=cfg, step=1)
    model, c, _ = load_trained(ck, data_root=str(tiny_data))
    w = wild_for(c, "async")
    run = run_stream(model, c, "test", w, progress=False)
    n = len(run["frames"])
    assert n > 4 and any(len(f["pred_boxes"]) for f in run["frames"])
    cache = StreamCache()
    cache.put(ck, model, c, "test", w, run)

    def strip(r):
        return {k: v for k, v in r.items() if k not in ("latency_ms_per_frame", "loader_stats")}

    # visibility: the same detections against data.gt=all, equal to streaming the gt=all config
    c_all = dataclasses.replace(c, data=dataclasses.replace(c.data, gt="all"))
    fresh = run_stream(model, c_all, "test", w, progress=False)
    mine = relabel(run, c_all, w, "test")
    assert sum(len(f["gt_boxes"]) for f in mine["frames"]) > sum(len(f["gt_boxes"]) for f in run["frames"])
    for a, b in zip(mine["frames"], fresh["frames"]):
        assert a.keys() == b.keys() and all(np.array_equal(a[k], b[k]) for k in a if a[k] is not None)
    assert strip(results_dict(mine, c_all, w, "test", {})) == strip(results_dict(fresh, c_all, w, "test", {}))
    assert "recall_by_visibility" in results_dict(mine, c_all, w, "test", {})
    with pytest.raises(ValueError, match="not the stream's"):
        relabel({**run, "frames": run["frames"][1:]}, c_all, w, "test")

    # sweeps: the default level (the async setting) is served, whole and as its first frames
    for frames in (0, n // 2):
        plain = sweep({"m": (model, c, ck)}, tiny_data, "delay", levels=(200.0, 0.0), progress=False, max_frames=frames)
        hits = cache.hits
        kept = sweep({"m": (model, c, ck)}, tiny_data, "delay", levels=(200.0, 0.0), progress=False, max_frames=frames,
                     cache=cache)
        assert cache.hits == hits + 1 and kept == plain
    # bandwidth: the checkpoint's own knob value is its evaluated configuration
    assert c.model.comm.type == "dense" and c.model.som.enabled and c.model.comm.threshold == 0.0
    plain = bandwidth_curve({"m": ck}, tiny_data, levels={"dense": (0.0, 0.9)}, progress=False, max_frames=n // 2)
    hits = cache.hits
    assert bandwidth_curve({"m": ck}, tiny_data, levels={"dense": (0.0, 0.9)}, progress=False, max_frames=n // 2,
                           cache=cache) == plain and cache.hits == hits + 1

    # other keys are not served: another setting, configuration, checkpoint, split, or more frames than kept
    assert cache.get(ck, model, c, "test", wild_for(c, "sync")) is None
    assert cache.get(ck, model, c_all, "test", w) is None
    assert cache.get(tmp_path / "other.pt", model, c, "test", w) is None
    assert cache.get(ck, model, c, "validate", w) is None
    assert cache.get(ck, model, c, "test", w, root=tmp_path) is None
    short = StreamCache()
    short.put(ck, model, c, "test", w, run_stream(model, c, "test", w, progress=False, max_frames=2), max_frames=2)
    assert short.get(ck, model, c, "test", w) is None and short.get(ck, model, c, "test", w, max_frames=3) is None
    assert [f["frame"] for f in short.get(ck, model, c, "test", w, max_frames=1)["frames"]] == [run["frames"][0]["frame"]]


def test_stats_counts_the_visibility_classes_and_points_per_box(tiny_data, tmp_path, capsys):
    """`world4v2x stats`: the classes partition the in-range vehicles (CAVs apart), the standard GT
    count equals the evaluation's, and every standard GT box holds at least one point (the
    protocol lists only vehicles some member agent's LiDAR hits)."""
    from world4v2x.cli import main
    from world4v2x.data.stats import split_stats

    cfg = _cfg(tiny_data)
    s = split_stats(cfg, "test")
    assert s["vehicles_in_range"] == s["visible"] + s["occluded_recent"] + s["unseen"] and s["world_state"]
    assert sum(s["occluded_recent_by_age"].values()) == s["occluded_recent"] and "1-2" in s["occluded_recent_by_age"]
    ds = CoopDataset(cfg.data, cfg.wild, "test")
    n_gt = sum(len(ds.sample(scn, t, ego).gt_boxes) for scn, t, ego in ds.stream())
    assert s["gt_boxes"] == n_gt and s["frames"] == sum(len(x) for x in ds.scenarios)
    assert s["points_per_gt_box"]["min"] >= 1
    out = tmp_path / "stats.json"
    assert main(["-q", "stats", str(tiny_data), "--config", "tiny", "--json", str(out)]) == 0
    doc = json.loads(out.read_text())
    assert set(doc) == {"train", "validate", "test"} and doc["test"]["vehicles_in_range"] == s["vehicles_in_range"]
    printed = capsys.readouterr().out
    assert "occluded_recent" in printed and "1-2 frames" in printed
    assert main(["-q", "stats", str(tiny_data), "--config", "tiny", "--json", str(out)]) == 2  # not replaced
    # without --config: the config named like the preset that wrote the data (tiny), its window stated
    from world4v2x.data.stats import preset_config

    assert preset_config(tiny_data) == "tiny" and preset_config(tmp_path / "nothing") == "demo"
    assert main(["-q", "stats", str(tiny_data), "--json", str(out), "--force"]) == 0
    assert json.loads(out.read_text())["test"]["recent_frames"] == cfg.data.recent_frames
    assert f"the last {cfg.data.recent_frames} frames" in capsys.readouterr().out
    # real data (no world state): the classes are not measured, the rest is
    root = tmp_path / "real"
    shutil.copytree(tiny_data / "test", root / "test")
    for f in (root / "test").glob("*/world_state.json"):
        f.unlink()
    r = split_stats(_cfg(root), "test")
    assert r["vehicles_in_range"] is None and r["gt_boxes"] == n_gt
