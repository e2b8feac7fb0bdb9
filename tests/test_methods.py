"""The comparison methods of Table 1 (models/baselines): each builds from its shipped config,
runs, is deterministic, trains every parameter, and has its own mechanism checked."""

import dataclasses
import json
import math
from pathlib import Path

import pytest
import torch

from world4v2x.config import config_to_dict, load_config
from world4v2x.data import ClipDataset, CoopDataset, collate_clips
from world4v2x.engine.inference import boxes_from_output
from world4v2x.engine.train import ClipObjective
from world4v2x.eval import frame_bytes, message_nbytes
from world4v2x.interfaces import CoopBatch
from world4v2x.models import build_model, ego_only
from world4v2x.models.baselines.cost import CoSTComm
from world4v2x.models.baselines.ermvp import ERMVPComm, dpc_knn
from world4v2x.models.baselines.where2comm import Where2commComm
from world4v2x.models.comm import CommContext, DenseComm
from world4v2x.models.fusion import FusionContext, build_fusion

METHODS = ("late", "early", "maxfuse", "attfuse", "v2xvit", "where2comm", "select2col", "ermvp", "cost", "confidence_v2x")


def method_cfg(name, root, extra=()):
    """The tiny sizes with the method's stages exactly as its shipped ``demo_<name>`` config sets them."""
    full = config_to_dict(load_config(f"demo_{name}"))
    shipped = full["model"]
    over = [f"data.root={root}", "model.som.enabled=false", "model.tce.enabled=false", "model.cdr.enabled=false",
            f"model.mode={shipped['mode']}", f"data.merge_clouds={str(full['data']['merge_clouds']).lower()}"]
    over += [f"model.{key}={json.dumps(shipped[key])}" for key in ("comm", "fusion")]  # the method's sections
    return load_config("tiny", over + list(extra))


def clips(cfg, rsu_ego=False):
    base = CoopDataset(cfg.data, dataclasses.replace(cfg.wild, setting="async"), "train")
    ds = ClipDataset(base, cfg)
    steps = collate_clips([ds[0], ds[1]])
    # one collaborator flagged as an RSU, so that the type-specific weights are exercised
    out = []
    for b in steps:
        rsu = b.is_rsu.clone()
        if rsu.shape[1] > 1:
            rsu[:, 1] = True
        if rsu_ego:  # the first sample's ego is an RSU (V2XSet tests RSU egos too)
            rsu[0, 0] = True
        out.append(dataclasses.replace(b, is_rsu=rsu))
    return out


@pytest.mark.parametrize("name", METHODS)
def test_method_runs_is_deterministic_and_reports_what_it_sends(name, tiny_data):
    cfg = method_cfg(name, tiny_data)
    torch.manual_seed(0)
    model = build_model(cfg).eval()
    steps = clips(cfg)
    h, w = cfg.bev_shape

    def stream():
        model.reset()
        return [model.step(b) for b in steps]

    first, again = stream(), stream()
    for b, o1, o2 in zip(steps, first, again):
        assert o1.maps["heatmap"].shape == (b.batch_size, 1, h, w)
        for k in o1.maps:
            torch.testing.assert_close(o1.maps[k], o2.maps[k], atol=0, rtol=0)
        assert len(o1.messages) == b.batch_size
        for msgs, n, sent in zip(o1.messages, b.record_len.tolist(), b.points_sent.tolist()):
            expected = (1 if sent else 0) if name == "early" else n - 1
            assert len(msgs) == expected
            assert frame_bytes(msgs) >= 0
        dets = boxes_from_output(o1, model, cfg)
        assert len(dets) == b.batch_size and all(bx.shape[1] == 7 for bx, _ in dets)


@pytest.mark.parametrize("name", METHODS)
def test_method_every_parameter_gets_a_gradient(name, tiny_data):
    cfg = method_cfg(name, tiny_data)
    torch.manual_seed(0)
    model = build_model(cfg).train()
    loss = ClipObjective(model, cfg)(clips(cfg, rsu_ego=True))["total"]
    assert torch.isfinite(loss)
    loss.backward()
    missing = [n for n, p in model.named_parameters() if p.grad is None or not torch.isfinite(p.grad).all()]
    assert not missing, missing
    zero = [n for n, p in model.named_parameters() if float(p.grad.abs().sum()) == 0]
    assert not zero, zero


