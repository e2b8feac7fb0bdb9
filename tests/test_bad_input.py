"""Bad input at every boundary ends in one clear error naming the file/key/argument; nothing
existing is changed. (A first set of the reliability cases; more layers to follow.)"""

import shutil

import numpy as np
import pytest
import torch

from world4v2x.cli import main
from world4v2x.config import ConfigError, load_config
from world4v2x.engine.checkpoint import load_checkpoint, save_checkpoint
from world4v2x.engine.train import train
from world4v2x.models import build_model


@pytest.mark.parametrize("override, key", [
    ("wild.pose_noise_xy=.nan", "wild.pose_noise_xy"),
    ("wild.pose_noise_yaw=-0.1", "wild.pose_noise_yaw"),
    ("wild.message_loss=1.5", "wild.message_loss"),
    ("wild.transmission_delay_ms=-100", "wild.transmission_delay_ms"),
    ("data.voxel_size=[0,0.8,4]", "data.voxel_size[0]"),
    ("data.voxel_size=[.inf,0.8,4]", "data.voxel_size"),
    ("data.comm_range=0", "data.comm_range"),
    ("data.max_pillars=0", "data.max_pillars"),
    ("data.eval_range=[10,0,0,0,1,1]", "data.eval_range"),
    ("train.batch_size=0", "train.batch_size"),
    ("train.lr=-1e-3", "train.lr"),
    ("train.async_finetune_fraction=2", "train.async_finetune_fraction"),
    ("post.score_threshold=1.2", "post.score_threshold"),
    ("post.nms_iou=.nan", "post.nms_iou"),
    ("model.cdr.denoise_loss_weight=-1", "model.cdr.denoise_loss_weight"),
    ("model.cdr.unet_levels=0", "model.cdr.unet_levels"),
    ("model.comm.threshold=1.5", "model.comm.threshold"),
    ("model.comm={type: ermvp, sample_ratio: 0}", "model.comm.sample_ratio"),
    ("model.fusion={type: v2xvit, windows: [0]}", "model.fusion.windows[0]"),
    ("model.fusion={type: v2xvit, dropout: .nan}", "model.fusion.dropout"),
])
def test_config_numbers_are_range_checked(override, key):
    with pytest.raises(ConfigError) as err:
        load_config("demo", [override])
    assert f"'{key}'" in str(err.value) and "demo.yaml + command line" in str(err.value)


def test_config_error_from_the_cli_is_one_line(capsys, tmp_path):
    rc = main(["train", "tiny", "wild.pose_noise_xy=.nan", "--out", str(tmp_path / "r")])
    err = capsys.readouterr().err
    assert rc == 2 and err.count("\n") == 1 and "wild.pose_noise_xy" in err and "Traceback" not in err
    assert not (tmp_path / "r").exists()  # nothing was written


def _tiny_run(tiny_data, folder, steps=2):
    cfg = load_config("tiny", [f"data.root={tiny_data}", f"train.max_steps={steps}", "train.warmup_steps=1"])
    train(cfg, folder, progress=False, validate=False)
    return cfg


def test_train_refuses_to_overwrite_a_run(tiny_data, tmp_path, capsys):
    run = tmp_path / "run"
    _tiny_run(tiny_data, run)
    before = (run / "latest.pt").read_bytes()
    rc = main(["-q", "train", "tiny", f"data.root={tiny_data}", "train.max_steps=2", "--out", str(run)])
    err = capsys.readouterr().err
    assert rc == 2 and "--resume" in err and "--force" in err and str(run) in err
    assert (run / "latest.pt").read_bytes() == before  # untouched


def test_resume_takes_the_newest_checkpoint(tiny_data, tmp_path):
    cfg = load_config("tiny", [f"data.root={tiny_data}"])
    model = build_model(cfg)
    opt = torch.optim.Adam(model.parameters())
    save_checkpoint(tmp_path / "best.pt", model=model, cfg=cfg, optimizer=opt, step=2)
    save_checkpoint(tmp_path / "latest.pt", model=model, cfg=cfg, optimizer=opt, step=6)
    assert load_checkpoint(tmp_path, prefer="latest")["step"] == 6
    assert load_checkpoint(tmp_path)["step"] == 2  # evaluation of a folder: the validated best


def test_shipped_checkpoint_cannot_be_resumed_but_says_how_to_fine_tune(tiny_data, tmp_path, capsys):
    cfg = load_config("tiny", [f"data.root={tiny_data}"])
    save_checkpoint(tmp_path / "export.pt", model=build_model(cfg), cfg=cfg, optimizer=None, step=5)
    rc = main(["-q", "train", "--resume", str(tmp_path / "export.pt"), "--out", str(tmp_path / "r")])
    err = capsys.readouterr().err
    assert rc == 2 and "no optimiser state" in err and "train.init_from=" in err


def test_simulate_refuses_a_non_empty_folder(tmp_path, capsys):
    out = tmp_path / "ds"
    out.mkdir()
    (out / "keep.txt").write_text("mine")
    rc = main(["-q", "simulate", "--out", str(out), "--preset", "tiny"])
    assert rc == 2 and "not empty" in capsys.readouterr().err
    assert sorted(p.name for p in out.iterdir()) == ["keep.txt"]
    (tmp_path / "file").write_text("x")
    assert main(["-q", "simulate", "--out", str(tmp_path / "file"), "--preset", "tiny"]) == 2
    assert "is a file" in capsys.readouterr().err


