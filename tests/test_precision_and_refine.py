"""bf16 / fp32 agreement, the pillar net's scatter form, the CDR levers and the warm start."""

import dataclasses
import os
from pathlib import Path

import numpy as np
import pytest
import torch

from world4v2x import precision
from world4v2x.config import load_config
from world4v2x.data import ClipDataset, CoopDataset, collate_clips
from world4v2x.engine.checkpoint import init_from_checkpoint, save_checkpoint
from world4v2x.engine.train import ClipObjective
from world4v2x.models import build_model
from world4v2x.models.encoder.pointpillars import PillarVFE
from world4v2x.models.refine import UNetDenoiser


@pytest.fixture(scope="module")
def cfg_of(tiny_data):
    def make(*extra):
        return load_config("tiny", [f"data.root={tiny_data}", *extra])

    return make


@pytest.fixture(scope="module")
def steps(cfg_of):
    cfg = cfg_of()
    base = CoopDataset(cfg.data, dataclasses.replace(cfg.wild, setting="async"), "train")
    ds = ClipDataset(base, cfg)
    return collate_clips([ds[0], ds[1]])


def test_auto_precision_follows_the_hardware(monkeypatch):
    cpu = torch.device("cpu")
    monkeypatch.setattr(precision, "cpu_has_fast_bf16", lambda: False)
    assert not precision.use_bf16("auto", cpu) and precision.describe("auto", cpu) == "fp32"
    assert precision.use_bf16("bf16", cpu) and not precision.use_bf16("fp32", cpu)
    monkeypatch.setattr(precision, "cpu_has_fast_bf16", lambda: True)
    assert precision.use_bf16("auto", cpu)
    with pytest.raises(ValueError, match="precision must be one of"):
        precision.use_bf16("fp16", cpu)


def test_forced_bf16_without_fast_bf16_warns_once(monkeypatch, caplog):
    """bf16 asked for on a CPU without fast bf16 still runs in bf16 (the user's choice), but says
    once that it is slow there and that ``auto`` would pick fp32; ``auto`` and fp32 say nothing."""
    cpu = torch.device("cpu")
    monkeypatch.setattr(precision, "_WARNED_SLOW", set())
    monkeypatch.setattr(precision, "cpu_has_fast_bf16", lambda: False)
    with caplog.at_level("WARNING", logger=precision.__name__):
        assert not precision.use_bf16("auto", cpu) and not precision.use_bf16("fp32", cpu)
        assert not caplog.records
        assert precision.use_bf16("bf16", cpu) and precision.use_bf16("bf16", cpu)
    warned = [r.getMessage() for r in caplog.records]
    assert len(warned) == 1 and "amx_bf16" in warned[0] and "auto picks fp32" in warned[0]
    monkeypatch.setattr(precision, "_WARNED_SLOW", set())
    monkeypatch.setattr(precision, "cpu_has_fast_bf16", lambda: True)
    caplog.clear()
    with caplog.at_level("WARNING", logger=precision.__name__):
        assert precision.use_bf16("bf16", cpu)
    assert not caplog.records


def test_bf16_agrees_with_fp32(cfg_of, steps):
    """Same weights, same input: bf16 autocast outputs within a few % of fp32; the sensitive parts
    (mask, DDIM arithmetic, outputs) come back in fp32."""
    torch.manual_seed(0)
    m32 = build_model(cfg_of("compute.precision=fp32")).eval()
    m16 = build_model(cfg_of("compute.precision=bf16")).eval()
    m16.load_state_dict(m32.state_dict())
    m16.to(memory_format=torch.channels_last)
    state32 = state16 = None
    for b in steps:  # a clip: the memory is carried in both
        o32, o16 = m32(b, state32), m16(b, state16)
        state32, state16 = o32.state, o16.state
        for k, v in o32.maps.items():
            assert o16.maps[k].dtype == torch.float32
            rel = float((o16.maps[k] - v).detach().norm() / v.detach().norm().clamp(min=1e-6))
            assert rel < 0.05, (k, rel)
        assert o16.m_hat.dtype == torch.float32 and o16.recon.dtype == torch.float32
        assert not torch.equal(o16.maps["heatmap"], o32.maps["heatmap"])  # bf16 really ran