def test_methods_differ_only_by_their_stages(tiny_data):
    """Every row has World4V2X's encoder and head (same names and shapes)."""
    ref = {k: v.shape for k, v in build_model(method_cfg("maxfuse", tiny_data)).state_dict().items()}
    for name in METHODS:
        own = {k: v.shape for k, v in build_model(method_cfg(name, tiny_data)).state_dict().items()}
        for k, shape in ref.items():
            assert own.get(k) == shape, (name, k)


def test_late_fusion_of_one_agent_equals_single(tiny_data):
    late_cfg = method_cfg("late", tiny_data)
    single_cfg = load_config("tiny", [f"data.root={tiny_data}", "model.som.enabled=false", "model.tce.enabled=false",
                                      "model.cdr.enabled=false", "model.mode=single"])
    torch.manual_seed(0)
    late = build_model(late_cfg).eval()
    single = build_model(single_cfg).eval()
    single.load_state_dict(late.state_dict())
    b = ego_only(clips(late_cfg)[0])
    got = boxes_from_output(late(b), late, late_cfg)
    want = boxes_from_output(single(b), single, single_cfg)
    for (gb, gs), (wb, ws) in zip(got, want):
        assert len(gb) == len(wb)
        torch.testing.assert_close(torch.as_tensor(gb), torch.as_tensor(wb))
        torch.testing.assert_close(torch.as_tensor(gs), torch.as_tensor(ws))


def test_late_fusion_moves_boxes_into_the_ego_frame(tiny_data):
    """A collaborator's boxes arrive moved by T(j -> ego): 5 m ahead of the ego, rotated 90 deg."""
    from world4v2x.geometry import transform_boxes_torch

    t = torch.eye(4)
    t[:2, :2] = torch.tensor([[0.0, -1.0], [1.0, 0.0]])
    t[0, 3] = 5.0
    box = torch.tensor([[1.0, 0.0, -1.0, 4.0, 2.0, 1.5, 0.3]])
    out = transform_boxes_torch(box, t)
    torch.testing.assert_close(out, torch.tensor([[5.0, 1.0, -1.0, 4.0, 2.0, 1.5, 0.3 + math.pi / 2]]))


def test_early_fusion_merges_the_points_in_the_ego_frame(tiny_data):
    from world4v2x.data.batch import prepare_frame
    from world4v2x.geometry import pairwise_transforms

    cfg = method_cfg("early", tiny_data)
    base = CoopDataset(cfg.data, cfg.wild, "train")
    scn = base.scenarios[0]
    s = base.sample(scn, 0, scn.cavs[0])
    assert len(s.agents) > 1
    fin = prepare_frame(s, cfg)
    assert len(fin.pillars) == 1 and fin.points_sent == sum(len(a.points) for a in s.agents[1:])
    # the collaborator's points, moved by T(j -> ego), are in the merged cloud's pillars
    import numpy as np

    t = pairwise_transforms(np.stack([a.pose for a in s.agents]))[1, 0]
    q = s.agents[1].points[:, :3] @ t[:3, :3].T + t[:3, 3]
    r = cfg.data.lidar_range
    inside = q[(q[:, 0] > r[0] + 1) & (q[:, 0] < r[3] - 1) & (q[:, 1] > r[1] + 1) & (q[:, 1] < r[4] - 1)
               & (q[:, 2] > r[2]) & (q[:, 2] < r[5])]
    assert len(inside) > 0
    feats, _, counts = fin.pillars[0]
    pts = np.concatenate([f[:c, :3] for f, c in zip(feats, counts)])
    found = sum(bool(np.abs(pts - p).sum(1).min() < 1e-3) for p in inside[:20])
    assert found >= 15  # pillars cap points (max_points_per_pillar), so a few may be dropped
    # with the ego alone the merged frame is the ego's own frame
    solo = dataclasses.replace(s, agents=s.agents[:1])
    single = prepare_frame(solo, load_config("tiny", [f"data.root={tiny_data}"]))
    np.testing.assert_array_equal(prepare_frame(solo, cfg).pillars[0][1], single.pillars[0][1])


