"""What an evaluation gives to take away: OpenCOOD's eval.yaml, every frame's boxes as .npz with
an index (read back by the API, by compare and by table), and a scenario as an animation."""

from __future__ import annotations

import json

import numpy as np
import pytest
import yaml

from world4v2x.cli import main
from world4v2x.config import load_config
from world4v2x.engine.checkpoint import save_checkpoint
from world4v2x.eval.predictions import FORMAT, PredictionsError, load_predictions
from world4v2x.models import build_model


@pytest.fixture(scope="module")
def evaluated(tiny_data, tmp_path_factory):
    """A tiny model evaluated in both settings with its predictions saved (first 12 frames)."""
    import torch

    torch.manual_seed(0)
    tmp = tmp_path_factory.mktemp("pred")
    cfg = load_config("tiny", [f"data.root={tiny_data}"])
    ck = save_checkpoint(tmp / "m.pt", model=build_model(cfg), cfg=cfg)
    ev = tmp / "ev"
    assert main(["-q", "eval", str(ck), "--data", str(tiny_data), "--out", str(ev), "--max-frames", "12",
                 "--save-predictions", "post.score_threshold=0.05"]) == 0
    return ck, ev


def test_eval_writes_opencood_eval_yaml_in_both_orders(evaluated):
    _, ev = evaluated
    res = json.loads((ev / "results.json").read_text())
    for name, setting, order in (("eval.yaml", "sync", "local"), ("eval_global_sort.yaml", "sync", "global"),
                                 ("eval_async.yaml", "async", "local"), ("eval_async_global_sort.yaml", "async", "global")):
        doc = yaml.safe_load((ev / name).read_text())
        assert set(doc) == {"ap30", "ap_50", "ap_70", "mpre_50", "mrec_50", "mpre_70", "mrec_70"}
        ap = res[setting]["ap"]
        assert doc["ap30"] == pytest.approx(ap["0.3"][order], abs=1e-12)
        assert doc["ap_50"] == pytest.approx(ap["0.5"][order], abs=1e-12)
        assert doc["ap_70"] == pytest.approx(ap["0.7"][order], abs=1e-12)
        # the curve OpenCOOD integrates: padded recall 0 .. 1, precision non-increasing
        mrec, mpre = np.asarray(doc["mrec_50"]), np.asarray(doc["mpre_50"])
        assert mrec[0] == 0 and mrec[-1] == 1 and len(mrec) == len(mpre) == res[setting]["num_pred"] + 2
        assert (np.diff(mpre) <= 1e-12).all()
        idx = np.nonzero(mrec[1:] != mrec[:-1])[0] + 1
        assert np.sum((mrec[idx] - mrec[idx - 1]) * mpre[idx]) == pytest.approx(doc["ap_50"], abs=1e-12)


def test_saved_predictions_hold_every_frame_and_recompute_the_same_figures(evaluated, tiny_data):
    from world4v2x.engine.evaluate import results_from_predictions

    _, ev = evaluated
    res = json.loads((ev / "results.json").read_text())
    for setting in ("sync", "async"):
        index = json.loads((ev / "predictions" / setting / "index.json").read_text())
        assert index["format"] == FORMAT and index["setting"] == setting and "x y z dx dy dz yaw" in index["box_layout"]
        pred = load_predictions(ev / "predictions" / setting)
        frames = pred["frames"]
        assert len(frames) == res[setting]["frames"] > 0
        assert sum(len(f["pred_scores"]) for f in frames) == res[setting]["num_pred"]
        assert sum(len(f["gt_boxes"]) for f in frames) == res[setting]["num_gt"]
        f0 = frames[0]
        assert f0["pred_boxes"].shape[1] == 7 and f0["agent_ids"][0] == f0["ego_id"] and len(f0["stem"]) == 6
        assert (tiny_data / "test" / f0["scenario"] / str(f0["ego_id"]) / f"{f0['stem']}.pcd").is_file()
        again = results_from_predictions(ev / "predictions" / setting)
        for thr, v in res[setting]["ap"].items():
            for order in ("local", "global"):
                assert again["ap"][thr][order] == pytest.approx(v[order], abs=1e-6), (setting, thr, order)
        assert again["communication"] == pytest.approx(res[setting]["communication"])
        assert again["stability"]["flip_rate"] == pytest.approx(res[setting]["stability"]["flip_rate"])
        assert again["ground_truth"] == res[setting]["ground_truth"] and again["model"] == res[setting]["model"]
        # the ghost rate (the simulator's world state): in results.json, and again from the saved world boxes
        g = res[setting]["ghosts"]
        assert g["frames"] == res[setting]["frames"] and g["score_threshold"] == 0.05 and g["ghosts"] <= res[setting]["num_pred"]
        assert again["ghosts"] == g and sorted(g["per_scenario"]) == sorted(res[setting]["per_scenario"])
        assert index["has_world_state"] and f0["world_boxes"].shape[1] == 7 and f0["ego_pose"].shape == (4, 4)


