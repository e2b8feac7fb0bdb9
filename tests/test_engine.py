import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from world4v2x.config import load_config
from world4v2x.engine.checkpoint import CheckpointError, load_checkpoint, load_model_state, save_checkpoint
from world4v2x.engine.train import burn_in_frames, get_lr, make_optimizer, train, train_step
from world4v2x.models import build_model

REPO = Path(__file__).resolve().parents[1]


def _cfg(root, *extra):
    return load_config("tiny", [f"data.root={root}", "train.max_steps=4", "train.warmup_steps=1", *extra])


def test_lr_schedule():
    c = load_config("demo", ["train.warmup_steps=10", "train.lr=0.001"])
    assert get_lr(0, 100, c) == pytest.approx(1e-4) and get_lr(9, 100, c) == pytest.approx(1e-3)
    assert get_lr(10, 100, c) == pytest.approx(1e-3) and get_lr(100, 100, c) == pytest.approx(5e-5)


def _two_halves_equal_one_run(cfg, tmp_path) -> dict:
    """Trains 2 steps, resumes to the 4th, trains 4 in one go; the weights must be equal. Returns
    the halfway checkpoint."""
    train(cfg, tmp_path / "a", progress=False, max_steps=2, validate=False)
    half = load_checkpoint(tmp_path / "a" / "latest.pt")
    assert half["step"] == 2
    train(cfg, tmp_path / "a", resume=str(tmp_path / "a"), progress=False, validate=False)
    train(cfg, tmp_path / "b", progress=False, validate=False)
    a = load_checkpoint(tmp_path / "a" / "latest.pt")
    b = load_checkpoint(tmp_path / "b" / "latest.pt")
    assert a["step"] == b["step"] == 4
    for k in b["model"]:
        torch.testing.assert_close(a["model"][k], b["model"][k], atol=0, rtol=0, msg=k)
    return half


def test_resume_is_exact(tiny_data, tmp_path):
    _two_halves_equal_one_run(_cfg(tiny_data), tmp_path)
    assert (tmp_path / "a" / "config.yaml").is_file() and any((tmp_path / "a" / "tb").iterdir())


def test_train_step_clips_then_takes_the_fused_adam_step(tiny_data):
    """The trainer's step (also what benchmarks/train_speed.py times): gradients clipped to
    train.grad_clip, then the fused Adam, which moves the weights as the per-parameter Adam does."""
    import copy

    from world4v2x.data import ClipDataset, CoopDataset, collate_clips
    from world4v2x.engine.train import ClipObjective

    cfg = _cfg(tiny_data, "train.grad_clip=0.01")
    torch.manual_seed(0)
    model = build_model(cfg).train()
    opt = make_optimizer(model, cfg)
    assert opt.param_groups[0]["fused"] and opt.param_groups[0]["weight_decay"] == cfg.train.weight_decay > 0
    ref = copy.deepcopy(model)
    ref_opt = torch.optim.Adam(ref.parameters(), lr=cfg.train.lr, weight_decay=cfg.train.weight_decay, foreach=False)
    clips = ClipDataset(CoopDataset(cfg.data, cfg.wild, "train"), cfg, cfg.wild, burn_in=burn_in_frames(cfg, model))
    for g in opt.param_groups + ref_opt.param_groups:
        g["lr"] = 1e-2  # a visible step
    before = [p.detach().clone() for p in model.parameters()]
    terms = train_step(ClipObjective(model, cfg), opt, collate_clips([clips[0]]), model, cfg)
    assert torch.isfinite(terms["total"])
    grads = [p.grad for p in model.parameters()]
    norm = float(torch.sqrt(sum(g.pow(2).sum() for g in grads if g is not None)))
    assert norm == pytest.approx(0.01, rel=1e-3)  # the loss's gradient is far larger: clipped to 0.01
    for p, q in zip(model.parameters(), ref.parameters()):
        q.grad = None if p.grad is None else p.grad.clone()
    ref_opt.step()
    for (name, p), q in zip(model.named_parameters(), ref.parameters()):
        torch.testing.assert_close(p, q, atol=1e-6, rtol=1e-5, msg=name)
    assert sum(not torch.equal(p, b) for p, b in zip(model.parameters(), before)) > len(before) // 2  # it stepped