def _fake_ctx(logits, batch=None):
    return CommContext(confidence=lambda x: logits, batch=batch)


def test_where2comm_sends_no_cell_below_the_threshold():
    torch.manual_seed(0)
    n, c, h, w = 3, 4, 8, 10
    x = torch.randn(n, c, h, w)
    logits = torch.randn(n, 1, h, w) * 3
    comm = Where2commComm(channels=c, som=False, threshold=0.5, smooth_sigma=0.0).eval()
    is_ego = torch.tensor([True, False, False])
    res = comm(x, torch.ones(n, 1, h, w), is_ego, _fake_ctx(logits))
    conf = torch.sigmoid(logits)
    for i in (1, 2):
        sent = conf[i, 0] > 0.5
        assert torch.equal(res.x[i][:, ~sent], torch.zeros_like(res.x[i][:, ~sent]))
        assert torch.equal(res.x[i][:, sent], x[i][:, sent])
        assert message_nbytes(res.messages[i]) == int(sent.sum()) * c * 4 + math.ceil(h * w / 8)
    assert torch.equal(res.x[0], x[0]) and res.messages[0] is None
    # a higher threshold never sends more
    hi = Where2commComm(channels=c, som=False, threshold=0.9, smooth_sigma=0.0).eval()(x, torch.ones(n, 1, h, w), is_ego,
                                                                                          _fake_ctx(logits))
    assert all(message_nbytes(a) <= message_nbytes(b) for a, b in zip(hi.messages[1:], res.messages[1:]))


def test_dense_threshold_sends_only_observable_cells():
    n, c, h, w = 2, 3, 4, 5
    x = torch.ones(n, c, h, w)
    m = torch.zeros(n, 1, h, w)
    m[1, 0, :2] = 0.9
    res = DenseComm(channels=c, som=True, threshold=0.5)(x, m, torch.tensor([True, False]), _fake_ctx(None))
    assert int((res.x[1].abs().sum(0) > 0).sum()) == 2 * w
    assert message_nbytes(res.messages[1]) == 2 * w * (c + 1) * 4 + math.ceil(h * w / 8)
    dense = DenseComm(channels=c, som=True)(x, m, torch.tensor([True, False]), _fake_ctx(None))
    assert message_nbytes(dense.messages[1]) == (c + 1) * h * w * 4


def test_ermvp_sends_sampled_cells_as_cluster_means():
    torch.manual_seed(0)
    n, c, h, w = 2, 6, 10, 10
    comm = ERMVPComm(channels=c, som=False, sample_ratio=0.2, cluster_ratio=0.25, cluster_k=3).eval()
    x = torch.randn(n, c, h, w)
    res = comm(x, torch.ones(n, 1, h, w), torch.tensor([True, False]), _fake_ctx(None))
    sent = res.x[1].flatten(1).t()
    nonzero = sent[sent.abs().sum(1) > 0]
    assert len(nonzero) <= 20  # 20 % of 100 cells
    assert len(torch.unique(nonzero, dim=0)) <= 5  # ceil(0.25 * 20) cluster means
    assert res.messages[1].values == 5 * c and torch.equal(res.x[0], x[0])
    # the clustering itself: two well separated blobs give two clusters
    pts = torch.cat([torch.randn(10, 2) * 0.1, torch.randn(10, 2) * 0.1 + 5])
    assign = dpc_knn(pts, 2, 3)
    assert len(set(assign[:10].tolist())) == 1 and len(set(assign[10:].tolist())) == 1 and assign[0] != assign[10]


