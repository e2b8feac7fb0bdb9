"""Bad input through the command line with loader workers on: an error raised while a DataLoader
worker reads a frame reaches the user as the reader's own one line (file, field, what was
expected), exit code 2, no traceback; ``--verbose`` adds the worker's traceback. Dataset-level
requirements fail when the split is opened, before the first frame. Outputs are never replaced
without ``--force``; numeric arguments are range-checked where they are parsed."""

from __future__ import annotations

import json
import multiprocessing
import shutil
from pathlib import Path

import numpy as np
import pytest

from world4v2x.cli import main, unwrap_worker_error
from world4v2x.config import load_config
from world4v2x.data.dataset import DatasetError
from world4v2x.engine.checkpoint import save_checkpoint
from world4v2x.models import build_model

from test_bad_input_files import PCD_CASES, YAML_CASES, _meta, _pcd  # noqa: E402  (the same cases, via the CLI)


@pytest.fixture(scope="module")
def tiny_ckpt(tiny_data, tmp_path_factory):
    cfg = load_config("tiny", [f"data.root={tiny_data}"])
    return save_checkpoint(tmp_path_factory.mktemp("ck") / "m.pt", model=build_model(cfg), cfg=cfg)


def _test_copy(tiny_data, tmp_path) -> tuple[Path, Path, str]:
    """The tiny test split copied; (root, first scenario folder, the stem of its frame 1)."""
    root = tmp_path / "d"
    shutil.copytree(tiny_data / "test", root / "test")
    scn = sorted(p for p in (root / "test").iterdir() if p.is_dir())[0]
    stem = sorted(p.stem for p in next(d for d in scn.iterdir() if d.is_dir()).glob("*.yaml"))[1]
    return root, scn, stem


def _agents(scn: Path):
    return [d for d in scn.iterdir() if d.is_dir()]


def _damage_pcd_count(scn, stem):
    for d in _agents(scn):
        p = d / f"{stem}.pcd"
        p.write_bytes(p.read_bytes().replace(b"\nPOINTS ", b"\nPOINTS 9", 1))
    return ".pcd", "header disagrees with itself"


def _damage_pcd_nan(scn, stem):
    from world4v2x.io import write_pcd

    for d in _agents(scn):
        write_pcd(d / f"{stem}.pcd", np.array([[1, 2, np.nan, 0.5], [1, 2, 3, 0.5]], np.float32))
    return ".pcd", "NaN or infinite coordinates"


def _damage_yaml_type(scn, stem):
    for d in _agents(scn):
        p = d / f"{stem}.yaml"
        p.write_text(p.read_text().replace("lidar_pose:", "lidar_pose: abc\nold_pose:", 1))
    return ".yaml", "'lidar_pose' must be 6 numbers"


def _damage_yaml_syntax(scn, stem):
    for d in _agents(scn):
        (d / f"{stem}.yaml").write_text("lidar_pose: [1, 2\n")
    return ".yaml", "not valid YAML"


def _damage_speed(scn, stem):
    for d in _agents(scn):
        p = d / f"{stem}.yaml"
        text = p.read_text()
        p.write_text("\n".join(ln for ln in text.splitlines() if not ln.startswith("ego_speed:")) + "\nego_speed: fast\n")
    return ".yaml", "'ego_speed' must be a finite number"


def _damage_cache(scn, stem):
    for d in _agents(scn):
        (d / f"{stem}.npz").write_bytes(b"not a zip archive")
    return ".npz", "broken cache file"


DAMAGE = {"pcd_count": _damage_pcd_count, "pcd_nan": _damage_pcd_nan, "yaml_type": _damage_yaml_type,
          "yaml_syntax": _damage_yaml_syntax, "ego_speed": _damage_speed, "cache": _damage_cache}


@pytest.mark.parametrize("case", list(DAMAGE))
def test_a_reader_error_in_a_loader_worker_is_one_line(tiny_data, tiny_ckpt, tmp_path, capsys, case):
    root, scn, stem = _test_copy(tiny_data, tmp_path)
    suffix, match = DAMAGE[case](scn, stem)
    args = ["eval", str(tiny_ckpt), "--data", str(root), "--setting", "sync", "--out", str(tmp_path / "ev"),
            "train.num_workers=1"]
    rc = main(["-q", *args])
    err = capsys.readouterr().err
    assert rc == 2, err
    assert err.count("\n") == 1 and "Traceback" not in err and "DataLoader worker" not in err, err
    assert f"{stem}{suffix}" in err and match in err, err
    assert not (tmp_path / "ev" / "results.json").exists()
    # the worker is stopped with the error, not left to the garbage collector (a 5 s join later)
    assert not multiprocessing.active_children()
    # --verbose: the same error with the worker's traceback
    with pytest.raises(DatasetError):
        main(["-q", "-v", *args])
    assert "in the loader worker" in capsys.readouterr().err