def test_compare_and_table_work_from_saved_predictions(evaluated, capsys):
    _, ev = evaluated
    capsys.readouterr()
    assert main(["-q", "compare", str(ev / "predictions"), str(ev), "--n-boot", "50"]) == 0
    out = capsys.readouterr().out
    assert "| 0.7 | global |" in out and "+0.00 | [+0.00, +0.00] | no |" in out
    assert "| ghosts per frame (lower is better) |" in out
    assert main(["-q", "table", f"saved={ev / 'predictions'}", f"json={ev}", "--ref", "json"]) == 0
    assert "| saved | +0.00 [+0.00, +0.00]" in capsys.readouterr().out


def test_compare_reads_gzipped_results_as_kept_in_results_folder(evaluated, tmp_path, capsys):
    import gzip
    import shutil

    _, ev = evaluated
    kept = tmp_path / "kept"
    kept.mkdir()
    with open(ev / "results.json", "rb") as src, gzip.open(kept / "results.json.gz", "wb") as dst:
        shutil.copyfileobj(src, dst)
    capsys.readouterr()
    # the folder (results.json.gz inside) and the file itself, against the plain results.json
    for path in (kept, kept / "results.json.gz"):
        assert main(["-q", "compare", str(path), str(ev), "--n-boot", "50"]) == 0
        assert "+0.00 | [+0.00, +0.00] | no |" in capsys.readouterr().out
    (kept / "results.json.gz").write_bytes(gzip.compress(b'{"sync": ')[:-4])  # cut short
    assert main(["-q", "compare", str(kept), str(ev)]) == 2
    err = capsys.readouterr().err
    assert "results.json.gz" in err and "cannot read results" in err and err.count("\n") == 1


def test_damaged_predictions_are_one_line_errors(evaluated, tmp_path, capsys):
    import shutil

    _, ev = evaluated
    bad = tmp_path / "predictions"
    shutil.copytree(ev / "predictions", bad)
    first = sorted((bad / "sync").glob("*.npz"))[0]
    first.write_bytes(b"junk")
    with pytest.raises(PredictionsError, match=first.name):
        load_predictions(bad / "sync")
    (bad / "async" / "index.json").write_text(json.dumps({"format": "other"}))
    with pytest.raises(PredictionsError, match="not a world4v2x predictions index"):
        load_predictions(bad / "async")
    assert main(["-q", "compare", str(bad / "sync"), str(ev)]) == 2
    err = capsys.readouterr().err
    assert first.name in err and err.count("\n") == 1


