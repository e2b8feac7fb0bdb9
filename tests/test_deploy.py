"""The deployment path: the ONNX agent and ego graphs, the ONNX Runtime backend, int8.

Parity is checked against the PyTorch model frame by frame with the memory streamed (tiny and
demo presets), through ``eval --backend onnxruntime`` (the same AP) and ``StreamingDetector``
with one and three agents (the agent count and the pillar count are free in the graphs).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

pytest.importorskip("onnxruntime")
import onnx  # noqa: E402

from world4v2x.api import StreamingDetector  # noqa: E402
from world4v2x.cli import main  # noqa: E402
from world4v2x.config import load_config  # noqa: E402
from world4v2x.data import CoopDataset, StreamDataset, collate  # noqa: E402
from world4v2x.deploy import ExportError  # noqa: E402
from world4v2x.deploy.onnx_export import export_onnx, read_manifest  # noqa: E402
from world4v2x.deploy.runtime import OnnxRuntimeModel  # noqa: E402
from world4v2x.engine.checkpoint import save_checkpoint  # noqa: E402
from world4v2x.engine.inference import load_trained  # noqa: E402
from world4v2x.eval import frame_bytes  # noqa: E402
from world4v2x.models import build_model  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
BOX_TOL, SCORE_TOL = 1e-3, 1e-4  # metres / radians and score units: fp32 rounding of two runtimes
FP32 = ["compute.precision=fp32"]  # ONNX Runtime runs fp32; PyTorch would pick bf16 on an AMX CPU


def _random_stats(model: torch.nn.Module) -> None:
    """Non-trivial BatchNorm statistics, so the folded pillar net and the convolutions are exercised."""
    g = torch.Generator().manual_seed(1)
    for mod in model.modules():
        if isinstance(mod, (torch.nn.BatchNorm1d, torch.nn.BatchNorm2d)):
            mod.running_mean.copy_(torch.rand(mod.running_mean.shape, generator=g) * 0.4 - 0.2)
            mod.running_var.copy_(torch.rand(mod.running_var.shape, generator=g) * 1.5 + 0.5)


@pytest.fixture(scope="module")
def tiny_model(tiny_data, tmp_path_factory):
    """A tiny World4V2X (SOM, TCE, CDR) with the shipped inference start (no noise), its graphs."""
    torch.manual_seed(0)
    cfg = load_config("tiny", [f"data.root={tiny_data}", "model.cdr.inference_noise=false"])
    model = build_model(cfg)
    _random_stats(model)
    folder = tmp_path_factory.mktemp("onnx")
    ck = save_checkpoint(folder / "m.pt", model=model, cfg=cfg)
    export_onnx(ck, folder / "m.onnx")
    return ck, folder / "m.onnx"


def _assert_same_detections(a, b, where: str) -> None:
    """(boxes (K, 7), scores (K,)) of two runtimes: the same top-k, up to fp32 rounding (ties in
    the ranking may swap: boxes are matched by score)."""
    (ba, sa), (bb, sb) = [(np.asarray(x, np.float64), np.asarray(y, np.float64)) for x, y in (a, b)]
    assert ba.shape == bb.shape and sa.shape == sb.shape, where
    oa, ob = np.argsort(-sa, kind="stable"), np.argsort(-sb, kind="stable")
    assert np.abs(sa[oa] - sb[ob]).max(initial=0) < SCORE_TOL, where
    for i in range(len(sa)):
        near = np.abs(sb - sa[i]) < SCORE_TOL
        assert np.abs(bb[near] - ba[i]).max(axis=1).min() < BOX_TOL, f"{where}: box {i}"


def test_export_writes_two_checked_graphs_and_a_manifest(tiny_model):
    ck, folder = tiny_model
    man = read_manifest(folder)
    assert man["graphs"]["agent"]["inputs"] == ["pillars", "coords", "counts", "send_threshold"]
    assert man["memory"] == ["hidden_0", "hidden_1", "recon"]
    assert man["graphs"]["ego"]["outputs"] == ["boxes", "scores", "hidden_0_out", "hidden_1_out", "recon_out"]
    for name in ("agent.onnx", "ego.onnx"):
        graph = onnx.load(str(folder / name))
        onnx.checker.check_model(graph, full_check=True)
        dims = {i.name: [d.dim_param or d.dim_value for d in i.type.tensor_type.shape.dim] for i in graph.graph.input}
        free = dims["pillars"][0] if name == "agent.onnx" else dims["x"][0]
        assert isinstance(free, str), f"{name}: the pillar / agent dimension is not dynamic: {dims}"


def test_onnxruntime_streams_the_tiny_split_like_pytorch(tiny_model, tiny_data):
    ck, folder = tiny_model
    model, cfg, _ = load_trained(ck, FP32, device="cpu")
    ort = OnnxRuntimeModel(model, cfg, folder)
    ds = StreamDataset(CoopDataset(cfg.data, cfg.wild, "test", root=tiny_data), cfg, cfg.wild)
    model.reset()
    ort.reset()
    agents, pillars = set(), set()
    for i in range(len(ds)):
        fin = ds[i]
        batch = collate([fin])
        ref, got = model.step(batch), ort.step(batch)
        _assert_same_detections(model.decode(ref)[0], ort.decode(got)[0], f"frame {i}")
        assert frame_bytes(got.messages[0]) == frame_bytes(ref.messages[0]) > 0 or len(fin.pillars) == 1
        agents.add(len(fin.pillars))
        pillars.add(len(fin.pillars[0][0]))
    assert len(ds) >= 6 and len(pillars) > 1, "the split must vary the pillar count"


def test_the_memory_is_what_carries_the_frames(tiny_model, tiny_data):
    """The ego graph's memory in/out is the world memory: frame 2 with frame 1's memory differs
    from frame 2 with a zero memory, and matches PyTorch only with the carried one."""
    ck, folder = tiny_model
    model, cfg, _ = load_trained(ck, FP32, device="cpu")
    ort = OnnxRuntimeModel(model, cfg, folder)
    ds = StreamDataset(CoopDataset(cfg.data, cfg.wild, "test", root=tiny_data), cfg, cfg.wild)
    b0, b1 = collate([ds[0]]), collate([ds[1]])
    assert not bool(b1.scenario_start[0])
    model.reset()
    ort.reset()
    model.step(b0)
    ort.step(b0)
    ref = model.decode(model.step(b1))[0]
    carried = ort.decode(ort.step(b1))[0]
    ort.reset()
    fresh = ort.decode(ort.step(b1))[0]
    _assert_same_detections(ref, carried, "carried memory")
    assert np.abs(np.sort(fresh[1].numpy()) - np.sort(carried[1].numpy())).max() > SCORE_TOL


@pytest.mark.parametrize("agents", [1, 3])
def test_streaming_detector_backends_agree_for_any_number_of_agents(tiny_model, agents):
    ck, folder = tiny_model
    rng = np.random.default_rng(agents)
    clouds = [np.c_[rng.uniform([-25, -12, -2.5], [25, 12, 0.5], (3000, 3)), rng.random(3000)].astype(np.float32)
              for _ in range(agents)]
    poses = [[0, 0, 0, 0, 0, 0], [4, 2, 0, 0, 15, 0], [-6, -1, 0, 0, -30, 0]][:agents]
    torch_det = StreamingDetector(ck, overrides=FP32)
    ort_det = StreamingDetector(ck, overrides=FP32, backend="onnxruntime", onnx_dir=folder)
    for step in range(2):  # the second frame reads the first one's memory
        moved = [np.asarray(p, float) + [1.5 * step, 0, 0, 0, 0, 0] for p in poses]
        _assert_same_detections(torch_det.detect_arrays(clouds, moved), ort_det.detect_arrays(clouds, moved),
                                f"{agents} agents, step {step}")


def test_a_model_without_memory_exports_and_streams(tiny_data, tmp_path):
    """Model 3 (no TCE): the ego graph has no memory, and no use for the ego motion."""
    torch.manual_seed(3)
    cfg = load_config("tiny", [f"data.root={tiny_data}", "model.tce.enabled=false", "model.cdr.enabled=false"])
    model = build_model(cfg)
    _random_stats(model)
    ck = save_checkpoint(tmp_path / "m3.pt", model=model, cfg=cfg)
    man = export_onnx(ck, tmp_path / "m3.onnx")
    assert man["memory"] == [] and {"x", "t"} <= set(man["graphs"]["ego"]["inputs"]) and "motion" not in man["graphs"]["ego"]["inputs"]
    model, cfg, _ = load_trained(ck, FP32, device="cpu")
    ort = OnnxRuntimeModel(model, cfg, tmp_path / "m3.onnx")
    ds = StreamDataset(CoopDataset(cfg.data, cfg.wild, "test", root=tiny_data), cfg, cfg.wild)
    for i in range(3):
        batch = collate([ds[i]])
        _assert_same_detections(model.decode(model.step(batch))[0], ort.decode(ort.step(batch))[0], f"frame {i}")


def _exports_and_streams_like_pytorch(tiny_data, tmp_path, name, overrides, seed, frames=3):
    """A tiny model with ``overrides`` (random weights), exported and streamed by ONNX Runtime
    for ``frames`` frames: the same detections as PyTorch, frame by frame."""
    torch.manual_seed(seed)
    cfg = load_config("tiny", [f"data.root={tiny_data}", "model.cdr.inference_noise=false", *overrides])
    model = build_model(cfg)
    _random_stats(model)
    ck = save_checkpoint(tmp_path / f"{name}.pt", model=model, cfg=cfg)
    export_onnx(ck, tmp_path / f"{name}.onnx")
    model, cfg, _ = load_trained(ck, FP32, device="cpu")
    ort = OnnxRuntimeModel(model, cfg, tmp_path / f"{name}.onnx")
    ds = StreamDataset(CoopDataset(cfg.data, cfg.wild, "test", root=tiny_data), cfg, cfg.wild)
    for i in range(frames):
        batch = collate([ds[i]])
        _assert_same_detections(model.decode(model.step(batch))[0], ort.decode(ort.step(batch))[0], f"frame {i}")


def test_the_ego_graph_feeds_back_the_fused_map_where_the_model_does(tiny_data, tmp_path):
    """``model.tce.feedback: fused``: the graph's memory output is X^, streamed like PyTorch."""
    _exports_and_streams_like_pytorch(tiny_data, tmp_path, "fused", ["model.tce.feedback=fused"], seed=4, frames=4)