def _eval_with_a_worker(ckpt, root, out):
    return ["-q", "eval", str(ckpt), "--data", str(root), "--setting", "sync", "--out", str(out), "train.num_workers=1"]


@pytest.mark.parametrize("case", range(len(PCD_CASES)))
def test_every_bad_pcd_case_through_the_cli_with_a_worker(tiny_data, tiny_ckpt, tmp_path, capsys, case):
    """Each PCD case of test_bad_input_files, met in a loader worker: one line, exit 2."""
    kw, body, match = PCD_CASES[case]
    root, scn, stem = _test_copy(tiny_data, tmp_path)
    for d in _agents(scn):
        _pcd(d / f"{stem}.pcd", body=body if body is not None else b"1 2 3 0\n4 5 6 65536\n", **kw)
    rc = main(_eval_with_a_worker(tiny_ckpt, root, tmp_path / "ev"))
    err = capsys.readouterr().err
    assert rc == 2 and err.count("\n") == 1 and "Traceback" not in err, err
    assert f"{stem}.pcd" in err and match in err, err


@pytest.mark.parametrize("case", range(len(YAML_CASES)))
def test_every_bad_frame_yaml_case_through_the_cli_with_a_worker(tiny_data, tiny_ckpt, tmp_path, capsys, case):
    """Each frame-yaml case of test_bad_input_files, met in a loader worker: one line, exit 2."""
    change, match = YAML_CASES[case]
    root, scn, stem = _test_copy(tiny_data, tmp_path)
    bad = _meta(tmp_path, change).read_text()
    for d in _agents(scn):
        (d / f"{stem}.yaml").write_text(bad)
    rc = main(_eval_with_a_worker(tiny_ckpt, root, tmp_path / "ev"))
    err = capsys.readouterr().err
    assert rc == 2 and err.count("\n") == 1 and "Traceback" not in err, err
    assert f"{stem}.yaml" in err and match in err, err


def test_unwrap_keeps_a_plain_error_and_reads_a_wrapped_one():
    assert unwrap_worker_error(DatasetError("a.pcd: bad")) == ("a.pcd: bad", None)
    wrapped = DatasetError("Caught DatasetError in DataLoader worker process 0.\nOriginal Traceback (most recent call "
                           "last):\n  File \"x.py\", line 1, in f\n    raise DatasetError(msg)\n"
                           "world4v2x.data.dataset.DatasetError: /d/000068.yaml: 'lidar_pose' must be 6 numbers\n")
    msg, tb = unwrap_worker_error(wrapped)
    assert msg == "/d/000068.yaml: 'lidar_pose' must be 6 numbers" and "x.py" in tb


@pytest.mark.parametrize("gt", ["all"])
def test_gt_all_without_world_state_fails_before_the_first_frame(tiny_data, tiny_ckpt, tmp_path, capsys, monkeypatch, gt):
    root, scn, _ = _test_copy(tiny_data, tmp_path)
    (scn / "world_state.json").unlink()
    from world4v2x.data import dataset as ds_mod

    read = []
    monkeypatch.setattr(ds_mod.CoopDataset, "sample", lambda *a, **k: read.append(1))
    rc = main(["-q", "eval", str(tiny_ckpt), "--data", str(root), "--gt", gt, "--out", str(tmp_path / "ev"),
               "train.num_workers=1"])
    err = capsys.readouterr().err
    assert rc == 2 and err.count("\n") == 1 and "no world_state.json" in err and scn.name in err, err
    assert not read  # refused at open: no frame was read
    (scn / "world_state.json").write_text("{broken")
    rc = main(["-q", "eval", str(tiny_ckpt), "--data", str(root), "--gt", gt, "--out", str(tmp_path / "ev")])
    err = capsys.readouterr().err
    assert rc == 2 and "world_state.json: unreadable world-state file" in err and not read


