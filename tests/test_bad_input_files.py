"""Bad input, second layer: PCD files whose header and body disagree, frame yamls, checkpoints,
CLI arguments and disk faults. Each case: the exit code or the error type, a message that names
the file and the field, and nothing existing changed."""

import errno
import json
import os
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml

from world4v2x.cli import main
from world4v2x.config import load_config
from world4v2x.data.dataset import DatasetError, load_meta
from world4v2x.engine.checkpoint import CheckpointError, load_checkpoint, save_checkpoint
from world4v2x.engine.evaluate import write_json
from world4v2x.io import PCDError, read_pcd, write_pcd
from world4v2x.models import build_model

HEAD = ("# .PCD v0.7\nVERSION 0.7\nFIELDS {fields}\nSIZE {sizes}\nTYPE {types}\nCOUNT {counts}\nWIDTH {w}\n"
        "HEIGHT {h}\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {n}\nDATA {data}\n")


def _pcd(path, body=b"1 2 3 0\n4 5 6 65536\n", **kw):
    f = dict(fields="x y z rgb", sizes="4 4 4 4", types="F F F U", counts="1 1 1 1", w=2, h=1, n=2, data="ascii")
    f.update(kw)
    path.write_bytes(HEAD.format(**f).encode() + body)
    return path


# (header edits, body, expected message): also run through the CLI with a loader worker (test_cli_errors)
PCD_CASES = [
    ({"n": 3, "w": 3}, None, "header promises 3 points"),
    ({"w": 3}, None, "WIDTH x HEIGHT = 3 but POINTS = 2"),
    ({"sizes": "4 4 4"}, None, "different lengths"),
    ({"types": "F F F X"}, None, "unsupported TYPE/SIZE"),
    ({"sizes": "4 4 3 4"}, None, "unsupported TYPE/SIZE"),
    ({"fields": "x y q rgb"}, None, "no 'z' field"),
    ({"n": "two"}, None, "malformed header"),
    ({"n": -2, "w": -2}, None, "negative point count"),
    ({"data": "binary_compressed"}, None, "binary_compressed is not supported"),
    ({"data": "zip"}, None, "unknown DATA kind"),
    ({}, b"1 2 3 0\n4 5 nan 65536\n", "NaN or infinite coordinates"),
    ({}, b"1 2 3 0\n4 5 x 65536\n", "non-numeric"),
    ({"data": "binary"}, b"\x00" * 20, "binary body is 20 bytes, 32 expected"),
    ({"data": "binary"}, b"\x00" * 48, "binary body is 48 bytes, 32 expected"),
    ({"fields": "x y z intensity", "types": "F F F F"}, b"1 2 3 0.5\n4 5 6 nan\n", "NaN or infinite intensity"),
]


@pytest.mark.parametrize("kw, body, match", PCD_CASES)
def test_pcd_header_and_body_must_agree(tmp_path, kw, body, match):
    p = _pcd(tmp_path / "000001.pcd", body=body if body is not None else b"1 2 3 0\n4 5 6 65536\n", **kw)
    with pytest.raises(PCDError) as err:
        read_pcd(p)
    assert "000001.pcd" in str(err.value) and match in str(err.value)


def test_pcd_without_data_line_and_unreadable_file(tmp_path):
    p = tmp_path / "000002.pcd"
    p.write_bytes(b"VERSION 0.7\nFIELDS x y z\n")
    with pytest.raises(PCDError, match="000002.pcd: truncated header"):
        read_pcd(p)
    with pytest.raises(PCDError, match="000003.pcd: cannot read"):
        read_pcd(tmp_path / "000003.pcd")


def test_write_pcd_failure_leaves_the_old_file(tmp_path, monkeypatch):
    p = tmp_path / "c.pcd"
    write_pcd(p, np.ones((3, 4), np.float32))
    before = p.read_bytes()

    def full(*a, **k):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(os, "replace", full)
    with pytest.raises(OSError):
        write_pcd(p, np.zeros((5, 4), np.float32))
    assert p.read_bytes() == before and not list(tmp_path.glob("*.tmp"))


def _meta(tmp_path, change):
    meta = {"lidar_pose": [1, 2, 3, 0, 10, 0], "ego_speed": 10.0,
            "vehicles": {5: {"location": [1, 2, 0], "center": [0, 0, 0.5], "angle": [0, 0, 0], "extent": [2, 1, 0.8]}}}
    change(meta)
    p = tmp_path / "000001.yaml"
    p.write_text(yaml.safe_dump(meta))
    return p