def test_the_agent_graph_sends_the_measured_observability_where_the_model_does(tiny_data, tmp_path):
    """``model.som.measured``: the agent graph's mask is M * O from its own pillars (and threshold
    0 still sends every cell, those the measured mask zeroes too), streamed like PyTorch."""
    _exports_and_streams_like_pytorch(tiny_data, tmp_path, "measured", ["model.som.measured=true"], seed=5)


def test_eval_backend_onnxruntime_gives_the_same_ap(tiny_model, tiny_data, tmp_path, capsys):
    ck, folder = tiny_model
    assert folder == Path(ck).with_name("m.onnx")  # the default place: found without --onnx
    outs = {}
    for backend in ("torch", "onnxruntime"):
        out = tmp_path / backend
        assert main(["-q", "eval", str(ck), "--data", str(tiny_data), "--setting", "async", "--out", str(out),
                     "--backend", backend, *FP32]) == 0
        outs[backend] = json.loads((out / "results.json").read_text())["async"]
    assert outs["onnxruntime"]["model"]["backend"] == "onnxruntime"
    assert outs["torch"]["model"]["backend"] == "torch"
    for thr, ap in outs["torch"]["ap"].items():
        for order in ("local", "global"):
            assert abs(ap[order] - outs["onnxruntime"]["ap"][thr][order]) * 100 < 0.1, (thr, order)
    assert outs["torch"]["num_pred"] == outs["onnxruntime"]["num_pred"]