def test_cost_sends_a_static_scene_once():
    torch.manual_seed(0)
    c, h, w = 4, 6, 6
    comm = CoSTComm(channels=c, som=False, change_threshold=0.2).eval()
    x = torch.zeros(2, c, h, w)
    x[1, :, 2, 3] = 1.0  # the collaborator sees one object
    batch = type("B", (), {"record_len": torch.tensor([2]), "agent_ids": [[7, 9]], "batch_size": 1})()
    ctx = CommContext(confidence=None, batch=batch, valid=torch.ones(2, 1, h, w, dtype=torch.bool), memory=None)
    is_ego = torch.tensor([True, False])
    first = comm(x, torch.ones(2, 1, h, w), is_ego, ctx)
    assert message_nbytes(first.messages[1]) == 1 * c * 4 + math.ceil(h * w / 8)
    ctx.memory = first.memory
    second = comm(x, torch.ones(2, 1, h, w), is_ego, ctx)
    assert message_nbytes(second.messages[1]) == math.ceil(h * w / 8)  # nothing changed: only the empty bitmap
    torch.testing.assert_close(second.x, first.x)  # the ego reuses what it has
    moved = x.clone()
    moved[1, :, 2, 3], moved[1, :, 2, 4] = 0.0, 1.0
    third = comm(moved, torch.ones(2, 1, h, w), is_ego, dataclasses.replace(ctx, memory=second.memory))
    assert message_nbytes(third.messages[1]) == 2 * c * 4 + math.ceil(h * w / 8)  # the object moved: 2 cells


def test_v2xvit_delay_encoding_changes_the_output_when_only_the_delay_changes():
    torch.manual_seed(0)
    fusion = build_fusion(load_config("demo_v2xvit").model.fusion, 16).eval()
    x = torch.randn(3, 16, 8, 16)
    valid = torch.ones(3, 1, 8, 16, dtype=torch.bool)
    rl = torch.tensor([3])

    def run(delay, rsu=(0, 0, 0)):
        ctx = FusionContext(torch.tensor(delay), torch.tensor(rsu, dtype=torch.bool), torch.zeros(3))
        return fusion(x, valid, rl, ctx=ctx)

    base = run([0, 0, 0])
    assert not torch.allclose(base, run([0, 2, 2]))
    assert not torch.allclose(base, run([0, 0, 0], rsu=(0, 1, 0)))  # the node type matters too
    torch.testing.assert_close(base, run([0, 0, 0]))


def test_select2col_not_asked_collaborators_send_only_their_mask(tiny_data):
    cfg = method_cfg("select2col", tiny_data, ["model.comm.min_weight=2.0"])
    model = build_model(cfg).eval()
    b = clips(cfg)[0]
    out = model(b)
    h, w = cfg.bev_shape
    for msgs in out.messages:
        assert all(m.kind == "mask" and message_nbytes(m) == math.ceil(h * w / 8) for m in msgs)
    alone = model(ego_only(b))
    torch.testing.assert_close(out.maps["heatmap"], alone.maps["heatmap"])  # nobody asked: the ego alone


def test_models_do_not_import_data_or_eval():
    root = Path(__file__).resolve().parents[1] / "src" / "world4v2x" / "models"
    for f in root.rglob("*.py"):
        text = f.read_text()
        for bad in ("from ..data", "from ...data", "from ..eval", "from ...eval", "world4v2x.data", "world4v2x.eval"):
            assert bad not in text, (f, bad)


def test_batch_contract_lives_outside_data_and_models():
    from world4v2x.data import CoopBatch as FromData

    assert FromData is CoopBatch


def test_v2xvit_ego_only_queries_equal_the_ego_row_of_all_queries():
    from world4v2x.models.baselines.v2xvit import HeteroAgentAttention

    torch.manual_seed(0)
    att = HeteroAgentAttention(16, 4, 8, 0.0).eval()
    x = torch.randn(30, 3, 16)
    types = torch.tensor([False, True, False])
    valid = torch.ones(30, 3, dtype=torch.bool)
    valid[:5, 2] = False
    torch.testing.assert_close(att(x, types, valid, 1), att(x, types, valid)[:, :1])


