import subprocess
import sys

import pytest

from world4v2x.cli import main


def test_help_lists_commands(capsys):
    with pytest.raises(SystemExit):
        main(["--help"])
    out = capsys.readouterr().out
    for cmd in ("simulate", "prepare", "show-frame", "train", "eval", "demo"):
        assert cmd in out
    with pytest.raises(SystemExit):
        main(["simulate", "--help"])
    assert "opv2v-like" in capsys.readouterr().out


def test_simulate_prepare_show_frame(tmp_path, capsys):
    root = tmp_path / "d"
    assert main(["-q", "simulate", "--out", str(root), "--preset", "tiny", "--scenarios", "1", "--frames", "3", "--seed", "4"]) == 0
    assert len(list((root / "train").iterdir())) == 1 and len(list((root / "test").iterdir())) == 1
    assert main(["-q", "prepare", str(root)]) == 0
    assert len(list(root.rglob("*.npz"))) == len(list(root.rglob("*.pcd")))
    png = tmp_path / "f.png"
    assert main(["show-frame", str(root), "--split", "test", "--frame", "1", "--config", "tiny", "--out", str(png)]) == 0
    assert png.stat().st_size > 10_000 and png.read_bytes()[:4] == b"\x89PNG"
    assert main(["show-frame", str(root), "--frame", "99", "--config", "tiny"]) == 2
    assert "outside" in capsys.readouterr().err


def test_bad_config_is_a_clear_error(tmp_path, capsys):
    bad = tmp_path / "bad.yaml"
    bad.write_text("name: x\nmodel: {cdr: {stepz: 3}}\n")
    assert main(["train", str(bad)]) == 2
    err = capsys.readouterr().err
    assert "bad.yaml" in err and "model.cdr.stepz" in err
    assert main(["train", "demo", "train.lr=abc"]) == 2
    assert "train.lr" in capsys.readouterr().err


def test_console_script_entry_point():
    r = subprocess.run([sys.executable, "-m", "world4v2x.cli", "--help"], capture_output=True, text=True)
    assert r.returncode == 0 and "world4v2x" in r.stdout