def test_the_shipped_demo_model_runs_the_same_in_onnxruntime(tmp_path):
    """checkpoints/demo/world4v2x.pt on demo-preset frames (the 0.8 m grid, 2-4 agents)."""
    from world4v2x.sim import simulate_dataset

    simulate_dataset(tmp_path / "d", "demo", scenarios=1, frames=3, seed=5, progress=False, splits=["test"])
    ck = ROOT / "checkpoints" / "demo" / "world4v2x.pt"
    export_onnx(ck, tmp_path / "onnx")
    model, cfg, _ = load_trained(ck, [f"data.root={tmp_path / 'd'}", *FP32], device="cpu")
    ort = OnnxRuntimeModel(model, cfg, tmp_path / "onnx")
    ds = StreamDataset(CoopDataset(cfg.data, cfg.wild, "test", root=tmp_path / "d"), cfg, cfg.wild)
    model.reset()
    ort.reset()
    for i in range(len(ds)):
        batch = collate([ds[i]])
        _assert_same_detections(model.decode(model.step(batch))[0], ort.decode(ort.step(batch))[0], f"demo frame {i}")


def test_int8_agent_graph_is_calibrated_on_training_frames_and_runs(tiny_model, tiny_data, tmp_path, capsys):
    ck, folder = tiny_model
    out = tmp_path / "q"
    assert main(["-q", "export-onnx", str(ck), "--out", str(out), "--int8", "--data", str(tiny_data),
                 "--calib-frames", "4"]) == 0
    man = read_manifest(out)
    assert man["graphs"]["agent_int8"]["calibration"]["agent_inputs"] >= 4
    ops = {n.op_type for n in onnx.load(str(out / "agent.int8.onnx")).graph.node}
    assert {"QuantizeLinear", "DequantizeLinear", "Conv"} <= ops
    model, cfg, _ = load_trained(ck, FP32, device="cpu")
    fp32, int8 = OnnxRuntimeModel(model, cfg, out), OnnxRuntimeModel(model, cfg, out, int8=True)
    ds = StreamDataset(CoopDataset(cfg.data, cfg.wild, "test", root=tiny_data), cfg, cfg.wild)
    fin = ds[0]
    pts, coords, counts = fin.pillars[0]
    x32, _ = fp32.agent_message(pts, coords, counts, ego=True)
    x8, _ = int8.agent_message(pts, coords, counts, ego=True)
    assert not np.array_equal(x32, x8)  # it is another graph ...
    assert np.abs(x8 - x32).mean() < 0.2 * np.abs(x32).mean()  # ... computing the same maps to int8 precision