YAML_CASES = [
    (lambda m: m.pop("lidar_pose"), "missing key 'lidar_pose'"),
    (lambda m: m.update(lidar_pose=[1, 2, 3]), "'lidar_pose' must be 6 numbers"),
    (lambda m: m.update(lidar_pose=[1, 2, float("nan"), 0, 0, 0]), "'lidar_pose' holds NaN"),
    (lambda m: m.update(vehicles=[1, 2]), "'vehicles' must be a mapping"),
    (lambda m: m["vehicles"][5].pop("extent"), "vehicle 5 lacks 'extent'"),
    (lambda m: m["vehicles"][5].update(angle=[0, 0]), "vehicle 5 'angle' must be 3 numbers"),
    (lambda m: m["vehicles"][5].update(location=[1, float("inf"), 0]), "vehicle 5 'location' holds NaN or infinite"),
    (lambda m: m["vehicles"][5].update(extent=[2, -1, 0.8]), "vehicle 5 'extent' must be positive"),
]


@pytest.mark.parametrize("change, match", YAML_CASES)
def test_frame_yaml_fields_are_checked(tmp_path, change, match):
    with pytest.raises(DatasetError) as err:
        load_meta(_meta(tmp_path, change), use_cache=False)
    assert "000001.yaml" in str(err.value) and match in str(err.value)


def test_frame_yaml_that_is_not_yaml_or_a_mapping(tmp_path):
    p = tmp_path / "000001.yaml"
    p.write_text("lidar_pose: [1, 2\n")
    with pytest.raises(DatasetError, match="000001.yaml: not valid YAML"):
        load_meta(p, use_cache=False)
    p.write_text("- 1\n- 2\n")
    with pytest.raises(DatasetError, match="000001.yaml: frame yaml must be a mapping"):
        load_meta(p, use_cache=False)


@pytest.mark.parametrize("content, match", [
    (b"not a checkpoint", "cannot load checkpoint"),
    (b"", "cannot load checkpoint"),
    ("dict", "not a world4v2x checkpoint"),
    ("truncated", "cannot load checkpoint"),
    ("badconfig", "stored config"),
])
def test_broken_checkpoints_are_one_line_errors(tiny_data, tmp_path, capsys, content, match):
    ck = tmp_path / "m.pt"
    cfg = load_config("tiny", [f"data.root={tiny_data}"])
    if content == "dict":
        torch.save({"model": {}}, ck)
    elif content == "truncated":
        save_checkpoint(ck, model=build_model(cfg), cfg=cfg)
        ck.write_bytes(ck.read_bytes()[:1000])
    elif content == "badconfig":
        save_checkpoint(ck, model=build_model(cfg), cfg=cfg)
        d = torch.load(ck, weights_only=True)
        d["config"]["data"]["voxel_size"] = [0.0, 0.8, 4.0]
        torch.save(d, ck)
    else:
        ck.write_bytes(content)
    before = ck.read_bytes()
    rc = main(["-q", "eval", str(ck), "--data", str(tiny_data), "--out", str(tmp_path / "ev")])
    err = capsys.readouterr().err
    assert rc == 2 and "m.pt" in err and match in err and err.count("\n") == 1
    assert ck.read_bytes() == before and not (tmp_path / "ev").exists()


@pytest.mark.parametrize("args, match", [
    (["eval", "{tmp}/nothing.pt", "--data", "{tmp}"], "nothing.pt: no such checkpoint"),
    (["eval", "{tmp}", "--data", "{tmp}"], "holds neither best.pt nor latest.pt"),
    (["compare", "{tmp}/a.json", "{tmp}/b.json"], "a.json"),
    (["compare", "{tmp}/junk.json", "{tmp}/junk.json"], "junk.json"),
    (["prepare", "{tmp}/nodata"], "nodata"),
    (["show-frame", "{tmp}/nodata"], "nodata"),
    (["train", "no_such_config"], "no_such_config"),
    (["train", "tiny", "train.lr"], "override 'train.lr' must look like key.sub=value"),
    (["train", "tiny", "model.nope=1"], "unknown key 'model.nope'"),
    (["train", "tiny", "train.batch_size=two"], "'train.batch_size' must be an integer"),
    (["table", "nonsense"], "'nonsense' must look like NAME=RESULTS.json"),
    (["table", "a={tmp}/junk.json"], "junk.json: cannot read results"),
])
def test_cli_argument_errors_are_one_line(tmp_path, capsys, args, match):
    (tmp_path / "junk.json").write_text("{not json")
    rc = main(["-q", *[a.format(tmp=tmp_path) for a in args]])
    err = capsys.readouterr().err
    assert rc == 2 and match in err and "Traceback" not in err and err.count("\n") == 1


@pytest.mark.parametrize("cmd", ["train", "eval", "sweep", "bandwidth"])
def test_out_pointing_at_a_file_is_refused(tiny_data, tmp_path, capsys, cmd):
    f = tmp_path / "afile"
    f.write_text("mine")
    cfg = load_config("tiny", [f"data.root={tiny_data}"])
    ck = str(save_checkpoint(tmp_path / "m.pt", model=build_model(cfg), cfg=cfg))
    args = {"train": ["train", "tiny", f"data.root={tiny_data}", "train.max_steps=1"],
            "eval": ["eval", ck, "--data", str(tiny_data), "--max-frames", "2"],
            "sweep": ["sweep", ck, "--data", str(tiny_data), "--kind", "delay", "--max-frames", "2"],
            "bandwidth": ["bandwidth", ck, "--data", str(tiny_data), "--max-frames", "2"]}[cmd]
    rc = main(["-q", *args, "--out", str(f)])
    err = capsys.readouterr().err
    assert rc == 2 and "afile" in err and err.count("\n") == 1 and f.read_text() == "mine"