def test_animate_a_scenario_from_the_model_and_from_saved_predictions(evaluated, tiny_data, tmp_path, capsys):
    from PIL import Image

    ck, ev = evaluated
    gif = tmp_path / "a.gif"
    assert main(["-q", "animate", str(ck), "--data", str(tiny_data), "--out", str(gif), "--max-frames", "3", "--maps",
                 "data.gt=all"]) == 0
    with Image.open(gif) as im:
        assert im.n_frames == 3 and im.size[0] > im.size[1]
    gif2 = tmp_path / "b.gif"
    assert main(["-q", "animate", str(ev), "--data", str(tiny_data), "--out", str(gif2), "--setting", "sync",
                 "--max-frames", "2"]) == 0
    with Image.open(gif2) as im:
        assert im.n_frames == 2
    capsys.readouterr()
    assert main(["-q", "animate", str(ck), "--data", str(tiny_data), "--out", str(tmp_path / "c.avi")]) == 2
    err = capsys.readouterr().err
    assert "c.avi" in err and ".gif or .mp4" in err and err.count("\n") == 1 and not (tmp_path / "c.avi").exists()
    assert main(["-q", "animate", str(ck), "--data", str(tiny_data), "--out", str(gif), "--scenario", "nope"]) == 2
    assert "no scenario 'nope'" in capsys.readouterr().err


def test_animate_from_a_frame_streams_the_frames_before_it(evaluated, tiny_data, tmp_path, capsys):
    """--from-frame draws a window of the scenario, and the model still streams it from the start: the
    window's first image is the full animation's image of that frame (memory and gate carried)."""
    from PIL import Image, ImageChops

    ck, ev = evaluated
    full, part = tmp_path / "full.gif", tmp_path / "part.gif"
    common = ["--data", str(tiny_data), "--maps", "data.gt=all"]
    assert main(["-q", "animate", str(ck), "--out", str(full), "--max-frames", "3", *common]) == 0
    assert main(["-q", "animate", str(ck), "--out", str(part), "--max-frames", "3", "--from-frame", "2", *common]) == 0
    with Image.open(full) as a, Image.open(part) as b:
        assert a.n_frames == 3 and b.n_frames == 1
        a.seek(2)
        assert ImageChops.difference(a.convert("RGB"), b.convert("RGB")).getbbox() is None
        a.seek(1)
        assert ImageChops.difference(a.convert("RGB"), b.convert("RGB")).getbbox() is not None
    pred = tmp_path / "pred.gif"
    assert main(["-q", "animate", str(ev), "--data", str(tiny_data), "--out", str(pred), "--setting", "sync",
                 "--max-frames", "3", "--from-frame", "1"]) == 0
    with Image.open(pred) as im:
        assert im.n_frames == 2
    capsys.readouterr()
    assert main(["-q", "animate", str(ck), "--data", str(tiny_data), "--out", str(part), "--max-frames", "2",
                 "--from-frame", "2"]) == 2
    assert "--from-frame 2: expected 0 <= it < --max-frames (2)" in capsys.readouterr().err


def test_predictions_saved_without_the_world_state_read_it_from_their_dataset(evaluated, tmp_path):
    """Predictions written before the ghost rate existed: the world state comes from the dataset
    their context names while it is there, and there is no ghost rate once it is gone."""
    import shutil

    from world4v2x.engine.evaluate import results_from_predictions

    _, ev = evaluated
    res = json.loads((ev / "results.json").read_text())["async"]
    old = tmp_path / "async"
    shutil.copytree(ev / "predictions" / "async", old)
    index = json.loads((old / "index.json").read_text())
    index.pop("has_world_state")
    for entry in index["scenarios"].values():
        with np.load(old / entry["file"]) as z:
            arrays = {k: z[k] for k in z.files if k not in ("world_boxes", "world_offsets", "ego_pose")}
        np.savez_compressed(old / entry["file"], **arrays)
    (old / "index.json").write_text(json.dumps(index))
    assert "world_boxes" not in load_predictions(old)["frames"][0]
    again = results_from_predictions(old)["ghosts"]
    assert again["per_scenario"] == res["ghosts"]["per_scenario"]
    index["context"]["results"]["dataset"] = str(tmp_path / "gone")
    (old / "index.json").write_text(json.dumps(index))
    assert "ghosts" not in results_from_predictions(old)


