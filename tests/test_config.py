import pytest
import yaml

from world4v2x.config import CONFIG_DIR, ConfigError, config_from_dict, config_to_dict, load_config, save_config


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
    # the earlier 1.6 m grid (the first block at stride 2), otherwise Model 0 / Model 3
    for name, base in (("demo_coarse", "demo"), ("demo_framewise_coarse", "demo_framewise")):
        f, b = load_config(name), load_config(base)
        assert f.bev_shape == (32, 64) and f.bev_cell == pytest.approx((1.6, 1.6))
        assert f.model.encoder.layer_strides == [2, 2, 2]
        fd, bd = config_to_dict(f), config_to_dict(b)
        fd["model"]["encoder"].pop("layer_strides"), bd["model"]["encoder"].pop("layer_strides")
        # the 1.6 m rows were trained before the burn-in (the recipe of their shipped weights)
        assert f.train.burn_in_frames == 0 and fd["train"].pop("burn_in_frames") == 0
        bd["train"].pop("burn_in_frames")
        assert {k: v for k, v in fd.items() if k != "name"} == {k: v for k, v in bd.items() if k != "name"}


def test_each_urban_row_is_its_demo_row_on_the_urban_data_with_the_ground_truth_that_remembers():
    """The urban trainings compare the Table 1 models themselves: an urban config may differ from
    its demo row only in its name and the data block of urban.yaml (root, gt, recent_frames); a row
    trained on a frozen file (the current heatmap) starts from the urban file, and its evidence gate
    keeps the urban window."""
    from pathlib import Path

    names = sorted(p.stem for p in Path(CONFIG_DIR).glob("urban*.yaml"))
    assert {"urban", "urban_framewise", "urban_attfuse"} <= set(names)
    for name in names:
        u = config_to_dict(load_config(name))
        d = config_to_dict(load_config("demo" + name[len("urban"):]))
        assert (u["data"]["root"], u["data"]["gt"], u["data"]["recent_frames"]) == ("data/urban", "recent", 20), name
        if d["train"]["init_from"]:
            assert d["train"]["init_from"] == "checkpoints/demo/world4v2x.pt", name
            assert u["train"]["init_from"] == "checkpoints/urban/world4v2x.pt", name
            assert (d["post"]["evidence_frames"], u["post"]["evidence_frames"]) == (10, 20), name
            for c in (u, d):
                c["train"].pop("init_from"), c["post"].pop("evidence_frames")
        for c in (u, d):
            c.pop("name")
            for k in ("root", "gt", "recent_frames"):
                c["data"].pop(k)
        assert u == d, name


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


def test_shipped_urban_checkpoints_load_with_their_configs():
    """Each file of checkpoints/urban/ loads strictly, holds the model of its config (world4v2x:
    `urban`, another row: `urban_<row>`) and was trained with the ground truth that remembers."""
    from pathlib import Path

    from world4v2x.config import config_to_dict
    from world4v2x.engine.inference import load_trained

    files = sorted((Path(__file__).resolve().parents[1] / "checkpoints" / "urban").glob("*.pt"))
    assert files
    for ck in files:
        config = "urban" if ck.stem == "world4v2x" else f"urban_{ck.stem}"
        _, cfg, _ = load_trained(ck, device="cpu")
        want = load_config(config)
        assert config_to_dict(cfg)["model"] == config_to_dict(want)["model"], ck.name
        assert cfg.data.gt == "recent" and cfg.data.recent_frames == want.data.recent_frames, ck.name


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


def test_a_method_owns_its_config_section(tmp_path):
    """``model.comm`` / ``model.fusion``: ``type`` and the module's own keys only, checked in the
    file that writes them; another type in a derived file replaces the base's section whole."""
    v = load_config("demo_v2xvit").model.fusion
    assert v.type == "v2xvit" and (v.depth, v.heads, v.windows) == (1, 4, [4, 8, 16])
    assert config_to_dict(load_config("demo_ermvp"))["model"]["comm"] == {
        "type": "ermvp", "sample_ratio": 0.2, "cluster_ratio": 0.2, "cluster_k": 10}
    assert load_config("tiny", ["model.fusion=attention"]).model.fusion.type == "attention"  # a name alone
    (tmp_path / "b.yaml").write_text("base: " + str(CONFIG_DIR / "tiny.yaml") + "\n"
                                     "model:\n  comm: {type: where2comm, threshold: 0.3}\n")
    (tmp_path / "c.yaml").write_text("base: b.yaml\nmodel:\n  comm: {type: ermvp, cluster_k: 4}\n")
    (tmp_path / "d.yaml").write_text("base: b.yaml\nmodel:\n  comm: {smooth_sigma: 0.0}\n")
    c = load_config(tmp_path / "c.yaml").model.comm
    assert c.type == "ermvp" and c.cluster_k == 4 and c.sample_ratio == 0.2 and not hasattr(c, "threshold")
    d = load_config(tmp_path / "d.yaml").model.comm  # the same type: merged key by key
    assert (d.type, d.threshold, d.smooth_sigma) == ("where2comm", 0.3, 0.0)
    (tmp_path / "e.yaml").write_text("base: b.yaml\nmodel:\n  comm: {type: ermvp, threshold: 0.1}\n")
    with pytest.raises(ConfigError, match=r"e.yaml: unknown key 'model.comm.threshold' \(model.comm.type ermvp "
                                          r"takes: cluster_k, cluster_ratio, sample_ratio\)"):
        load_config(tmp_path / "e.yaml")
    with pytest.raises(ConfigError, match="'model.fusion.heads' must be an integer"):
        load_config("tiny", ["model.fusion={type: v2xvit, heads: 2.5}"])
    with pytest.raises(ConfigError, match="unknown key 'model.fusion.heads'"):
        load_config("tiny", ["model.fusion.heads=8"])  # max takes no keys