def test_bf16_training_step_is_finite(cfg_of, steps):
    torch.manual_seed(0)
    cfg = cfg_of("compute.precision=bf16", "model.cdr.denoise_loss_weight=0.5")
    model = build_model(cfg).train().to(memory_format=torch.channels_last)
    terms = ClipObjective(model, cfg)(steps)
    terms["total"].backward()
    assert all(torch.isfinite(v) for v in terms.values())
    assert all(p.grad is not None and torch.isfinite(p.grad).all() for p in model.parameters())
    assert all(p.grad.dtype == torch.float32 for p in model.parameters())


def test_pillar_net_scatter_equals_the_padded_formula():
    torch.manual_seed(0)
    vfe = PillarVFE(out_channels=16, voxel_size=(0.8, 0.8, 4.0), lidar_range=(-51.2, -25.6, -3.0, 51.2, 25.6, 1.0))
    for p in (vfe.norm.weight, vfe.norm.bias, vfe.norm.running_mean):
        p.data.normal_()
    vfe.norm.running_var.data.uniform_(0.5, 2.0)
    vfe.eval()
    n, t = 300, 16
    counts = torch.randint(0, t + 1, (n,))
    pts = torch.randn(n, t, 4) * 3
    pts[torch.arange(t)[None] >= counts[:, None]] = 0
    coords = torch.stack([torch.zeros(n, dtype=torch.long), torch.randint(0, 64, (n,)), torch.randint(0, 128, (n,))], 1)
    # the padded (P, T) formula written out: decorate, mask, linear, BN, ReLU, mask, max over T
    mask = (torch.arange(t)[None] < counts[:, None]).float()[..., None]
    xyz = pts[..., :3]
    mean = (xyz * mask).sum(1, keepdim=True) / counts.clamp(min=1).float()[:, None, None]
    centre = torch.stack([(coords[:, 2] + 0.5) * 0.8 - 51.2, (coords[:, 1] + 0.5) * 0.8 - 25.6,
                          torch.full((n,), -1.0)], 1)[:, None]
    feats = torch.cat([pts, xyz - mean, xyz - centre], -1) * mask
    ref = (torch.relu(vfe.norm(vfe.linear(feats).reshape(n * t, -1)).reshape(n, t, -1)) * mask).max(1).values
    # inference runs the folded form (BN in the linear layer, per-pillar terms out of the max)
    torch.testing.assert_close(vfe(pts, counts, coords), ref, atol=1e-5, rtol=1e-5)
    assert bool((vfe(pts, counts, coords)[counts == 0] == 0).all())  # an empty pillar stays 0
    # ... and under a bf16 autocast within bf16's rounding of the centre-relative product (these
    # random points lie metres outside their pillars, so that product is large; see the next test)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        torch.testing.assert_close(vfe(pts, counts, coords).float(), ref, atol=0.15, rtol=0.05)
    # training: the per-point form, BatchNorm with the statistics of the real points
    vfe.train()
    real = mask[..., 0].bool()
    z = vfe.linear(feats)[real]
    zn = (z - z.mean(0)) / torch.sqrt(z.var(0, unbiased=False) + vfe.norm.eps) * vfe.norm.weight + vfe.norm.bias
    dense = torch.zeros(n, t, zn.shape[1])
    dense[real] = torch.relu(zn)
    torch.testing.assert_close(vfe(pts, counts, coords), dense.max(1).values, atol=1e-4, rtol=1e-4)