def test_make_figures_adds_a_separate_bandwidth_run_to_the_job_curves(tmp_path):
    """scripts/make_figures.py --bandwidth DIR: the curves of a `bandwidth` run join the main job's
    in bandwidth.png; a row both hold must have the same curve in both."""
    import importlib.util
    from pathlib import Path

    spec = importlib.util.spec_from_file_location("make_figures", Path(__file__).parents[1] / "scripts" / "make_figures.py")
    mf = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mf)

    def curve(ap07):
        return {"knob": "model.comm.threshold", "points": [
            {"level": lv, "mb_per_frame": mb, "log2_bytes": 0.0, "ap": {"0.7": {"global": ap07 - lv / 10, "local": 0.0}}}
            for lv, mb in ((0.0, 3.0), (0.5, 1.0))]}

    job, extra, out = tmp_path / "job", tmp_path / "bw", tmp_path / "img"
    for d in (job, extra, out):
        d.mkdir()
    (job / "results.json").write_text(json.dumps({"bandwidth": {"world4v2x": curve(0.7)}}))
    (extra / "bandwidth.json").write_text(json.dumps({"split": "test", "setting": "async",
                                                      "results": {"w_cost": curve(0.75), "world4v2x": curve(0.7)}}))
    import world4v2x.engine.bandwidth as bw

    seen, orig = {}, bw.plot_bandwidth
    bw.plot_bandwidth = lambda res, path: (seen.update(res), orig(res, path))  # what is drawn
    try:
        assert mf.job_figures(job, out, [extra]) == ["bandwidth.png"]
    finally:
        bw.plot_bandwidth = orig
    assert sorted(seen) == ["w_cost", "world4v2x"] and (out / "bandwidth.png").stat().st_size > 0
    (extra / "bandwidth.json").write_text(json.dumps({"results": {"world4v2x": curve(0.6)}}))
    with pytest.raises(SystemExit, match="differ from the same row's"):
        mf.job_figures(job, out, [extra])
    (extra / "bandwidth.json").write_text("{}")
    with pytest.raises(SystemExit, match="not the bandwidth.json"):
        mf.job_figures(job, out, [extra])


def test_framewise_confirm_drops_unconfirmed_current_boxes_and_keeps_memory_only_ones(tmp_path):
    """scripts/framewise_confirm.py: a box of the gated run that the one-frame gate also kept (a
    return behind it now) stays only where the frame-wise run reports a box within the radius; a
    box only the window's gate kept (the memory's) stays as it is; the result reads back as
    predictions, with what was combined in its context."""
    import importlib.util
    from pathlib import Path

    from world4v2x.eval.predictions import load_predictions, save_predictions

    spec = importlib.util.spec_from_file_location("framewise_confirm", Path(__file__).parents[1] / "scripts" / "framewise_confirm.py")
    fc = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(fc)

    def box(x, y):
        return [x, y, 0.0, 4.0, 1.8, 1.5, 0.0]

    confirmed, unconfirmed, memory = box(10, 0), box(20, 5), box(-15, 3)
    ctx = {"results": {"model": {"name": "m"}, "setting": {"setting": "async"}}}

    def write(name, boxes, scores):
        frames = [{"scenario": "s", "frame": 0, "ego_id": 1, "agent_ids": [1], "pred_boxes": np.array(boxes, float).reshape(-1, 7),
                   "pred_scores": np.array(scores, float), "gt_boxes": np.array([confirmed]), "gt_ids": np.array([7]),
                   "gt_class": None}]
        save_predictions({"frames": frames, "bytes": [0.0], "latency_ms": [1.0]}, tmp_path / name / "predictions", "async",
                         ctx, {"s": ["000068"]})

    write("gated", [confirmed, unconfirmed, memory], [0.9, 0.8, 0.7])
    write("current", [confirmed, unconfirmed], [0.9, 0.8])
    write("framewise", [box(10.5, 0.5), box(23, 5)], [0.6, 0.9])  # 0.7 m from one, 3 m from the other
    import sys

    argv = sys.argv
    sys.argv = ["framewise_confirm.py", *(str(tmp_path / n) for n in ("gated", "current", "framewise")),
                "--out", str(tmp_path / "out"), "--radius", "2"]
    try:
        assert fc.main() == 0
    finally:
        sys.argv = argv
    got = load_predictions(tmp_path / "out" / "predictions" / "async")
    np.testing.assert_allclose(got["frames"][0]["pred_boxes"], [confirmed, memory])
    np.testing.assert_allclose(got["frames"][0]["pred_scores"], [0.9, 0.7], rtol=1e-6)
    assert got["context"]["results"]["model"]["framewise_confirm"]["radius"] == 2.0
    # the frame-wise box must be reported at --min-score: above its score, the confirmed box goes too
    frames, counts = fc.combine(*(load_predictions(tmp_path / n / "predictions" / "async") for n in ("gated", "current", "framewise")),
                                radius=2.0, min_score=0.65)
    np.testing.assert_allclose(frames[0]["pred_boxes"], [memory])
    assert counts == {"boxes": 3, "current": 2, "current_kept": 0, "memory_only": 1}