def test_interrupted_checkpoint_write_keeps_previous(tiny_data, tmp_path, monkeypatch):
    cfg = _cfg(tiny_data)
    model = build_model(cfg)
    path = tmp_path / "latest.pt"
    save_checkpoint(path, model=model, cfg=cfg, step=1)

    def broken(obj, f, *a, **k):
        Path(f).write_bytes(b"partial")
        raise OSError("disk full")

    monkeypatch.setattr(torch, "save", broken)
    with pytest.raises(CheckpointError, match="disk full"):
        save_checkpoint(path, model=model, cfg=cfg, step=2)
    monkeypatch.undo()
    assert load_checkpoint(path)["step"] == 1


def test_mismatched_checkpoint_is_a_clear_error(tiny_data, tmp_path):
    cfg = _cfg(tiny_data)
    save_checkpoint(tmp_path / "c.pt", model=build_model(cfg), cfg=cfg)
    other = build_model(_cfg(tiny_data, "model.tce.enabled=false", "model.head.channels=4"))
    with pytest.raises(CheckpointError) as e:
        load_model_state(other, load_checkpoint(tmp_path / "c.pt"))
    msg = str(e.value)
    assert "c.pt" in msg and "unexpected" in msg and "tce." in msg and "shape mismatch" in msg
    (tmp_path / "junk.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(CheckpointError, match="junk.pt"):
        load_checkpoint(tmp_path / "junk.pt")


def _cli(*args, env=None, cwd=None):
    e = dict(os.environ, OMP_NUM_THREADS="1", **(env or {}))
    return subprocess.run([sys.executable, "-m", "world4v2x.cli", "-q", *args], capture_output=True, text=True, env=e,
                          cwd=cwd or REPO, timeout=600)


def test_train_and_eval_end_to_end(tiny_data, tmp_path):
    run = tmp_path / "run"
    r = _cli("train", "tiny", "--out", str(run), f"data.root={tiny_data}", "train.max_steps=3")
    assert r.returncode == 0, r.stderr
    assert (run / "latest.pt").is_file() and (run / "best.pt").is_file()
    r = _cli("eval", str(run), "--data", str(tiny_data), "--out", str(tmp_path / "ev"), "--save-vis")
    assert r.returncode == 0, r.stderr
    res = json.loads((tmp_path / "ev" / "results.json").read_text())
    assert set(res) == {"sync", "async"}
    a = res["async"]
    assert a["setting"]["delay_frames"] == 2 and a["eval_range"] == load_config("tiny").data.eval_range
    assert set(a["ap"]["0.7"]) == {"local", "global"} and a["num_gt"] > 0
    assert a["frames"] == 6 and "flip_rate" in a["stability"] and a["communication"]["mean_mb_per_frame"] > 0
    assert (tmp_path / "ev" / "results.md").read_text().count("| tiny |") == 1
    assert list((tmp_path / "ev").glob("*_detections.png"))
    bad = _cli("eval", str(tmp_path / "nowhere"), "--data", str(tiny_data))
    assert bad.returncode == 2 and "nowhere" in bad.stderr and "Traceback" not in bad.stderr


def test_ddp_gloo_two_processes(tiny_data, tmp_path):
    run = tmp_path / "ddp"
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2", "-m", "world4v2x.cli", "-q",
           "train", "tiny", "--out", str(run), f"data.root={tiny_data}", "train.max_steps=2", "train.batch_size=1"]
    r = subprocess.run(cmd, capture_output=True, text=True, env=dict(os.environ, OMP_NUM_THREADS="1"), timeout=600, cwd=REPO)
    assert r.returncode == 0, r.stderr[-3000:]
    assert load_checkpoint(run / "latest.pt")["step"] == 2