def test_api_arrays_of_an_early_fusion_model_are_merged(tiny_data, tmp_path):
    """detect_arrays on an early-fusion checkpoint gives what the data layer's merged frame gives."""
    from world4v2x.api import StreamingDetector
    from world4v2x.data.batch import prepare_frame
    from world4v2x.engine.checkpoint import save_checkpoint

    cfg = method_cfg("early", tiny_data)
    torch.manual_seed(0)
    ck = save_checkpoint(tmp_path / "early.pt", model=build_model(cfg), cfg=cfg)
    det = StreamingDetector(ck, device="cpu")
    base = CoopDataset(cfg.data, cfg.wild, "test")
    scn = base.scenarios[0]
    s = base.sample(scn, 0, base.test_ego(scn))
    want = det.detect(prepare_frame(s, cfg))
    det.reset()
    got = det.detect_arrays([a.points for a in s.agents], [a.pose for a in s.agents], [a.is_rsu for a in s.agents],
                            scene=scn.name)
    assert det.last_output.messages[0][0].kind == "points"
    torch.testing.assert_close(torch.as_tensor(got[0]), torch.as_tensor(want[0]))


def test_new_fusion_branches_start_silent():
    """Where2comm's multi-scale merge starts as the single-scale attention fusion and Select2Col's
    history starts silent, so that a warm start keeps what the encoder and head learned."""
    from world4v2x.models.baselines.attfuse import AttentionFusion
    from world4v2x.models.baselines.select2col import Select2ColFusion
    from world4v2x.models.baselines.where2comm import MultiScaleAttentionFusion

    torch.manual_seed(0)
    x = torch.randn(3, 8, 8, 12).abs()
    valid = torch.ones(3, 1, 8, 12, dtype=torch.bool)
    rl = torch.tensor([3])
    ref = AttentionFusion(channels=8)(x, valid, rl)
    torch.testing.assert_close(MultiScaleAttentionFusion(channels=8)(x, valid, rl), ref)
    s2c = Select2ColFusion(channels=8, history_frames=2)
    ctx = FusionContext(torch.zeros(3), torch.zeros(3, dtype=torch.bool), torch.zeros(3),
                        [torch.randn(1, 8, 8, 12), torch.randn(1, 8, 8, 12)], torch.ones(1, 2, dtype=torch.bool))
    torch.testing.assert_close(s2c(x, valid, rl, ctx=ctx), ref * torch.sigmoid(torch.tensor(6.0)), rtol=1e-3, atol=1e-3)


def test_each_method_declares_its_bandwidth_setting_and_what_may_change_on_its_weights():
    """The engine asks the registered module; nothing about a method is listed in the engine."""
    from world4v2x.engine.inference import eval_overridable
    from world4v2x.models.comm import COMMS, bandwidth_knob, register_comm, send_keys

    assert bandwidth_knob("dense", som=True) == ("model.comm.threshold", (0.0, 0.3, 0.5, 0.7, 0.9))
    assert bandwidth_knob("dense", som=False) is None  # no observability to threshold
    assert bandwidth_knob("where2comm", True) == ("model.comm.threshold", (0.001, 0.01, 0.05, 0.1, 0.3))
    assert bandwidth_knob("confidence", True) == ("model.comm.threshold", (0.01, 0.05, 0.1, 0.2, 0.4))
    assert bandwidth_knob("ermvp", True) == ("model.comm.sample_ratio", (0.02, 0.05, 0.1, 0.2, 0.5))
    assert bandwidth_knob("cost", True) == ("model.comm.change_threshold", (0.1, 0.2, 0.4, 0.6, 0.8))
    assert bandwidth_knob("select2col", True) is None
    assert set(send_keys()) == {"model.comm.threshold", "model.comm.sample_ratio", "model.comm.cluster_ratio",
                                "model.comm.change_threshold", "model.comm.min_weight"}

    # a new method: its own module and one registration line. Its constructor's keys are its config
    # section, checked like every other key, and the engine knows its knob and what may change
    from world4v2x.config import SECTIONS, ConfigError

    @register_comm("test_sparse")
    class SparseComm(DenseComm):
        RANGES = {"keep_ratio": (0.0, 1.0, False)}
        SEND_KEYS = ("keep_ratio",)
        BANDWIDTH = ("keep_ratio", (0.1, 0.5))

        def __init__(self, *, channels: int, som: bool, keep_ratio: float = 0.5):
            super().__init__(channels=channels, som=som)
            self.keep_ratio = keep_ratio

    try:
        assert "model.comm.keep_ratio" in eval_overridable()
        assert bandwidth_knob("test_sparse", True) == ("model.comm.keep_ratio", (0.1, 0.5))
        cfg = load_config("tiny", ["model.comm={type: test_sparse, keep_ratio: 0.25}"])
        assert build_model(cfg).comm.keep_ratio == 0.25 and cfg.model.comm.keep_ratio == 0.25
        assert load_config("tiny", ["model.comm.type=test_sparse"]).model.comm.keep_ratio == 0.5  # its default
        with pytest.raises(ConfigError, match=r"'model.comm.keep_ratio' = 0.0 is outside its range \(0.0, 1.0\]"):
            load_config("tiny", ["model.comm={type: test_sparse, keep_ratio: 0}"])
        with pytest.raises(ConfigError, match=r"unknown key 'model.comm.threshold' \(model.comm.type test_sparse takes: keep_ratio\)"):
            load_config("tiny", ["model.comm={type: test_sparse, threshold: 0.1}"])
    finally:
        COMMS.pop("test_sparse")
        SECTIONS["model.comm"].pop("test_sparse")
    assert "model.comm.keep_ratio" not in eval_overridable()