def test_folded_pillar_net_is_exact_at_opv2v_coordinates():
    # far from the origin the per-pillar term K (Wp_xyz c) is ~100x the result: it must stay exact
    torch.manual_seed(1)
    vfe = PillarVFE(out_channels=32, voxel_size=(0.4, 0.4, 4.0), lidar_range=(-140.8, -40.0, -3.0, 140.8, 40.0, 1.0))
    vfe.norm.running_mean.data.normal_()
    vfe.norm.running_var.data.uniform_(0.5, 2.0)
    n, t = 200, 8
    coords = torch.stack([torch.zeros(n, dtype=torch.long), torch.randint(0, 200, (n,)), torch.randint(0, 704, (n,))], 1)
    counts = torch.randint(1, t + 1, (n,))
    centre = torch.stack([(coords[:, 2] + 0.5) * 0.4 - 140.8, (coords[:, 1] + 0.5) * 0.4 - 40.0, torch.full((n,), -1.0)], 1)
    pts = torch.cat([centre[:, None] + (torch.rand(n, t, 3) - 0.5) * torch.tensor([0.4, 0.4, 3.0]), torch.rand(n, t, 1)], -1)
    pts[torch.arange(t)[None] >= counts[:, None]] = 0
    # the reference: the per-point form with BatchNorm's running statistics, written out
    valid = torch.arange(t)[None] < counts[:, None]
    with torch.no_grad():
        pillar, slot = valid.nonzero(as_tuple=True)
        xyz = pts[pillar, slot][:, :3]
        mean = (pts[..., :3] * valid[..., None]).sum(1) / counts[:, None].float()
        f = torch.cat([pts[pillar, slot], xyz - mean[pillar], xyz - centre[pillar]], -1)
        y = torch.relu(torch.nn.functional.batch_norm(vfe.linear(f), vfe.norm.running_mean, vfe.norm.running_var,
                                                      vfe.norm.weight, vfe.norm.bias, False, 0.0, vfe.norm.eps))
        ref = torch.zeros(n, y.shape[1]).scatter_reduce(0, pillar[:, None].expand_as(y), y, "amax")
        vfe.eval()
        torch.testing.assert_close(vfe(pts, counts, coords), ref, atol=1e-4, rtol=1e-4)
        with torch.autocast("cpu", dtype=torch.bfloat16):  # far out, bf16 keeps its relative precision
            torch.testing.assert_close(vfe(pts, counts, coords), ref, atol=0.02, rtol=0.01)


def test_unet_denoiser_shapes_and_zero_start():
    net = UNetDenoiser(feat_channels=8, cond_channels=4, hidden_channels=8, levels=3, time_embed_dim=8)
    f, h, s = torch.randn(2, 8, 16, 32), torch.randn(2, 4, 16, 32), torch.tensor([1, 2])
    eo, ec = net(f, h, s)
    assert eo.shape == ec.shape == f.shape
    assert float(eo.detach().abs().max()) == 0 and float(ec.detach().abs().max()) == 0  # heads start at zero
    for head in (net.head_obs, net.head_occ):
        torch.nn.init.normal_(head.weight)
    eo2, _ = net(f, h * 2, s)
    assert not torch.allclose(net(f, h, s)[0], eo2)  # the belief reaches the output
    assert not torch.allclose(net(f, h, s)[0], net(f, h, torch.tensor([2, 1]))[0])  # and the step


@pytest.mark.parametrize("levels", [3, 4])
def test_unet_denoiser_runs_on_odd_grids(levels):
    """The OPV2V grid is 50 x 176 BEV cells: 25 x 88, then 13 x 44 after pooling. Every scale of
    x and of the belief must agree on any grid a config accepts, and the output keeps its size."""
    net = UNetDenoiser(feat_channels=4, cond_channels=3, hidden_channels=8, levels=levels, time_embed_dim=8)
    for hw in ((50, 176), (7, 9), (3, 5)):
        f, h = torch.randn(1, 4, *hw), torch.randn(1, 3, *hw)
        eo, ec = net(f, h, torch.tensor([1]))
        assert eo.shape == ec.shape == f.shape


def test_noise_free_unet_chain_starts_as_identity(cfg_of, steps):
    """An untrained U-Net predicts no noise: with F_S = sqrt(abar_S) X^ the refinement returns X^,
    so a warm-started World4V2X begins exactly where its Model 3 stands."""
    cfg = cfg_of("model.cdr.denoiser=unet", "model.cdr.unet_levels=2", "model.cdr.inference_noise=false")
    model = build_model(cfg).eval()
    out = model(steps[0])
    torch.testing.assert_close(out.recon, out.x_hat, atol=1e-5, rtol=1e-5)
    noisy = build_model(cfg_of("model.cdr.denoiser=unet", "model.cdr.unet_levels=2")).eval()
    o2 = noisy(steps[0])
    assert not torch.allclose(o2.recon, o2.x_hat, atol=1e-3)  # with seeded noise it is not


def test_rms_input_scale_keeps_the_feature_scale(cfg_of, steps):
    cfg = cfg_of("model.cdr.denoiser=unet", "model.cdr.unet_levels=2", "model.cdr.inference_noise=false",
                 "model.cdr.input_scale=rms")
    out = build_model(cfg).eval()(steps[0])
    torch.testing.assert_close(out.recon, out.x_hat, atol=1e-5, rtol=1e-5)  # scaled down and back