def test_full_disk_while_writing_results_keeps_the_old_file(tmp_path, monkeypatch):
    p = tmp_path / "results.json"
    write_json({"ap": 1}, p)
    real = os.replace

    def full(src, dst):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(os, "replace", full)
    with pytest.raises(OSError):
        write_json({"ap": 2}, p)
    monkeypatch.setattr(os, "replace", real)
    assert json.loads(p.read_text()) == {"ap": 1} and not list(tmp_path.glob("*.tmp"))


def test_full_disk_while_checkpointing_keeps_the_previous_checkpoint(tiny_data, tmp_path, monkeypatch):
    cfg = load_config("tiny", [f"data.root={tiny_data}"])
    model = build_model(cfg)
    ck = save_checkpoint(tmp_path / "latest.pt", model=model, cfg=cfg, step=3)
    before = ck.read_bytes()

    def full(obj, f, *a, **k):
        Path(f).write_bytes(b"partial")
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(torch, "save", full)
    with pytest.raises(CheckpointError) as err:
        save_checkpoint(tmp_path / "latest.pt", model=model, cfg=cfg, step=4)
    assert "latest.pt" in str(err.value) and "No space left" in str(err.value)
    assert ck.read_bytes() == before and not list(tmp_path.glob("*.tmp"))
    assert load_checkpoint(ck)["step"] == 3


def test_table_assembles_table_one_from_results_files(tiny_data, tmp_path, capsys):
    cfg = load_config("tiny", [f"data.root={tiny_data}"])
    ck = save_checkpoint(tmp_path / "m.pt", model=build_model(cfg), cfg=cfg)
    assert main(["-q", "eval", str(ck), "--data", str(tiny_data), "--out", str(tmp_path / "ev"), "--max-frames", "6"]) == 0
    capsys.readouterr()
    assert main(["-q", "table", f"a={tmp_path / 'ev'}", f"b={tmp_path / 'ev' / 'results.json'}", "--ref", "a", "--n-boot", "20"]) == 0
    out = capsys.readouterr().out
    assert "global sort" in out and "local sort" in out and "| b |" in out and "MB/frame" in out
    assert "| b | +0.00 [+0.00, +0.00]" in out  # a row against itself
    assert "a ranks " in out and "within noise of b +0.00 [+0.00, +0.00]" in out
    assert main(["-q", "table", f"a={tmp_path / 'ev'}", "--ref", "zz"]) == 2
    ev = str(tmp_path / "ev")
    # several seeds per row, and the ego-side latency of a benchmark JSON as a column
    res = json.loads((tmp_path / "ev" / "results.json").read_text())
    bench = tmp_path / "bench.json"
    bench.write_text(json.dumps({"b (auto)": {"ego_side_ms": 12.34}, "c (auto)": {"ego_side_ms": 1.0}}))
    capsys.readouterr()
    assert main(["-q", "table", f"a={ev}", f"b={ev},{ev}", "--ref", "a", "--latency", str(bench), "--n-boot", "20"]) == 0
    out = capsys.readouterr().out
    ap7 = 100 * res["async"]["ap"]["0.7"]["global"]
    assert "ego-side ms" in out and "local sort: per-frame" not in out  # several seeds: only the one table
    assert f"| b | 2 | " in out and f"| {ap7:.2f} (" in out and "| 12 | +0.00 [+0.00, +0.00] | +0.00 [+0.00, +0.00] |" in out
    assert "| a | 1 | " in out and " | - | - | - |" in out  # the reference: no latency entry, no difference
    capsys.readouterr()
    assert main(["-q", "table", f"a={ev},{ev}", f"b={ev},{ev},{ev}", "--ref", "a", "--n-boot", "20"]) == 0  # 2 seeds against 3
    assert "| b | 3 | " in capsys.readouterr().out
    bench.write_text(json.dumps({"a (fp32)": {"ego_side_ms": 1}, "a (bf16)": {"ego_side_ms": 2}}))
    assert main(["-q", "table", f"a={ev}", "--latency", str(bench)]) == 2
    assert "several entries for 'a'" in capsys.readouterr().err
    # compare over several seeds: the same results twice per side give a zero mean difference
    capsys.readouterr()
    assert main(["-q", "compare", f"{ev},{ev}", f"{ev},{ev},{ev}", "--n-boot", "20"]) == 0
    out = capsys.readouterr().out
    assert "mean of 2 seeds" in out and "mean of 3 seeds" in out and "| 0.7 | global |" in out and "+0.00 | [+0.00, +0.00] | no |" in out
    assert "| flip rate % (lower is steadier) | - |" in out  # eval now writes per-scenario stability counts