def test_streaming_detector_python_use(tiny_data, tmp_path):
    from world4v2x.api import StreamingDetector
    from world4v2x.data import CoopDataset

    cfg = _cfg(tiny_data)
    save_checkpoint(tmp_path / "m.pt", model=build_model(cfg), cfg=cfg)
    det = StreamingDetector(tmp_path / "m.pt", device="cpu")
    ds = CoopDataset(cfg.data, cfg.wild, "test")
    scn = ds.scenarios[0]
    det.reset()
    seq = [det.detect(ds.sample(scn, t, ds.test_ego(scn))) for t in range(3)]
    assert all(b.shape[1] == 7 and len(b) == len(s) for b, s in seq)
    # the same frames given as plain arrays give the same boxes
    det.reset()
    for t in range(3):
        s = ds.sample(scn, t, ds.test_ego(scn))
        boxes, scores = det.detect_arrays([a.points for a in s.agents], [a.pose for a in s.agents],
                                          [a.is_rsu for a in s.agents], scene=scn.name)
        np.testing.assert_allclose(boxes, seq[t][0], atol=1e-5)
        np.testing.assert_allclose(scores, seq[t][1], atol=1e-6)


def test_demo_train_follows_the_shipped_recipe_stage_for_stage():
    """demo --train: Model 3 at 1.6 m, fine-tuned there, then every Table 2 row at 0.8 m from that
    fine-tuned Model 3 with the same length and rate (checkpoints/demo/README.md, steps 1-3)."""
    from world4v2x.config import load_config
    from world4v2x.engine.demo import DEMO_ROWS, TABLE2_ROWS, demo_recipe

    steps = {st.name: st for st in demo_recipe()}  # the defaults are the shipped 12 / 8 epochs
    assert steps["framewise_pre"].overrides == ("train.epochs=12",)
    assert steps["framewise_pre"].config == "demo_framewise_coarse" and steps["framewise_pre"].init_from is None
    assert steps["framewise_coarse"].init_from == "framewise_pre"
    assert TABLE2_ROWS == ("world4v2x", "no_som", "no_tce", "framewise", "maxfuse", "single")
    for name in TABLE2_ROWS:
        st = steps[name]
        assert st.init_from == "framewise_coarse" and st.config == DEMO_ROWS[name][0]
        assert st.overrides == steps["framewise_coarse"].overrides == ("train.epochs=8", "train.lr=0.0005")
        assert load_config(st.config).model.encoder.layer_strides[0] == 1  # the preset's 0.8 m cells
    assert load_config("demo_framewise_coarse").model.encoder.layer_strides[0] == 2  # 1.6 m
    short = {st.name: st for st in demo_recipe(3, 2)}
    assert short["framewise_pre"].overrides == ("train.epochs=3",) and short["single"].overrides[0] == "train.epochs=2"


def test_main_job_rows_are_all_on_the_presets_grid():
    """Without --rows the main job evaluates every row but the 1.6 m grid experiment's pair, so each
    row is compared with World4V2X on its own 0.8 m grid; the pair stays available by name."""
    from world4v2x.config import load_config
    from world4v2x.engine.demo import ALL_ROWS, GRID_EXPERIMENT_ROWS, MAIN_JOB_ROWS

    assert set(MAIN_JOB_ROWS) | set(GRID_EXPERIMENT_ROWS) == set(ALL_ROWS)
    assert not set(MAIN_JOB_ROWS) & set(GRID_EXPERIMENT_ROWS)
    for name, (config, _) in MAIN_JOB_ROWS.items():
        assert load_config(config).model.encoder.layer_strides[0] == 1, name  # 0.8 m cells
    for name in GRID_EXPERIMENT_ROWS:
        assert load_config(ALL_ROWS[name][0]).model.encoder.layer_strides[0] == 2, name  # 1.6 m


def test_demo_epochs_only_with_train(tmp_path, capsys):
    from world4v2x.cli import main

    assert main(["demo", "--out", str(tmp_path / "d"), "--epochs", "3", "2"]) == 2
    assert "--epochs: only with --train" in capsys.readouterr().err
    assert not (tmp_path / "d").exists()  # refused before anything was written