@pytest.mark.parametrize("override", ["data.voxel_size=[0.4,0.4,4]", "model.encoder.pfn_channels=16",
                                      "data.lidar_range=[-25.6,-12.8,-3,25.6,12.8,3]", "model.cdr.steps=3"])
def test_eval_refuses_overrides_that_change_the_weights_meaning(tiny_data, tmp_path, capsys, override):
    cfg = load_config("tiny", [f"data.root={tiny_data}"])
    save_checkpoint(tmp_path / "m.pt", model=build_model(cfg), cfg=cfg, step=1)
    rc = main(["-q", "eval", str(tmp_path / "m.pt"), "--data", str(tiny_data), "--out", str(tmp_path / "e"), override])
    err = capsys.readouterr().err
    assert rc == 2 and override.split("=")[0] in err and "wild.*" in err
    assert not (tmp_path / "e").exists()


def test_eval_allows_setting_overrides(tiny_data, tmp_path):
    from world4v2x.engine.inference import load_trained

    cfg = load_config("tiny", [f"data.root={tiny_data}"])
    save_checkpoint(tmp_path / "m.pt", model=build_model(cfg), cfg=cfg, step=1)
    _, c2, _ = load_trained(tmp_path / "m.pt", ["wild.pose_noise_xy=0.4", "post.score_threshold=0.3",
                                                "model.cdr.inference_noise=false", "data.protocol=opencood"])
    assert c2.wild.pose_noise_xy == 0.4 and c2.post.score_threshold == 0.3 and not c2.model.cdr.inference_noise


@pytest.fixture(scope="module")
def detector(tiny_data, tmp_path_factory):
    from world4v2x.api import StreamingDetector

    cfg = load_config("tiny", [f"data.root={tiny_data}"])
    path = tmp_path_factory.mktemp("det") / "m.pt"
    save_checkpoint(path, model=build_model(cfg), cfg=cfg, step=1)
    return StreamingDetector(path, device="cpu")


def _cloud(n=200, seed=0):
    g = np.random.default_rng(seed)
    return np.c_[g.uniform(-20, 20, (n, 2)), g.uniform(-2, 0, (n, 1)), g.uniform(0, 1, (n, 1))].astype(np.float32)


@pytest.mark.parametrize("points, poses, is_rsu, match", [
    ([_cloud(), _cloud(1)], [[0, 0, 1.9, 0, 0, 0]], None, r"poses: shape \(1, 6\), expected \(2, 6\)"),
    ([_cloud(), _cloud(1)], [[0, 0, 1.9, 0, 0, 0], [5, 0, 1.9, 0, float("nan"), 0]], None, r"poses\[1\]: holds NaN"),
    ([_cloud()[:, :3]], [[0, 0, 1.9, 0, 0, 0]], None, r"points\[0\]: shape \(200, 3\)"),
    (_cloud(), [[0, 0, 1.9, 0, 0, 0]], None, "a list with one"),
    ([], [], None, "at least the ego"),
    ([np.full((3, 4), np.inf, np.float32)], [[0, 0, 1.9, 0, 0, 0]], None, r"points\[0\]: holds NaN or infinite"),
    ([_cloud(), _cloud(1)], [[0, 0, 1.9, 0, 0, 0]] * 2, [False], "is_rsu: 2 booleans expected"),
    ([_cloud(), _cloud(1)], [[0, 0, 1.9, 0, 0, 0]] * 2, [True, False], "agent 0 is the ego"),
    ([_cloud()], [[0, 0, 1.9, 0, 0]], None, r"poses: shape \(1, 5\)"),
    ([_cloud()], "pose", None, "poses"),
])
def test_detect_arrays_validates_its_input(detector, points, poses, is_rsu, match):
    from world4v2x.api import InputError

    detector.reset()
    with pytest.raises(InputError, match=match):
        detector.detect_arrays(points, poses, is_rsu)
    assert detector._last_pose is None  # a refused frame leaves the memory as it was


def test_detect_arrays_runs_on_good_input(detector):
    detector.reset()
    boxes, scores = detector.detect_arrays([_cloud(), _cloud(1)], [[0, 0, 1.9, 0, 0, 0], [10, 0, 1.9, 0, 0, 0]])
    assert boxes.shape[1] == 7 and len(scores) == len(boxes) and np.isfinite(boxes).all()




def test_unknown_method_names_are_clear_errors(capsys):
    from world4v2x.config import ConfigError as CE

    with pytest.raises(CE) as err:
        load_config("demo", ["model.comm.type=nope"])
    assert "'model.comm.type' = 'nope' is not registered" in str(err.value) and "where2comm" in str(err.value)
    with pytest.raises(CE) as err2:
        load_config("demo", ["model.fusion=nope"])
    assert "'model.fusion.type' = 'nope' is not registered" in str(err2.value) and "v2xvit" in str(err2.value)
    assert main(["-q", "demo", "--rows", "world4v2x", "nope"]) == 2
    assert "demo --rows: unknown row(s) nope" in capsys.readouterr().err


def test_bandwidth_refuses_models_without_a_bandwidth_setting(tiny_data, tmp_path, capsys):
    cfg = load_config("tiny", [f"data.root={tiny_data}", "model.som.enabled=false", "model.tce.enabled=false",
                               "model.cdr.enabled=false"])
    ck = tmp_path / "maxfuse.pt"
    save_checkpoint(ck, model=build_model(cfg), cfg=cfg)
    assert main(["-q", "bandwidth", str(ck), "--data", str(tiny_data), "--out", str(tmp_path / "bw")]) == 2
    assert "has a bandwidth setting" in capsys.readouterr().err and not (tmp_path / "bw").exists()
