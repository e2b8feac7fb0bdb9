"""The package as a user gets it: a wheel built from this checkout, installed (not editable) into
a fresh virtual environment, simulates, trains and evaluates ``tiny`` from another folder, with
the shipped configs found inside the installed package."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import sysconfig
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def _run(cmd, cwd, env=None, timeout=600):
    res = subprocess.run([str(c) for c in cmd], cwd=cwd, env=env, capture_output=True, text=True, timeout=timeout)
    assert res.returncode == 0, f"{' '.join(map(str, cmd))}\n{res.stdout[-3000:]}\n{res.stderr[-3000:]}"
    return res.stdout


def test_a_wheel_installed_in_a_fresh_venv_trains_and_evaluates_tiny(tmp_path):
    # build from a copy of what the wheel is made of, so the checkout gets no build/ folder
    src = tmp_path / "src_copy"
    src.mkdir()
    for name in ("pyproject.toml", "README.md"):
        shutil.copy(REPO / name, src / name)
    shutil.copytree(REPO / "src", src / "src", ignore=shutil.ignore_patterns("__pycache__", "*.egg-info"))
    wheels = tmp_path / "wheels"
    _run([sys.executable, "-m", "pip", "wheel", str(src), "--no-deps", "--no-build-isolation", "-q", "-w", wheels], tmp_path)
    wheel = next(wheels.glob("world4v2x-*.whl"))
    venv = tmp_path / "venv"
    _run([sys.executable, "-m", "venv", "--without-pip", venv], tmp_path)
    py = venv / "bin" / "python"
    _run([sys.executable, "-m", "pip", "--python", py, "install", "--no-deps", "-q", wheel], tmp_path)
    # the dependencies (torch, numpy, ...) come from this environment's site-packages, appended to
    # the new one's path; its own .pth files (the editable install of this checkout) are not read
    site = Path(_run([py, "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"], tmp_path).strip())
    (site / "deps.pth").write_text(sysconfig.get_paths()["purelib"] + "\n")
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV")}
    env["OMP_NUM_THREADS"] = "2"
    where = _run([py, "-c", "import world4v2x.config as c; print(c.__file__); print(c.CONFIG_DIR)"], elsewhere, env)
    module, config_dir = where.split()
    assert module.startswith(str(venv)) and config_dir.startswith(str(venv)), where
    assert (Path(config_dir) / "tiny.yaml").is_file() and (Path(config_dir) / "demo.yaml").is_file()
    cli = venv / "bin" / "world4v2x"
    _run([cli, "-q", "simulate", "--out", "data", "--preset", "tiny", "--seed", "5"], elsewhere, env)
    _run([cli, "-q", "train", "tiny", "--out", "run", "data.root=data", "train.max_steps=2", "train.eval_every=0"],
         elsewhere, env)
    _run([cli, "-q", "eval", "run", "--data", "data", "--max-frames", "3", "--out", "ev"], elsewhere, env)
    assert (elsewhere / "ev" / "results.json").is_file() and (elsewhere / "ev" / "eval.yaml").is_file()