def test_demo_pipeline_on_tiny(tiny_data, urban, tmp_path):
    from world4v2x.engine.demo import TrainStep, run_demo

    marker = tiny_data / ".world4v2x-demo-complete"
    marker.write_text(json.dumps({"splits": ["train", "validate", "test"]}))  # the fixture is already simulated
    off = ("model.tce.enabled=false", "model.cdr.enabled=false")
    rows = {"world4v2x": ("tiny", "full"), "framewise": ("tiny", "Model 3"), "single": ("tiny", "single"),
            "no_tce": ("tiny", "never trained")}
    recipe = [TrainStep("framewise_pre", "tiny", off),
              TrainStep("world4v2x", "tiny", (), "framewise_pre"),
              TrainStep("framewise", "tiny", off, "framewise_pre"),
              TrainStep("single", "tiny", off + ("model.mode=single", "model.som.enabled=false"))]
    report = run_demo(out=tmp_path / "demo", data=tiny_data, progress=False, rows=rows, recipe=recipe, train_models=True,
                      overrides=["train.max_steps=2", "train.eval_every=0"], sweep_frames=6,
                      sweep_levels={"delay": (0.0, 200.0), "loss": (0.0, 0.5), "noise": (0.0, 0.2)},
                      bandwidth_levels={"dense": (0.0, 0.9)}, urban=None)
    text = report.read_text()
    assert "| world4v2x |" in text and "| framewise |" in text and "| single |" in text
    assert "global sort" in text and "local sort" in text and "Not available" in text and "no_tce" in text
    assert "paired bootstrap" in text and "| framewise | Model 3 |" in text
    res = json.loads((tmp_path / "demo" / "results.json").read_text())
    assert set(res["results"]["world4v2x"]) == {"sync", "async"}
    assert set(res["comparisons_vs_world4v2x"]) == {"framewise", "single"}
    assert res["comparison_reference"] == {"framewise": "world4v2x", "single": "world4v2x"}  # one grid here
    # World4V2X against its own control (here the only pair with both rows evaluated)
    assert set(res["comparisons_pairs"]) == {"world4v2x - framewise"} and "What TCE + CDR add" in text
    assert res["comparisons_pairs"]["world4v2x - framewise"]["async"] == res["comparisons_vs_world4v2x"]["framewise"]["async"]
    assert [p[0] for p in res["pose_noise_ap07_global"]["world4v2x"]] == [0.0, 0.2]
    assert set(res["sweeps"]) == {"delay", "loss", "noise"} and set(res["sweeps"]["delay"]) == {"world4v2x", "framewise", "single"}
    assert set(res["visibility_async"]["single"]["recall_by_visibility"]) == {"visible", "occluded_recent", "unseen", "cav"}
    assert "What a world model is for" in text and "Robustness sweeps" in text
    # AP against bandwidth: World4V2X sending only cells with M > 0.9 sends less than the dense map
    bw = res["bandwidth"]["world4v2x"]["points"]
    assert [p["level"] for p in bw] == [0.0, 0.9] and bw[1]["mb_per_frame"] < bw[0]["mb_per_frame"]
    assert set(res["bandwidth"]) == {"world4v2x"} and "AP against communication volume" in text
    # served from the async runs: 3 visibility runs, the 3 sweeps' default level (200 ms, 0 loss,
    # 0.2 noise) for 3 models, World4V2X's own bandwidth level 0.0
    assert res["runs_reused"] == 3 + 3 * 3 + 1 and "13 of the visibility" in text
    for fig in ("fig5_detections.png", "fig6_maps.png", "fig4_pose_noise.png", "sweep_delay.png", "sweep_loss.png"):
        assert (tmp_path / "demo" / fig).stat().st_size > 5000
    # the fine-tuned rows really started from the pre-trained Model 3
    pre = load_checkpoint(tmp_path / "demo" / "framewise_pre" / "latest.pt")
    ft_cfg = load_checkpoint(tmp_path / "demo" / "world4v2x" / "latest.pt")["config"]
    assert ft_cfg["train"]["init_from"].endswith("framewise_pre/latest.pt") and pre["step"] == 2
    # the default (no --train) evaluates shipped checkpoints found in a folder, listing the absent ones
    ship = tmp_path / "ship"
    ship.mkdir()
    for n in ("world4v2x", "single"):
        (ship / f"{n}.pt").write_bytes((tmp_path / "demo" / n / "latest.pt").read_bytes())
    report = run_demo(out=tmp_path / "demo2", data=tiny_data, progress=False, rows=rows, checkpoints_dir=ship, sweep_levels={},
                      bandwidth_levels={"dense": (0.0,)}, urban=urban)
    text = report.read_text()
    assert "shipped checkpoints" in text and "| single |" in text and "framewise" in text.split("Not available")[1]
    # the occlusion animation on urban data: the scenario where a vehicle stays hidden longest
    occ = json.loads((tmp_path / "demo2" / "results.json").read_text())["urban_occlusion"]
    assert occ["frames"] >= 1 and occ["file"].endswith("urban_occlusion.gif") and "Beyond the sensors" in text
    assert (tmp_path / "demo2" / "urban_occlusion.gif").stat().st_size > 5000