def test_ghosts_where_labels_each_ghost_by_the_ground_under_it(urban):
    """scripts/ghosts_where.py: a detection inside a regenerated building is a building ghost, one on an
    empty stretch of road a road ghost, one on a vehicle no ghost at all; a frame without a world
    state is refused by name."""
    import importlib.util
    from pathlib import Path

    from world4v2x.sim.simulate import town_of
    from world4v2x.sim.town import ground_class

    spec = importlib.util.spec_from_file_location("ghosts_where", Path(__file__).parents[1] / "scripts" / "ghosts_where.py")
    gw = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(gw)
    scn = sorted(p for p in (urban / "test").iterdir() if p.is_dir())[0]
    town, layout = town_of(scn)
    car = np.array([[5.0, town.main_y(5.0), 0.0, 4.0, 1.8, 1.5, 0.0]])
    xs = np.arange(-80.0, 80.0, 0.5)
    road = [x for x in xs if ground_class(town, layout, [[x, town.main_y(x)]])[0] == "road" and abs(x - 5.0) > 8][0]
    b = town.buildings[0]
    boxes = np.array([[b[0], b[1], 0, 4, 1.8, 1.5, 0], [road, town.main_y(road), 0, 4, 1.8, 1.5, 0], car[0]])
    frame = {"scenario": scn.name, "frame": 0, "pred_boxes": boxes, "pred_scores": np.array([0.5, 0.4, 0.9]),
             "world_boxes": car, "ego_pose": np.eye(4)}
    res = gw.label_frames([frame], urban, "test", 0.2)
    assert {k: (v["ghosts"], v["other"]) for k, v in res.items()} == {
        "road": (1, 1), "kerb": (0, 0), "building": (1, 0), "off-street": (0, 0)}
    np.testing.assert_allclose(res["building"]["frames"][0]["pred_boxes"], boxes[:1])
    with pytest.raises(ValueError, match="no world state"):
        gw.label_frames([{**frame, "world_boxes": None}], urban, "test", 0.2)


def test_make_figures_compacts_the_occlusion_animation(tmp_path):
    """scripts/make_figures.py's compact_gif: cropped to what the frames draw, every second frame shown
    twice as long, the width asked for, the drawn colours kept (one palette, no dithering)."""
    import importlib.util
    from pathlib import Path

    from PIL import Image

    spec = importlib.util.spec_from_file_location("make_figures", Path(__file__).parents[1] / "scripts" / "make_figures.py")
    mf = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mf)
    frames = []
    for k in range(4):
        im = Image.new("RGB", (400, 200), (255, 255, 255))
        im.paste((0, 160, 0), (100 + 10 * k, 50, 140 + 10 * k, 90))
        im.paste((200, 0, 0), (250, 120, 300, 150))
        frames.append(im)
    frames[0].save(tmp_path / "a.gif", save_all=True, append_images=frames[1:], duration=100, loop=0)
    assert mf.compact_gif(tmp_path / "a.gif", tmp_path / "b.gif", width=100) == 2
    with Image.open(tmp_path / "b.gif") as im:
        assert im.n_frames == 2 and im.info["duration"] == 200 and im.width == 100
        assert 40 <= im.height <= 60  # the drawn box (about 200 x 100 px with the margin), not the 400 x 200 canvas
        colours = np.array([c for _, c in im.convert("RGB").getcolors(10000)])
    for c in ((0, 160, 0), (200, 0, 0), (255, 255, 255)):
        assert np.abs(colours - c).max(axis=1).min() <= 12, c