def test_stored_configs_of_the_shared_bag_layout_are_upgraded():
    """Before each method owned its section, ``model.comm`` held every method's keys under
    ``method`` and the fusion's sizes sat in ``model.fusion_args``: a stored config of that layout
    (every shipped checkpoint's) becomes the module's own section with its stored values."""
    from pathlib import Path

    import torch

    from world4v2x.config import upgrade_stored

    old = {"model": {"comm": {"method": "ermvp", "threshold": 0.0, "smooth_sigma": 1.0, "sample_ratio": 0.1,
                              "cluster_ratio": 0.3, "cluster_k": 7, "change_threshold": 0.2, "min_weight": 0.0},
                     "fusion": "v2xvit", "fusion_args": {"depth": 2, "heads": 4, "dim_head": 8, "mlp_dim": 32,
                                                          "dropout": 0.1, "windows": [4, 8], "scales": [1, 2, 4],
                                                          "history_frames": 2}}}
    new = upgrade_stored(old)["model"]
    assert new["comm"] == {"type": "ermvp", "sample_ratio": 0.1, "cluster_ratio": 0.3, "cluster_k": 7}
    assert new["fusion"] == {"type": "v2xvit", "depth": 2, "heads": 4, "dim_head": 8, "mlp_dim": 32, "dropout": 0.1,
                             "windows": [4, 8]}
    assert upgrade_stored({"model": {"fusion": "max", "fusion_args": {"depth": 1}}})["model"]["fusion"] == {"type": "max"}
    zoo = Path(__file__).resolve().parents[1] / "checkpoints"
    for ck in sorted(zoo.glob("demo/*.pt")) + sorted(zoo.glob("urban/*.pt")):
        stored = torch.load(ck, map_location="cpu", weights_only=True)["config"]["model"]
        cfg = config_from_dict(upgrade_stored(torch.load(ck, map_location="cpu", weights_only=True)["config"]))
        if "fusion_args" in stored:  # stored in the shared-bag layout: every own key keeps its stored value
            assert cfg.model.comm.type == stored["comm"]["method"] and cfg.model.fusion.type == stored["fusion"], ck.name
            own = config_to_dict(cfg)["model"]
            assert all(stored["comm"][k] == v for k, v in own["comm"].items() if k != "type"), ck.name
            assert all(stored["fusion_args"][k] == v for k, v in own["fusion"].items() if k != "type"), ck.name
    current = config_to_dict(cfg)
    assert upgrade_stored(current) == current  # today's layout passes unchanged


def _shared_bag(raw: dict) -> dict:
    """A config dict written back in the layout before sections: the comm bag under ``method``
    with its own keys and the fusion's name with ``fusion_args``."""
    raw = {**raw, "model": dict(raw["model"])}
    comm, fusion = raw["model"]["comm"], raw["model"]["fusion"]
    raw["model"]["comm"] = {"method": comm["type"], **{k: v for k, v in comm.items() if k != "type"}}
    raw["model"]["fusion"] = fusion["type"]
    raw["model"]["fusion_args"] = {k: v for k, v in fusion.items() if k != "type"}
    return raw


def test_a_run_stored_in_the_shared_bag_layout_evaluates_and_resumes(tiny_data, tmp_path):
    import torch

    from world4v2x.engine.checkpoint import checkpoint_config, load_checkpoint
    from world4v2x.engine.inference import load_trained
    from world4v2x.engine.train import train

    cfg = load_config("tiny", [f"data.root={tiny_data}", "train.max_steps=3", "train.warmup_steps=1",
                               "model.fusion={type: where2comm, scales: [1, 2]}", "model.comm={type: where2comm, threshold: 0.2}"])
    run = tmp_path / "run"
    train(cfg, run, progress=False, validate=False, max_steps=2)
    ck = torch.load(run / "latest.pt", map_location="cpu", weights_only=True)
    ck["config"] = _shared_bag(ck["config"])
    assert "fusion_args" in ck["config"]["model"]
    torch.save(ck, run / "latest.pt")
    upgraded = checkpoint_config(load_checkpoint(run / "latest.pt"))
    assert config_to_dict(upgraded) == config_to_dict(cfg)
    model, c, _ = load_trained(run / "latest.pt", ["model.comm.threshold=0.5"], device="cpu")
    assert c.model.comm.threshold == 0.5 and model.fusion.scales == [1, 2]
    info = train(upgraded, run, resume=str(run), progress=False, validate=False)
    assert info["steps"] == 3