def test_each_row_is_compared_with_the_world4v2x_row_of_its_own_grid():
    from world4v2x.engine.demo import world4v2x_reference

    def row(cell):
        return {"sync": {"model": {"bev_cell_m": [cell, cell]}}}

    results = {"world4v2x": row(0.8), "framewise": row(0.8), "world4v2x_coarse": row(1.6), "v2xvit": row(1.6),
               "odd": row(0.4)}
    refs = {n: world4v2x_reference(n, results) for n in results}
    assert refs == {"world4v2x": None, "framewise": "world4v2x", "world4v2x_coarse": None,
                    "v2xvit": "world4v2x_coarse", "odd": None}
    # without the coarse World4V2X row a 1.6 m row has no reference (never one of another grid)
    del results["world4v2x_coarse"]
    assert world4v2x_reference("v2xvit", results) is None


def test_streaming_training_resumes_exactly_with_its_carried_memory(tiny_data, tmp_path):
    cfg = _cfg(tiny_data, "train.burn_in_frames=0", "train.carry_memory=true", "train.ckpt_every=1")
    half = _two_halves_equal_one_run(cfg, tmp_path)
    assert half["extra"]["carried_memory"]["hidden"]  # the lanes' memory is kept
    from world4v2x.engine.export import export
    export(tmp_path / "a" / "latest.pt", tmp_path / "shipped.pt")
    assert "carried_memory" not in load_checkpoint(tmp_path / "shipped.pt")["extra"]  # not shipped with the weights


def test_trainable_trains_the_named_modules_alone_and_the_rest_runs_as_at_inference(tiny_data, tmp_path):
    """``train.trainable: [current_head]`` on a warm start: every other weight and every BatchNorm
    statistic stays the start's, bit for bit; the current-frame heatmap trains and has a loss."""
    from world4v2x.config import ConfigError

    cfg = _cfg(tiny_data, "model.head.current=true")
    torch.manual_seed(0)
    start = save_checkpoint(tmp_path / "start.pt", model=build_model(load_config("tiny", [f"data.root={tiny_data}"])), cfg=cfg)
    probe = _cfg(tiny_data, "model.head.current=true", f"train.init_from={start}", "train.trainable=[current_head]",
                 "train.max_steps=2")
    train(probe, tmp_path / "p", progress=False, validate=False)
    before, after = load_checkpoint(start)["model"], load_checkpoint(tmp_path / "p" / "latest.pt")["model"]
    assert set(after) - set(before) == {k for k in after if k.startswith("current_head.")} != set()
    for k in before:
        assert torch.equal(before[k], after[k]), k
    torch.manual_seed(probe.train.seed)  # what train() drew the new head's weights from
    fresh = build_model(probe).current_head.state_dict()
    assert any(not torch.equal(fresh[k], after[f"current_head.{k}"]) for k in fresh if k.endswith("weight"))
    with pytest.raises(ConfigError, match="train.trainable.*no module 'nope'.*current_head"):
        train(_cfg(tiny_data, "train.trainable=[nope]", "model.head.current=true"), tmp_path / "q", progress=False,
              validate=False)