def test_memory_probe_reads_the_maps_at_each_vehicle_by_class_age_and_motion(tiny_data, tmp_path):
    """scripts/memory_probe.py: the maps at every in-range vehicle's cell, grouped by class,
    motion and occlusion age, and at empty ground; a model without memory is refused by name."""
    import importlib.util
    from pathlib import Path

    import torch

    from world4v2x.config import load_config
    from world4v2x.engine.checkpoint import save_checkpoint
    from world4v2x.models import build_model

    spec = importlib.util.spec_from_file_location("memory_probe", Path(__file__).parents[1] / "scripts" / "memory_probe.py")
    mp = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mp)
    torch.manual_seed(0)
    cfg = load_config("tiny", [f"data.root={tiny_data}", "model.som.measured=true"])
    ck = save_checkpoint(tmp_path / "w.pt", model=build_model(cfg), cfg=cfg)
    res = mp.probe(ck, tiny_data, "test", scenarios=["0"])
    assert res["empty ground"]["n"] > 0 and any(k.startswith("visible ") for k in res)
    for k, v in res.items():
        assert v["n"] > 0 and 0 <= v["heat"] <= 1 and 0 <= v["M^"] <= 1 and 0 < v["g"] < 1, k
        assert min(v["|h|"], v["|X^|"], v["|F|"], v["|H|"]) >= 0, k
        assert ("recall@0.5" in v) == (k != "empty ground") and 0 <= v.get("recall@0.5", 0) <= 1, k
    # the cell of (x, y): x along the columns, y along the rows, from the grid's lower corner;
    # the heatmap is the best of the 3 x 3 cells around it
    maps = {k: np.zeros((4, 8)) for k in mp.MAPS}
    maps["M^"][1, 6] = 0.5
    maps["heat"][2, 5] = 0.9
    want = [0.9] + [0.5 if k == "M^" else 0.0 for k in mp.MAPS[1:]]
    assert mp.cell_values(maps, [-8.0, -4.0, -3.0, 8.0, 4.0, 1.0], 5.0, -1.5) == want
    assert mp.cell_values(maps, [-8.0, -4.0, -3.0, 8.0, 4.0, 1.0], 8.5, 0.0) is None
    assert "O^" not in res["empty ground"]
    # with model.tce.observed_gates the gate read is the one the frame used (an observability
    # bias that opens it fully shows), and O^ is read beside it
    og = load_config("tiny", [f"data.root={tiny_data}", "model.tce.observed_gates=true"])
    net = build_model(og)
    torch.nn.init.constant_(net.tce.phi.gate_observed.bias, 30.0)
    res = mp.probe(save_checkpoint(tmp_path / "og.pt", model=net, cfg=og), tiny_data, "test", scenarios=["0"])
    assert all(v["g"] > 0.999 and 0 <= v["O^"] <= 1 for v in res.values())
    assert any(v["O^"] == 1 for v in res.values())
    m3 = load_config("tiny", [f"data.root={tiny_data}", "model.tce.enabled=false", "model.cdr.enabled=false"])
    ck3 = save_checkpoint(tmp_path / "m3.pt", model=build_model(m3), cfg=m3)
    with pytest.raises(ValueError, match="without memory"):
        mp.probe(ck3, tiny_data, "test", scenarios=["0"])