def test_denoise_loss_enters_the_objective(cfg_of, steps):
    torch.manual_seed(0)
    cfg = cfg_of("model.cdr.denoise_loss_weight=0.5", "compute.precision=fp32")
    model = build_model(cfg).train()
    terms = ClipObjective(model, cfg)(steps)
    assert "denoise" in terms and float(terms["denoise"].detach()) > 0
    det = sum(v for k, v in terms.items() if k not in ("total", "denoise"))
    torch.testing.assert_close(terms["total"], det + terms["denoise"])
    plain = ClipObjective(build_model(cfg_of("compute.precision=fp32")).train(), cfg_of())(steps)
    assert "denoise" not in plain


def test_no_cdr_row_lets_the_belief_reach_the_head(cfg_of, steps):
    cfg = cfg_of("model.cdr.enabled=false", "compute.precision=fp32")
    torch.manual_seed(0)
    model = build_model(cfg).train()
    assert model.belief_to_head is not None
    out = model(steps[0])
    torch.testing.assert_close(out.recon, out.x_hat)  # zero-initialised: starts as Model 3
    terms = ClipObjective(model, cfg)(steps)
    terms["total"].backward()
    assert float(model.belief_to_head.weight.grad.abs().sum()) > 0  # the belief is trained through the head
    torch.nn.init.normal_(model.belief_to_head.weight)
    out = model.eval()(steps[0])
    assert not torch.allclose(out.recon, out.x_hat)
    fw = build_model(cfg_of("model.cdr.enabled=false", "model.tce.enabled=false"))
    assert fw.belief_to_head is None


def test_framewise_config_is_model3():
    fw = load_config("demo_framewise").model
    assert fw.som.enabled and not fw.tce.enabled and not fw.cdr.enabled
    mx = load_config("demo_maxfuse").model
    assert not (mx.som.enabled or mx.tce.enabled or mx.cdr.enabled)
    assert not load_config("demo_no_som").model.som.enabled and not load_config("demo_no_tce").model.tce.enabled
    assert load_config("demo_single").model.mode == "single"


def test_warm_start_copies_matching_weights(cfg_of, tmp_path):
    src_cfg = cfg_of("model.tce.enabled=false", "model.cdr.enabled=false")
    torch.manual_seed(1)
    src = build_model(src_cfg)
    save_checkpoint(tmp_path / "m3.pt", model=src, cfg=src_cfg)
    torch.manual_seed(2)
    full = build_model(cfg_of())
    loaded, fresh = init_from_checkpoint(full, tmp_path / "m3.pt")
    own = full.state_dict()
    for k, v in src.state_dict().items():
        torch.testing.assert_close(own[k], v, atol=0, rtol=0)
    assert {k.split(".")[0] for k in loaded} == {"encoder", "som", "head"}
    assert {k.split(".")[0] for k in fresh} == {"tce", "denoiser"}


def test_simulate_writes_only_the_asked_splits(tmp_path):
    from world4v2x.sim import simulate_dataset

    res = simulate_dataset(tmp_path / "d", "tiny", seed=5, progress=False, splits=["test"])
    assert {r["scenario"].split("/")[0] for r in res} == {"test"}
    assert not (tmp_path / "d" / "train").exists()
    with pytest.raises(ValueError, match="unknown split"):
        simulate_dataset(tmp_path / "e", "tiny", splits=["tset"], progress=False)
    np.testing.assert_equal(len(res), 1)


def test_benchmark_json_records_the_machine(tmp_path, capsys):
    """Every benchmark's JSON says which CPU (model, the flags that pick the conv kernels) and
    what ``auto`` resolved to: figures from an AVX2 and an AMX machine must not be compared."""
    import importlib.util
    import json

    spec = importlib.util.spec_from_file_location("bench_common", Path(__file__).resolve().parents[1] / "benchmarks" / "_common.py")
    common = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(common)
    fake = tmp_path / "cpuinfo"
    fake.write_text("processor\t: 0\nmodel name\t: Fake CPU 9000\nflags\t\t: fpu sse avx2 amx_bf16 avx512f\n\n"
                    "processor\t: 1\nmodel name\t: Fake CPU 9000\nflags\t\t: fpu sse avx2 amx_bf16 avx512f\n")
    info = common.machine_info(str(fake))
    assert info["cpu"] == "Fake CPU 9000" and info["cpu_flags"] == ["avx2", "avx512f", "amx_bf16"]
    assert info["cpu_auto_precision"] in ("fp32", "bf16") and info["torch"] == torch.__version__
    assert "Fake CPU 9000" in common.machine_line(info) and "amx_bf16" in common.machine_line(info)
    assert common.machine_info(str(tmp_path / "missing"))["cpu_flags"] == []
    common.write_json(tmp_path / "b.json", {"rows": [1]})
    got = json.loads((tmp_path / "b.json").read_text())
    assert got["rows"] == [1] and got["machine"]["logical_cpus"] == os.cpu_count()
    common.write_json(tmp_path / "l.json", [1, 2])  # a list stays a list
    assert json.loads((tmp_path / "l.json").read_text()) == [1, 2]
    assert "machine:" in capsys.readouterr().out


