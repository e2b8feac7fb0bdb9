import pytest
import yaml

from world4v2x.config import ConfigError, config_from_dict, config_to_dict, load_config, save_config


def test_shipped_configs_load_and_derive_sizes():
    c = load_config("opv2v")
    assert c.grid_size == (704, 200, 1)
    assert c.bev_shape == (50, 176)  # OpenCOOD fusion resolution: 0.4 m x stride 2 x shrink 2
    assert c.bev_cell == pytest.approx((1.6, 1.6))
    d = load_config("demo")  # 0.8 m BEV cells: the first backbone block at stride 1
    assert d.grid_size == (128, 64, 1) and d.bev_shape == (64, 128) and d.bev_cell == pytest.approx((0.8, 0.8))
    assert load_config("demo_single").model.mode == "single"
    fw = load_config("demo_framewise").model  # the paper's Model 3: SOM on, TCE and CDR off
    assert fw.som.enabled and not (fw.tce.enabled or fw.cdr.enabled)
    # the earlier 1.6 m grid (the first block at stride 2), otherwise Model 0 / Model 3 / max fusion
    for name, base in (("demo_coarse", "demo"), ("demo_framewise_coarse", "demo_framewise"),
                       ("demo_maxfuse_coarse", "demo_maxfuse")):
        f, b = load_config(name), load_config(base)
        assert f.bev_shape == (32, 64) and f.bev_cell == pytest.approx((1.6, 1.6))
        assert f.model.encoder.layer_strides == [2, 2, 2]
        fd, bd = config_to_dict(f), config_to_dict(b)
        fd["model"]["encoder"].pop("layer_strides"), bd["model"]["encoder"].pop("layer_strides")
        # the 1.6 m rows were trained before the burn-in (the recipe of their shipped weights)
        assert f.train.burn_in_frames == 0 and fd["train"].pop("burn_in_frames") == 0
        bd["train"].pop("burn_in_frames")
        assert {k: v for k, v in fd.items() if k != "name"} == {k: v for k, v in bd.items() if k != "name"}


def test_every_demo_row_has_a_config_and_its_shipped_checkpoint_loads():
    """Each row of the main job resolves to a config, and every shipped checkpoint builds its model
    from its stored config and loads its weights strictly (no retraining needed to run the demo)."""
    from pathlib import Path

    from world4v2x.engine.demo import ALL_ROWS, EXPERIMENT_PAIRS
    from world4v2x.engine.inference import load_trained

    ship = Path(__file__).resolve().parents[1] / "checkpoints" / "demo"
    for name, (config, _) in ALL_ROWS.items():
        load_config(config)
        if (ship / f"{name}.pt").is_file():
            model, cfg, _ = load_trained(ship / f"{name}.pt", device="cpu")
            assert cfg.model.encoder.layer_strides == load_config(config).model.encoder.layer_strides, name
    assert all(a in ALL_ROWS and b in ALL_ROWS for a, b in EXPERIMENT_PAIRS)
    assert sorted(p.stem for p in ship.glob("*.pt")) == sorted(n for n in ALL_ROWS if (ship / f"{n}.pt").is_file())


def _write(p, data):
    p.write_text(yaml.safe_dump(data))
    return p


def test_thin_override_and_cli_override(tmp_path):
    _write(tmp_path / "b.yaml", {"name": "b", "train": {"lr": 0.01, "batch_size": 8}})
    f = _write(tmp_path / "x.yaml", {"base": "b.yaml", "name": "x", "train": {"lr": 0.5}})
    c = load_config(f, ["model.cdr.steps=3", "wild.setting=async"])
    assert c.train.lr == 0.5 and c.train.batch_size == 8
    assert c.model.cdr.steps == 3 and c.wild.setting == "async" and c.wild.delay_frames == 2


def test_unknown_key_names_file_and_key(tmp_path):
    f = _write(tmp_path / "bad.yaml", {"name": "x", "model": {"cdr": {"stepz": 2}}})
    with pytest.raises(ConfigError) as e:
        load_config(f)
    assert "bad.yaml" in str(e.value) and "model.cdr.stepz" in str(e.value)


def test_wrong_type_and_missing_required(tmp_path):
    f = _write(tmp_path / "t.yaml", {"name": "x", "train": {"batch_size": "four"}})
    with pytest.raises(ConfigError, match=r"t.yaml.*train.batch_size.*integer"):
        load_config(f)
    f2 = _write(tmp_path / "m.yaml", {"train": {"lr": 0.1}})
    with pytest.raises(ConfigError, match=r"m.yaml.*missing required key 'name'"):
        load_config(f2)
    f3 = _write(tmp_path / "l.yaml", {"name": "x", "wild": {"setting": "later"}})
    with pytest.raises(ConfigError, match="wild.setting"):
        load_config(f3)
    with pytest.raises(ConfigError, match="command line.*data.nope"):
        load_config("demo", ["data.nope=1"])


def test_derived_sizes_are_checked(tmp_path):
    f = _write(tmp_path / "g.yaml", {"base": str((load_config.__globals__["CONFIG_DIR"] / "demo.yaml")), "name": "g",
                                     "data": {"voxel_size": [0.7, 0.7, 4.0]}})
    with pytest.raises(ConfigError, match="voxel_size"):
        load_config(f)


def test_resolved_config_round_trip(tmp_path):
    c = load_config("demo", ["train.lr=0.002"])
    save_config(c, tmp_path / "r.yaml")
    raw = yaml.safe_load((tmp_path / "r.yaml").read_text())
    assert "grid_size" not in str(raw)  # derived sizes never written
    c2 = config_from_dict(raw)
    assert config_to_dict(c2) == config_to_dict(c)
    assert load_config(tmp_path / "r.yaml").train.lr == 0.002


def test_early_fusion_is_a_data_flag_and_stored_configs_are_upgraded():
    """The data layer reads its own flag (data.merge_clouds), never the model's mode; a config
    stored before the flag existed (every shipped checkpoint) gets it from model.mode."""
    from pathlib import Path

    from world4v2x.config import upgrade_stored
    from world4v2x.engine.inference import load_trained

    assert load_config("demo_early").data.merge_clouds and not load_config("demo").data.merge_clouds
    with pytest.raises(ConfigError, match="data.merge_clouds=false with model.mode=early"):
        load_config("demo", ["model.mode=early"])
    with pytest.raises(ConfigError, match="data.merge_clouds=true with model.mode=cooperative"):
        load_config("demo", ["data.merge_clouds=true"])
    old = config_to_dict(load_config("demo_early"))
    del old["data"]["merge_clouds"]
    assert upgrade_stored(old)["data"]["merge_clouds"] is True
    assert config_from_dict(upgrade_stored(old)).data.merge_clouds
    plain = config_to_dict(load_config("demo"))
    del plain["data"]["merge_clouds"]
    assert upgrade_stored(plain)["data"]["merge_clouds"] is False
    assert upgrade_stored(config_to_dict(load_config("demo"))) == config_to_dict(load_config("demo"))
    import tempfile

    import torch

    ship = torch.load(Path(__file__).resolve().parents[1] / "checkpoints" / "demo" / "early.pt", map_location="cpu",
                      weights_only=True)
    ship["config"]["data"].pop("merge_clouds", None)  # the layout before the flag (the shipped file's)
    with tempfile.TemporaryDirectory() as tmp:
        torch.save(ship, Path(tmp) / "early_old.pt")
        _, cfg, _ = load_trained(Path(tmp) / "early_old.pt", device="cpu")  # upgraded on load
    assert cfg.data.merge_clouds and cfg.model.mode == "early"