def test_warp_blur_measures_what_repeated_warps_keep_of_a_car(urban, capsys):
    """scripts/warp_blur.py: an ego at rest (identity motions) or moving by whole cells keeps the
    car exactly; half-cell steps blur it from the second warp on (the first is the exact one),
    more with every warp; on data it prints the table."""
    import importlib.util
    from pathlib import Path

    spec = importlib.util.spec_from_file_location("warp_blur", Path(__file__).parents[1] / "scripts" / "warp_blur.py")
    wb = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(wb)
    rng, after = (-25.6, -12.8, 25.6, 12.8), (1, 2, 5)
    still = wb.kept([np.eye(4)] * 5, rng, 0.8, after, places=((4.0, 2.0),), stride=1)
    whole, half = np.eye(4), np.eye(4)
    whole[0, 3], half[0, 3] = -1.6, -0.4  # the ego drives 2 cells, half a cell along x
    steps = wb.kept([whole] * 5, rng, 0.8, after, places=((4.0, 2.0),), stride=1)
    blurred = wb.kept([half] * 5, rng, 0.8, after, places=((4.0, 2.0),), stride=1)
    for k in after:
        assert np.allclose(still[k], 1.0) and np.allclose(steps[k], 1.0, atol=1e-5)
    footprint = [np.mean([v[0] for v in blurred[k]]) for k in after]
    assert footprint[0] == pytest.approx(1.0) and 1.0 > footprint[1] > footprint[2] > 0.5  # one warp is the exact one
    assert wb.main(["--data", str(urban), "--scenarios", "1"]) == 0
    assert "| 10 |" in capsys.readouterr().out


def test_coasting_holds_a_confirmed_track_at_its_predicted_place_in_the_world_frame():
    """scripts/coast.py: a car detected in frames 0-3, missed in 4-6, found again in 7, the ego
    driving 1 m per frame and the car 1.5 m: the coasted box of each missed frame lies where the car
    is, its score decays per missed frame; a track seen once is not coasted; after --frames missed
    frames a track is gone; the boxes of the input frames are untouched."""
    import importlib.util
    from pathlib import Path

    spec = importlib.util.spec_from_file_location("coast", Path(__file__).parents[1] / "scripts" / "coast.py")
    co = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(co)
    frames = []
    for t in range(8):
        pose = np.eye(4)
        pose[0, 3] = 1.0 * t  # ego LiDAR to world
        car = [10.0 + 1.5 * t - t, 3.0, 0.0, 4.5, 1.9, 1.5, 0.0]  # ego frame: world x 10 + 1.5 t
        boxes = [car] if t not in (4, 5, 6) else []
        if t == 0:
            boxes.append([-20.0, -5.0, 0.0, 4.5, 1.9, 1.5, 0.0])  # seen once
        frames.append({"scenario": "s", "frame": t, "ego_pose": pose, "pred_boxes": np.array(boxes).reshape(-1, 7),
                       "pred_scores": np.array([0.8, 0.6][:len(boxes)])})
    out = co.coast_frames(frames, frames_kept=20, decay=0.9)
    assert [f["coasted"] for f in out] == [0, 0, 0, 0, 1, 1, 1, 0]
    for t in (4, 5, 6):
        np.testing.assert_allclose(out[t]["pred_boxes"][-1][:2], [10.0 + 0.5 * t, 3.0], atol=1e-6)
        assert out[t]["pred_scores"][-1] == pytest.approx(0.8 * 0.9 ** (t - 3))
    assert len(frames[4]["pred_boxes"]) == 0  # the input is not changed
    short = co.coast_frames(frames, frames_kept=2)
    assert [f["coasted"] for f in short] == [0, 0, 0, 0, 1, 1, 0, 0]  # gone after 2 missed frames: not re-found either
    assert len(short[7]["pred_boxes"]) == 1
    with pytest.raises(ValueError, match="no ego_pose"):
        co.coast_frames([{**frames[0], "ego_pose": None}])


