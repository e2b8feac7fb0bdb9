"""A real training process killed with SIGKILL at random points -- once while it writes a
checkpoint -- and resumed each time ends with exactly the weights of an uninterrupted run."""

import os
import signal
import subprocess
import sys
import textwrap
import time

import numpy as np
import torch

from world4v2x.config import load_config
from world4v2x.engine.checkpoint import load_checkpoint
from world4v2x.engine.train import train

STEPS = 12


def _overrides(root):
    return [f"data.root={root}", f"train.max_steps={STEPS}", "train.ckpt_every=2", "train.eval_every=0",
            "train.num_workers=0"]


HARNESS = textwrap.dedent('''
    import sys, time
    from pathlib import Path
    import torch
    import world4v2x.engine.checkpoint as ck
    marker = Path(sys.argv[1])
    real_save = torch.save

    def slow_save(obj, f, *a, **k):  # writes the temporary file, then lingers before the rename
        real_save(obj, f, *a, **k)
        if str(f).endswith(".pt.tmp") and not marker.exists():
            marker.write_text(str(f))
            time.sleep(5.0)

    ck.torch.save = slow_save
    from world4v2x.cli import main
    sys.exit(main(sys.argv[2:]))
''')


def _start(harness, marker, args):
    # the same thread count as the uninterrupted in-process run: reductions then add up in the same order
    env = dict(os.environ, OMP_NUM_THREADS=str(torch.get_num_threads()))
    return subprocess.Popen([sys.executable, str(harness), str(marker), "-q", *args], env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)


def test_kill_minus_nine_at_random_points_then_resume_is_exact(tiny_data, tmp_path):
    cfg = load_config("tiny", _overrides(tiny_data))
    train(cfg, tmp_path / "clean", progress=False)
    want = load_checkpoint(tmp_path / "clean" / "latest.pt")

    harness = tmp_path / "harness.py"
    harness.write_text(HARNESS)
    run = tmp_path / "killed"
    rng = np.random.default_rng(7)
    first = ["train", "tiny", *_overrides(tiny_data), "--out", str(run)]
    again = ["train", "--resume", str(run)]
    kills, during_write = 0, 0
    # kill 1: while the first checkpoint write is between its temporary file and the rename
    marker = tmp_path / "writing-1"
    p = _start(harness, marker, first)
    deadline = time.time() + 120
    while not marker.exists() and p.poll() is None and time.time() < deadline:
        time.sleep(0.01)
    assert marker.exists(), p.stderr.read().decode()[-2000:]
    p.send_signal(signal.SIGKILL)
    p.wait()
    kills += 1
    during_write += 1
    assert (run / "latest.pt.tmp").exists() and not (run / "latest.pt").exists()
    # kills 2..4: at random moments of resumed runs (some before the first step, some mid-training)
    for k in range(3):
        p = _start(harness, tmp_path / f"never-{k}", again if (run / "latest.pt").exists() else first + ["--force"])
        time.sleep(float(rng.uniform(2.0, 6.0)))
        if p.poll() is None:
            p.send_signal(signal.SIGKILL)
            kills += 1
        p.wait()
    # and a last resume that is left to finish
    args = again if (run / "latest.pt").exists() else first + ["--force"]
    p = _start(harness, tmp_path / "never-last", args)
    _, err = p.communicate(timeout=300)
    assert p.returncode == 0, err.decode()[-2000:]
    got = load_checkpoint(run / "latest.pt")
    assert kills >= 3 and during_write == 1
    assert got["step"] == want["step"] == STEPS
    for name, w in want["model"].items():
        torch.testing.assert_close(got["model"][name], w, atol=0, rtol=0, msg=name)