@pytest.mark.parametrize("args, match", [
    (["eval", "CK", "--data", "D", "--max-frames", "-1"], "--max-frames: expected an integer >= 0, got -1"),
    (["sweep", "CK", "--data", "D", "--kind", "delay", "--max-frames", "x"], "--max-frames: expected an integer >= 0"),
    (["simulate", "--out", "O", "--scenarios", "0"], "--scenarios: expected an integer >= 1, got 0"),
    (["simulate", "--out", "O", "--frames", "-5"], "--frames: expected an integer >= 1"),
    (["simulate", "--out", "O", "--workers", "0"], "--workers: expected an integer >= 1"),
    (["simulate", "--out", "O", "--seed", "-1"], "--seed: expected an integer >= 0"),
    (["show-frame", "D", "--frame", "-2"], "--frame: expected an integer >= 0"),
    (["train", "tiny", "--max-minutes", "0"], "--max-minutes: expected a positive finite number"),
    (["train", "tiny", "--max-minutes", "nan"], "--max-minutes: expected a positive finite number"),
    (["compare", "A", "B", "--n-boot", "0"], "--n-boot: expected an integer >= 1"),
    (["bandwidth", "CK", "--max-frames", "-4"], "--max-frames: expected an integer >= 0"),
    (["demo", "--sweep-frames", "-1"], "--sweep-frames: expected an integer >= 0"),
    (["demo", "--workers", "0"], "--workers: expected an integer >= 1"),
])
def test_numeric_arguments_are_range_checked(tmp_path, capsys, args, match):
    with pytest.raises(SystemExit) as ex:
        main(["-q", *args])
    err = capsys.readouterr().err
    assert ex.value.code == 2 and match in err and err.count("\n") == 1, err
    assert not (Path("O").exists())


def _results(tmp_path, tiny_data, tiny_ckpt, capsys) -> Path:
    ev = tmp_path / "ev"
    assert main(["-q", "eval", str(tiny_ckpt), "--data", str(tiny_data), "--out", str(ev), "--max-frames", "4"]) == 0
    capsys.readouterr()
    return ev


def test_no_command_replaces_results_without_force(tiny_data, tiny_ckpt, tmp_path, capsys):
    ev = _results(tmp_path, tiny_data, tiny_ckpt, capsys)
    before = (ev / "results.json").read_bytes()
    common = ["--data", str(tiny_data), "--max-frames", "2"]
    runs = {
        "eval": ["eval", str(tiny_ckpt), *common, "--out", str(ev)],
        "sweep": ["sweep", str(tiny_ckpt), *common, "--kind", "delay", "--out", str(ev)],
        "bandwidth": ["bandwidth", str(tiny_ckpt), *common, "--out", str(ev)],
    }
    (ev / "sweep_delay.json").write_text("{}")
    (ev / "bandwidth.json").write_text("{}")
    for cmd, args in runs.items():
        rc = main(["-q", *args])
        err = capsys.readouterr().err
        assert rc == 2 and "already holds results" in err and "--force" in err and err.count("\n") == 1, (cmd, err)
    assert (ev / "results.json").read_bytes() == before
    assert (ev / "sweep_delay.json").read_text() == "{}" and (ev / "bandwidth.json").read_text() == "{}"
    # compare --json
    out = tmp_path / "cmp.json"
    out.write_text("mine")
    assert main(["-q", "compare", str(ev), str(ev), "--n-boot", "10", "--json", str(out)]) == 2
    assert "already exists" in capsys.readouterr().err and out.read_text() == "mine"
    assert main(["-q", "compare", str(ev), str(ev), "--n-boot", "10", "--json", str(out), "--force"]) == 0
    assert "sync" in json.loads(out.read_text())
    # the main job
    (tmp_path / "demo").mkdir()
    (tmp_path / "demo" / "report.md").write_text("old")
    capsys.readouterr()
    assert main(["-q", "demo", "--out", str(tmp_path / "demo"), "--data", str(tiny_data)]) == 2
    assert "already holds results (report.md)" in capsys.readouterr().err
    assert (tmp_path / "demo" / "report.md").read_text() == "old"
    # with --force the evaluation replaces its own results
    assert main(["-q", *runs["eval"], "--force"]) == 0
    assert json.loads((ev / "results.json").read_text())["sync"]["frames"] == 2