def test_memory_ceiling_holds_or_moves_the_last_seen_box_of_each_hidden_car(urban, tmp_path):
    """scripts/memory_ceiling.py: every occluded_recent vehicle-frame of the split (the count of
    ``stats``) gets the box where it was last seen, held or moved on at constant velocity; a
    parked car is found by both; when every vehicle of the world state moves 1 m per frame along
    x, constant velocity finds all of them and holding none that is 3 or more frames out of sight."""
    import importlib.util
    import json
    import shutil
    from pathlib import Path

    from world4v2x.config import load_config
    from world4v2x.data.stats import dataset_stats

    spec = importlib.util.spec_from_file_location("memory_ceiling", Path(__file__).parents[1] / "scripts" / "memory_ceiling.py")
    mc = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mc)
    res = mc.ceiling(urban)
    want = dataset_stats(load_config("urban", [f"data.root={urban}"]), ["test"])["test"]["occluded_recent"]
    assert res["objects"] == want > 0
    g = res["groups"]
    for group in mc.GROUPS:
        assert g[group]["all ages"]["n"] == sum(r["n"] for lab, r in g[group].items() if lab != "all ages")
    assert g["parked"]["all ages"]["n"] + g["moving"]["all ages"]["n"] == res["objects"]
    if g["parked"]["all ages"]["n"]:
        assert g["parked"]["all ages"]["hold recall@0.5"] == 1.0
    # every vehicle moving at 1 m per frame (36 km/h) along world x; who hit whom is unchanged
    moved = tmp_path / "moved"
    shutil.copytree(urban, moved)
    for path in (moved / "test").glob("*/world_state.json"):
        doc = json.loads(path.read_text())
        for k, stem in enumerate(sorted(doc["frames"])):
            for e in doc["frames"][stem].values():
                e["location"][0] += 1.0 * k
                e["speed"] = 36.0
        path.write_text(json.dumps(doc))
    res = mc.ceiling(moved)
    g = res["groups"]
    assert res["objects"] > 0 and g["moving"]["all ages"]["n"] == res["objects"]
    assert g["all"]["all ages"]["constant velocity recall@0.7"] == 1.0
    old = [row for lab, row in g["all"].items() if lab in ("3-5", "6-10", "11+") and row["n"]]
    assert old and all(row["hold recall@0.5"] == 0.0 for row in old)  # 3 m or more off a 4-6 m car
    assert "| moving | all ages |" in mc.table(res)


def test_memory_ceiling_asks_what_the_runs_own_detections_could_keep(monkeypatch):
    """memory_ceiling.own_memory on saved predictions: a parked car seen in frames 0-3 (found in
    1-2, missed in 3, the frame of its last hit), hidden in 4-6 and found again only in 4; the ego
    drives 1 m per frame, so the run's box of frame 2 held in the world frame still matches it."""
    import importlib.util
    from pathlib import Path

    spec = importlib.util.spec_from_file_location("memory_ceiling", Path(__file__).parents[1] / "scripts" / "memory_ceiling.py")
    mc = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mc)
    vis, occ = 0, 1
    frames = []
    for t in range(7):
        pose = np.eye(4)
        pose[0, 3] = 1.0 * t
        car = np.array([[10.0 - t, 3.0, 0.0, 4.5, 1.9, 1.5, 0.0]])
        found = t in (1, 2, 4)
        frames.append({"scenario": "s", "frame": t, "ego_pose": pose, "gt_boxes": car, "gt_ids": np.array([7]),
                       "gt_class": np.array([vis if t < 4 else occ]), "gt_age": np.array([0 if t < 4 else t - 3]),
                       "pred_boxes": car + [[0.2, 0, 0, 0, 0, 0, 0]] if found else np.zeros((0, 7)),
                       "pred_scores": np.array([0.9]) if found else np.zeros(0)})
    monkeypatch.setattr(mc, "load_predictions", lambda p: {"frames": frames})
    res = mc.own_memory("run")
    short, mid = res["rows"]["1-2"], res["rows"]["3-5"]
    assert res["objects"] == 3 and short["n"] == 2 and mid["n"] == 1
    assert short["found then"] == 0.0 and short["found before"] == 1.0 and short["found now"] == 0.5
    assert short["found now if found before"] == 0.5 and short["own box held recall@0.5"] == 1.0
    assert mid["found now"] == 0.0 and mid["own box held recall@0.5"] == 1.0
    assert mc.own_memory("run", window=0)["rows"]["all ages"]["found before"] == 0.0  # frame 3 alone: missed
    assert "| 1-2 | 2 | 0.0 % | 100.0 % | 50.0 % | 50.0 % | 100.0 % |" in mc.own_table(res)