def _benchmark_module(name: str):
    """benchmarks/<name>.py imported as a module (with benchmarks/ on the path while it loads)."""
    import importlib.util
    import sys

    bench = Path(__file__).resolve().parents[1] / "benchmarks"
    spec = importlib.util.spec_from_file_location(f"bench_{name}", bench / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    sys.path.insert(0, str(bench))
    try:
        spec.loader.exec_module(mod)
    finally:
        sys.path.remove(str(bench))
    return mod


def test_benchmark_scripts_name_what_they_count(tmp_path):
    """model_speed refuses an unknown variant with the list of known ones (before starting any
    child); train_speed's profile counts every convolution op, forward and backward, and nothing else."""
    import subprocess
    import sys

    bench = Path(__file__).resolve().parents[1] / "benchmarks"
    r = subprocess.run([sys.executable, str(bench / "model_speed.py"), "--preset", "demo", "--variants", "world4v2x_nchw,nope"],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "unknown variant(s) for preset demo: nope" in r.stderr and "world4v2x_nchw" in r.stderr
    ts = _benchmark_module("train_speed")
    for op in ("aten::convolution_backward", "aten::mkldnn_convolution", "aten::_slow_conv2d_forward",
               "aten::slow_conv_transpose2d", "aten::_convolution"):
        assert ts._is_conv(op), op
    for op in ("aten::copy_", "aten::mm", "autograd::engine::evaluate_function: ConvolutionBackward0", "aten::native_batch_norm"):
        assert not ts._is_conv(op), op


def test_gpu_check_runs_its_whole_path_on_a_cpu(tmp_path):
    """The one-script GPU check (run when a GPU is lent, minutes of device time) self-checks on a
    CPU: every part runs and its table parses what model_speed / train_speed write (a part that
    fails is reported and the script exits 1; the JSON's ``machine`` entry is not a variant)."""
    import json
    import subprocess
    import sys

    bench = Path(__file__).resolve().parents[1] / "benchmarks"
    r = subprocess.run([sys.executable, str(bench / "gpu_check.py"), "--device", "cpu", "--quick", "--json",
                        str(tmp_path / "g.json")], capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
    assert "FAILED" not in r.stdout
    for row in ("| infer demo world4v2x (fp32) |", "| infer demo single (bf16) |", "| train tiny (fp32) |",
                "| DDP torchrun 1 process (gloo) | ok |"):
        assert row in r.stdout, row
    got = json.loads((tmp_path / "g.json").read_text())
    assert "machine" in got and "machine" in got["model_speed"] and got["ddp"]["ok"]
    assert set(got["train_speed"]) == {"tiny fp32", "tiny bf16"}


def test_model_speed_orders_stages_as_data_flows_and_keeps_unknown_ones():
    """The table's columns follow the model's stages; a stage a new row adds (the current-frame
    heatmap) has its place, and one no list names yet goes last instead of failing the run."""
    ms = _benchmark_module("model_speed")
    assert ms.ordered_stages(["zz new", "head", "current head", "encoder", "head"]) == ["encoder", "head", "current head", "zz new"]


def test_model_speed_times_every_table_row_under_the_rows_name():
    """``world4v2x table --latency`` looks a row up by its name: every row of the main job (but the
    1.6 m grid experiment) is a model_speed variant of that name, built from the row's own config."""
    from world4v2x.config import config_to_dict, load_config
    from world4v2x.engine.demo import ALL_ROWS

    ms = _benchmark_module("model_speed")
    for name, (config, _) in ALL_ROWS.items():
        if name.endswith("_coarse"):
            continue
        assert name in ms.VARIANTS, name
        var = ms.VARIANTS[name]
        got = config_to_dict(load_config(var["demo"]) if isinstance(var, dict) else load_config("demo", var))
        want = config_to_dict(load_config(config))
        got.pop("name"), want.pop("name")
        assert got == want, name