def test_compositions_are_registered_without_weights_of_their_own():
    """``model.mode`` names a registered composition; the config's choices are the registry's, and
    a composition adds no parameter (single / late / early load the cooperative layout's weights)."""
    import typing

    from world4v2x.config import ModelConfig
    from world4v2x.models import COMPOSITIONS

    assert set(typing.get_args(typing.get_type_hints(ModelConfig)["mode"])) == set(COMPOSITIONS)
    names = {}
    for mode in COMPOSITIONS:
        over = ["model.som.enabled=false", "model.tce.enabled=false", "model.cdr.enabled=false", f"model.mode={mode}",
                f"data.merge_clouds={'true' if mode == 'early' else 'false'}"]
        model = build_model(load_config("tiny", over))
        assert type(model.composition) is COMPOSITIONS[mode]
        names[mode] = set(model.state_dict())
    assert all(n == names["cooperative"] for n in names.values())


# World4V2X on a comparison row's aggregation (issue item: what the world model adds on top of the
# best aggregation) and that row: the variant's config is demo.yaml with the row's sections
WORLD_MODEL_ON = {"w_attention": "attfuse", "w_cost": "cost", "w_v2xvit": "v2xvit"}


@pytest.mark.parametrize("name", sorted(WORLD_MODEL_ON))
def test_world_model_on_a_rows_aggregation_is_demo_with_that_rows_sections_and_trains(name, tiny_data):
    row = config_to_dict(load_config(f"demo_{WORLD_MODEL_ON[name]}"))
    variant, demo = config_to_dict(load_config(f"demo_{name}")), config_to_dict(load_config("demo"))
    for key in ("comm", "fusion"):
        assert variant["model"][key] == row["model"][key], (name, key)
    for c in (variant, demo):
        c.pop("name")
        c["model"].pop("comm"), c["model"].pop("fusion")
    assert variant == demo, name  # SOM, TCE, CDR, the burn-in: exactly Model 0's
    # at the tiny sizes: the memory and CDR run on the row's fusion and every parameter trains
    cfg = load_config("tiny", [f"data.root={tiny_data}"] + [f"model.{k}={json.dumps(row['model'][k])}" for k in ("comm", "fusion")])
    assert cfg.model.tce.enabled and cfg.model.cdr.enabled
    torch.manual_seed(0)
    model = build_model(cfg).train()
    assert model.stateful
    loss = ClipObjective(model, cfg)(clips(cfg, rsu_ego=True))["total"]
    assert torch.isfinite(loss)
    loss.backward()
    missing = [n for n, p in model.named_parameters() if p.grad is None or not torch.isfinite(p.grad).all()]
    assert not missing, missing