def test_what_the_graphs_do_not_cover_is_refused_by_name(tiny_data, tmp_path, capsys):
    cfg = load_config("tiny", [f"data.root={tiny_data}", "model.comm.type=where2comm", "model.fusion=where2comm"])
    ck = save_checkpoint(tmp_path / "w2c.pt", model=build_model(cfg), cfg=cfg)
    with pytest.raises(ExportError, match="model.comm.type=where2comm"):
        export_onnx(ck, tmp_path / "o")
    noisy = load_config("tiny", [f"data.root={tiny_data}"])  # tiny keeps the seeded CDR start noise
    ck2 = save_checkpoint(tmp_path / "noisy.pt", model=build_model(noisy), cfg=noisy)
    assert main(["export-onnx", str(ck2), "--out", str(tmp_path / "o2")]) == 2
    assert "model.cdr.inference_noise=true" in capsys.readouterr().err


def test_graphs_of_another_checkpoint_are_refused_and_nothing_is_overwritten(tiny_model, tiny_data, tmp_path, capsys):
    ck, folder = tiny_model
    other = load_config("tiny", [f"data.root={tiny_data}", "model.cdr.inference_noise=false", "train.seed=7"])
    torch.manual_seed(7)
    ck2 = save_checkpoint(tmp_path / "other.pt", model=build_model(other), cfg=other)
    rc = main(["eval", str(ck2), "--data", str(tiny_data), "--backend", "onnxruntime", "--onnx", str(folder),
               "--out", str(tmp_path / "ev")])
    err = capsys.readouterr().err
    assert rc == 2 and "exported from another checkpoint" in err and "export-onnx" in err
    before = (folder / "ego.onnx").read_bytes()
    assert main(["export-onnx", str(ck), "--out", str(folder)]) == 2
    assert "already holds exported graphs" in capsys.readouterr().err
    assert (folder / "ego.onnx").read_bytes() == before
    assert main(["export-onnx", str(ck), "--out", str(tmp_path / "x"), "--int8"]) == 2
    assert "--data" in capsys.readouterr().err


def test_training_and_the_cli_never_import_the_onnx_extra():
    """The export and the runtime are optional: importing the trainer, the evaluation, the API
    and the CLI loads neither onnx nor onnxruntime."""
    import subprocess
    import sys

    code = ("import sys, world4v2x.engine.train, world4v2x.engine.evaluate, world4v2x.api, world4v2x.cli; "
            "sys.exit(sorted(m for m in sys.modules if m.split('.')[0] in ('onnx', 'onnxruntime')) != [])")
    assert subprocess.run([sys.executable, "-c", code]).returncode == 0


def test_int8_without_graphs_made_for_it_is_a_clear_error(tiny_model, tiny_data, tmp_path, capsys):
    ck, _ = tiny_model
    lone = tmp_path / "lone.pt"
    lone.write_bytes(Path(ck).read_bytes())
    rc = main(["eval", str(lone), "--data", str(tiny_data), "--backend", "onnxruntime", "--int8", "--out", str(tmp_path / "e")])
    err = capsys.readouterr().err
    assert rc == 2 and "no int8 graphs beside it" in err and "export-onnx" in err
    assert not (tmp_path / "e").exists()
