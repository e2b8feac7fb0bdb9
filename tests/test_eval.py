import numpy as np
import pytest
from shapely.geometry import Polygon

from world4v2x.eval import EvalInputError, evaluate, message_bytes, postprocess, rotated_nms, summarize_comm, temporal_stability, voc_ap
from world4v2x.geometry import boxes_to_bev_corners


def box(x, y=0.0, l=4.0, w=2.0, yaw=0.0):
    return [x, y, 0.0, l, w, 1.5, yaw]


def frame(pred, scores, gt, **kw):
    return {"pred_boxes": np.array(pred, float).reshape(-1, 7), "pred_scores": np.array(scores, float),
            "gt_boxes": np.array(gt, float).reshape(-1, 7), **kw}


def test_voc_ap_by_hand():
    # TP FP TP, 2 GT: recall .5 .5 1, precision 1 .5 .667 -> envelope 1, .667, .667 -> AP = .5*1 + .5*.667
    assert voc_ap(np.array([1, 0, 1]), 2) == pytest.approx(0.5 + 0.5 * 2 / 3)
    assert voc_ap(np.array([0, 1]), 1) == pytest.approx(0.5)
    assert voc_ap(np.array([1]), 4) == pytest.approx(0.25)
    assert voc_ap(np.zeros(0), 3) == 0.0


def test_local_and_global_orders_differ_exactly():
    # frame 0: a confident FP (0.9) and a weak TP (0.3); frame 1: a strong TP (0.8); 2 GT in all
    frames = [
        frame([box(50), box(0)], [0.9, 0.3], [box(0)]),
        frame([box(10)], [0.8], [box(10)]),
    ]
    r = evaluate(frames)
    # local (frame by frame): FP .9, TP .3, TP .8; global: FP .9, TP .8, TP .3 -> the same flags
    #   recall 0, .5, 1; precision 0, .5, .667 -> AP = .5*.667 + .5*.667 in both orders
    assert r["ap"]["0.5"]["local"] == pytest.approx(2 / 3) == r["ap"]["0.5"]["global"]
    frames2 = [
        frame([box(0)], [0.3], [box(0)]),
        frame([box(50), box(10)], [0.9, 0.8], [box(10)]),
    ]
    r2 = evaluate(frames2)
    # local: TP .3, FP .9, TP .8 -> recall .5 .5 1, precision 1 .5 .667 -> AP = .5 + .5*.667 = .8333
    # global: FP .9, TP .8, TP .3 -> recall 0 .5 1, precision 0 .5 .667 -> AP = .5*.667 + .5*.667 = .6667
    assert r2["ap"]["0.5"]["local"] == pytest.approx(0.5 + 0.5 * 2 / 3)
    assert r2["ap"]["0.5"]["global"] == pytest.approx(2 / 3)
    assert r2["num_gt"] == 2 and r2["num_pred"] == 3
    assert set(r2["ap"]) == {"0.3", "0.5", "0.7"}


def test_thresholds_ties_and_frames_without_detections():
    gt = [box(0)]
    shifted = box(0.8)  # IoU with gt = (3.2*2)/(8+8-6.4) = 0.6667
    frames = [frame([shifted], [0.5], gt), frame([], [], [box(20)]), frame([box(0), box(0)], [0.7, 0.7], gt)]
    r = evaluate(frames)
    # 3 GT (the empty frame counts). IoU 0.5: flags local [TP .5] [] [TP .7, FP .7 (GT used up)]
    # local: TP, TP, FP -> recall 1/3, 2/3, 2/3; precision 1, 1, .667 -> AP = 2/3
    assert r["ap"]["0.5"]["local"] == pytest.approx(2 / 3)
    # global (stable ties): .7 TP, .7 FP, .5 TP -> recall 1/3 1/3 2/3, prec 1 .5 .667 -> 1/3*1 + 1/3*.667
    assert r["ap"]["0.5"]["global"] == pytest.approx(1 / 3 + 1 / 3 * 2 / 3)
    # IoU 0.7: the shifted box is an FP: local FP, TP, FP -> recall 0 1/3 1/3; prec 0 .5 .333 -> 1/6
    assert r["ap"]["0.7"]["local"] == pytest.approx(1 / 6)


def test_inputs_not_mutated_and_bad_input():
    f = frame([box(0), box(5)], [0.2, 0.9], [box(0)])
    copy = {k: v.copy() for k, v in f.items()}
    evaluate([f])
    for k in f:
        np.testing.assert_array_equal(f[k], copy[k])
    with pytest.raises(EvalInputError, match="empty"):
        evaluate([])
    with pytest.raises(EvalInputError, match="frame 0.*NaN"):
        evaluate([frame([[np.nan] * 7], [0.5], [])])
    with pytest.raises(EvalInputError, match="frame 1.*zero or negative size"):
        evaluate([f, frame([box(0, l=0)], [0.5], [])])
    with pytest.raises(EvalInputError, match="2 pred_boxes but 1 pred_scores"):
        evaluate([frame([box(0), box(1)], [0.5], [])])
    with pytest.raises(EvalInputError, match="missing 'gt_boxes'"):
        evaluate([{"pred_boxes": [], "pred_scores": []}])


def _shapely_nms(boxes, scores, thr):
    polys = [Polygon(c) for c in boxes_to_bev_corners(boxes)]
    order = np.argsort(-scores, kind="stable")
    keep = []
    for i in order:
        if all(polys[i].intersection(polys[j]).area / polys[i].union(polys[j]).area <= thr for j in keep):
            keep.append(i)
    return np.array(keep)


def test_nms_matches_shapely_reference():
    rng = np.random.default_rng(0)
    for _ in range(5):
        n = 80
        b = np.c_[rng.uniform(-10, 10, (n, 2)), np.zeros(n), rng.uniform(2, 5, n), rng.uniform(1.5, 2.5, n), np.full(n, 1.5),
                  rng.uniform(-np.pi, np.pi, n)]
        s = rng.uniform(0, 1, n)
        got = rotated_nms(b, s, 0.15)
        np.testing.assert_array_equal(got, _shapely_nms(b, s, 0.15))
        assert 5 < len(got) < n


def test_postprocess_filters():
    b = np.array([box(0), box(0.2), box(10, l=7.0), [20, 0, 3.5, 4, 2, 1.5, 0], box(30), box(49.5)])
    s = np.array([0.9, 0.8, 0.9, 0.9, 0.1, 0.9])
    kb, ks = postprocess(b, s, score_threshold=0.2, nms_iou=0.15, nms_pre=1000, max_detections=100, max_box_size=6.0,
                         eval_range=[-50, -25, -3, 50, 25, 1])
    # box(0.2) suppressed by NMS, 7 m box dropped, z = 3.5 dropped, score 0.1 dropped, x = 49.5 sticks out
    np.testing.assert_allclose(kb, b[[0]])
    assert ks.tolist() == [0.9]


def test_temporal_stability_scripted():
    g = [box(0)]
    seq = [
        frame([box(0)], [0.9], g, gt_ids=[7], scenario="a", frame=0),
        frame([], [], g, gt_ids=[7], scenario="a", frame=1),  # missed: flip
        frame([box(0.3)], [0.9], g, gt_ids=[7], scenario="a", frame=2),  # detected again: flip
        frame([box(0.1)], [0.9], g, gt_ids=[7], scenario="a", frame=3),  # stays: jitter |0.1 - 0.3| = 0.2
        frame([box(0)], [0.9], g, gt_ids=[7], scenario="b", frame=0),  # new scenario: no pair
    ]
    r = temporal_stability(seq)
    assert r["pairs"] == 3 and r["flips"] == 2
    assert r["flip_rate"] == pytest.approx(2 / 3) and r["centre_jitter_m"] == pytest.approx(0.2)
    assert r["per_scenario"] == {"a": {"flips": 2, "pairs": 3}, "b": {"flips": 0, "pairs": 0}}


def test_flip_rate_bootstrap():
    from world4v2x.eval.bootstrap import flip_bootstrap

    def res(counts):
        r = _results({n: ([0.9], [True], 1) for n in counts})
        r["stability"] = {"per_scenario": {n: {"flips": f, "pairs": p} for n, (f, p) in counts.items()}}
        return r

    steady = res({f"s{i}": (1, 20) for i in range(6)})  # 5 % flips in every scenario
    shaky = res({f"s{i}": (4, 20) for i in range(6)})  # 20 %
    v = flip_bootstrap([(steady, shaky)], n_boot=300)
    assert v["a"] == pytest.approx(5.0) and v["b"] == pytest.approx(20.0) and v["diff"] == pytest.approx(-15.0)
    assert v["high"] < 0 and v["excludes_zero"]  # every replicate is -15: the interval is the point
    same = flip_bootstrap([(shaky, shaky)], n_boot=300)
    assert same["low"] == same["high"] == 0 and not same["excludes_zero"]
    # the rate of a replicate is its flips over its pairs (pairs weight the scenarios)
    mixed = res({"s0": (10, 10), "s1": (0, 90)})
    w = flip_bootstrap([(mixed, res({"s0": (0, 10), "s1": (0, 90)}))], n_boot=50)
    assert w["a"] == pytest.approx(10.0)
    # results written before the per-scenario counts: no flip comparison, no error
    old = _results({"s0": ([0.9], [True], 1)})
    old["stability"] = {"flip_rate": 0.1}
    assert flip_bootstrap([(old, old)]) is None


def test_communication_volume():
    import torch

    assert message_bytes((64, 32, 64), torch.float32) == 64 * 32 * 64 * 4
    assert message_bytes((64, 32, 64), torch.float16) == 64 * 32 * 64 * 2
    mask = torch.zeros(32, 64)
    mask[:4] = 1
    assert message_bytes((64, 32, 64), torch.float32, mask) == 4 * 64 * 64 * 4 + 32 * 64 // 8
    s = summarize_comm([2**20, 2**20 * 3])
    assert s["mean_mb_per_frame"] == pytest.approx(2.0) and s["log2_bytes"] == pytest.approx(21.0)


def _results(per):
    """A results dict with per-scenario match records: {name: (scores, tp, num_gt)} at IoU 0.5."""
    return {"thresholds": ["0.5"], "ap": {"0.5": {}},
            "per_scenario": {n: {"scores": list(s), "tp": [list(t)], "num_gt": g} for n, (s, t, g) in per.items()}}


def test_paired_bootstrap_exact_and_intervals():
    from world4v2x.eval.ap import ap_from_matches
    from world4v2x.eval.bootstrap import CompareError, paired_bootstrap, pooled_bootstrap

    rng = np.random.default_rng(0)
    per_a, per_b = {}, {}
    for i in range(6):
        s = rng.random(10)
        per_a[f"s{i}"] = (s, [True] * 8 + [False] * 2, 10)  # A finds 8 of 10 in every scenario
        per_b[f"s{i}"] = (s, [True] * 4 + [False] * 6, 10)  # B finds 4
    a, b = _results(per_a), _results(per_b)
    same = paired_bootstrap(a, a, n_boot=200)
    v = same["ap"]["0.5"]["global"]
    assert v["diff"] == 0 and v["low"] == 0 and v["high"] == 0 and not v["excludes_zero"]
    cmp = paired_bootstrap(a, b, n_boot=200)["ap"]["0.5"]["global"]
    sc = np.concatenate([per_a[n][0] for n in sorted(per_a)])
    want_a = ap_from_matches(sc, np.concatenate([per_a[n][1] for n in sorted(per_a)])[None], 60, (0.5,))["0.5"]["global"]
    assert cmp["a"] == pytest.approx(100 * want_a) and cmp["diff"] > 0 and cmp["excludes_zero"]
    # several seeds: the statistic is the seed mean; one pair is the plain paired bootstrap
    one = pooled_bootstrap([(a, b)], n_boot=200)["ap"]["0.5"]["global"]
    assert one["diff"] == pytest.approx(cmp["diff"]) and one["low"] == pytest.approx(cmp["low"])
    two = pooled_bootstrap([(a, b), (a, a)], n_boot=200)["ap"]["0.5"]["global"]
    assert two["diff"] == pytest.approx(cmp["diff"] / 2) and two["per_seed"] == pytest.approx([cmp["diff"], 0.0])
    # unequal seed counts: every A with every B, the mean of A's seeds minus the mean of B's
    from world4v2x.eval.bootstrap import seed_pairs
    assert seed_pairs([a, b], [b, a]) == [(a, b), (b, a)]
    cross = pooled_bootstrap(seed_pairs([a, b], [a, a, b]), n_boot=200)["ap"]["0.5"]["global"]
    assert cross["a"] == pytest.approx((cmp["a"] + cmp["b"]) / 2) and cross["b"] == pytest.approx((2 * cmp["a"] + cmp["b"]) / 3)
    assert cross["diff"] == pytest.approx(cross["a"] - cross["b"]) and len(cross["per_seed"]) == 6
    with pytest.raises(CompareError, match="one per training seed"):
        seed_pairs([], [a])
    other = _results({"x": per_a["s0"]})
    with pytest.raises(CompareError, match="different scenarios"):
        paired_bootstrap(a, other)


def test_pooled_bootstrap_draws_each_result_once_and_a_memo_changes_no_float(monkeypatch):
    """A result in several pairs (every seed with every seed) is drawn once per replicate, and a
    memo kept across calls (``table``: the reference row against each row) reuses its replicates:
    the same floats as computing every pair afresh, for fewer AP computations."""
    from world4v2x.eval import bootstrap as bs

    rng = np.random.default_rng(5)
    res = []
    for m in range(4):
        per = {}
        for i in range(7):
            s = np.round(rng.random(12), 2)  # ties, some mixing TP and FP
            per[f"s{i}"] = (s, list(rng.random(12) < 0.3 + 0.1 * m), 9)
        res.append(_results(per))
    ref, rows = res[:2], [[res[2]], [res[3], res[2]]]

    def fresh(pairs):  # the statistic pair by pair, replicate by replicate: the definition
        names = sorted(pairs[0][0]["per_scenario"])
        draws = bs._draws(len(names), 150, 0)
        recs = [(bs._MultisetAP(bs._records(x["per_scenario"], names, 0)),
                 bs._MultisetAP(bs._records(y["per_scenario"], names, 0))) for x, y in pairs]
        d = np.array([np.mean([r[0](idx) - r[1](idx) for r in recs], axis=0) for idx in draws])
        return 100 * np.percentile(d, [100 * (1 - 0.95) / 2, 100 * (1 + 0.95) / 2], axis=0)  # the level's own floats

    calls = []
    orig = bs._MultisetAP.__call__
    monkeypatch.setattr(bs._MultisetAP, "__call__", lambda self, idx: calls.append(1) or orig(self, idx))
    memo, want_new = {}, [3, 1]  # the memo's first call draws both ref seeds and res 2; the next only res 3
    for row in rows:
        pairs = bs.seed_pairs(ref, row)
        want = fresh(pairs)
        calls.clear()
        plain = bs.pooled_bootstrap(pairs, n_boot=150)
        n_plain = len(calls)
        calls.clear()
        kept = bs.pooled_bootstrap(pairs, n_boot=150, memo=memo)
        n_kept = len(calls)
        for order, k in zip(bs.ORDERS, range(2)):
            assert plain["ap"]["0.5"][order] == kept["ap"]["0.5"][order]
            assert [plain["ap"]["0.5"][order]["low"], plain["ap"]["0.5"][order]["high"]] == list(want[:, k])
        # each distinct result once (each of the split and 150 draws): 2 + 1, then 2 + 2 without a memo
        assert n_plain == 151 * (len(ref) + len(row))
        assert n_kept == 151 * want_new.pop(0)


def test_bootstrap_intervals_equal_a_per_order_recomputation():
    """Both orders come from one concatenation per replicate: the interval of each order equals
    the one from recomputing that order's AP replicate by replicate, with the same draws."""
    from world4v2x.eval.ap import ap_from_matches
    from world4v2x.eval.bootstrap import _draws, paired_bootstrap

    rng = np.random.default_rng(3)
    per_a, per_b = {}, {}
    for i in range(5):  # scores interleave across scenarios, so the two orders differ
        n = int(rng.integers(3, 12))
        per_a[f"s{i}"] = (np.round(rng.random(n), 6), rng.random(n) < 0.7, n + 1)
        per_b[f"s{i}"] = (np.round(rng.random(n), 6), rng.random(n) < 0.5, n + 1)
    names = sorted(per_a)
    got = paired_bootstrap(_results(per_a), _results(per_b), n_boot=120, seed=4)["ap"]["0.5"]

    def ap(per, idx, order):
        sc = np.concatenate([per[names[i]][0] for i in idx])
        tp = np.concatenate([per[names[i]][1] for i in idx])
        return ap_from_matches(sc, tp[None], sum(per[names[i]][2] for i in idx), (0.5,))["0.5"][order]

    for order in ("global", "local"):
        d = [ap(per_a, idx, order) - ap(per_b, idx, order) for idx in _draws(5, 120, 4)]
        lo, hi = np.percentile(d, [2.5, 97.5])
        full = range(5)
        assert got[order]["diff"] == pytest.approx(100 * (ap(per_a, full, order) - ap(per_b, full, order)), abs=1e-12)
        assert got[order]["low"] == pytest.approx(100 * lo, abs=1e-12) and got[order]["high"] == pytest.approx(100 * hi, abs=1e-12)
    assert got["global"]["diff"] != got["local"]["diff"]


def test_multiset_ap_equals_concatenate_and_sort_bit_for_bit_with_ties():
    """The bootstrap's sort-free AP of a multiset of scenarios returns the same floats as
    concatenating the drawn scenarios' records in draw order and ranking them, also when
    scores tie across and within scenarios with mixed TP / FP flags."""
    from world4v2x.eval.ap import ap_from_matches
    from world4v2x.eval.bootstrap import ORDERS, _draws, _MultisetAP

    rng = np.random.default_rng(11)
    recs = []
    for i in range(7):
        n = int(rng.integers(0, 25)) if i else 0  # one scenario without detections
        recs.append((np.round(rng.random(n) * 20) / 20, rng.random(n) < 0.6, int(rng.integers(0, 30))))
    ms = _MultisetAP(recs)
    # the ties this test is about: across scenarios, and inside one scenario
    assert len(ms.mixed) >= 3 and any(len(f) > 1 for _, _, parts in ms.mixed for f in parts.values())
    for idx in [*_draws(7, 300, 5), np.array([3, 3, 3, 0, 0, 1, 5]), np.array([0] * 7)]:
        sc = np.concatenate([recs[i][0] for i in idx])
        tp = np.concatenate([recs[i][1] for i in idx])
        ref = ap_from_matches(sc, tp[None], sum(recs[i][2] for i in idx), (0.5,))["0.5"]
        got = ms(idx)
        assert [float(v) for v in got] == [ref[o] for o in ORDERS], idx


def test_rank_summary_orders_rows_and_groups_them_by_their_interval():
    """``table --ref``'s rank line: the reference's rank by seed-mean AP, and each other row under
    ahead of / within noise of / behind by the sign of its interval, not by the means alone."""
    from world4v2x.eval import rank_summary

    def res(ap):
        return {s: {"ap": {"0.7": {"global": ap}}} for s in ("sync", "async")}

    def diff(d, lo, hi):
        v = {"diff": d, "low": lo, "high": hi, "excludes_zero": lo > 0 or hi < 0}
        return {s: {"ap": {"0.7": {"global": v}}} for s in ("sync", "async")}

    rows = {"ref": [res(0.50), res(0.54)], "top": [res(0.60)], "near": [res(0.51)], "low": [res(0.40)], "new": [res(0.1)]}
    diffs = {"top": diff(-8.0, -10.0, -6.0), "near": diff(-1.0, -3.0, +1.0), "low": diff(+12.0, +9.0, +15.0)}
    line = rank_summary(rows, "ref", diffs)
    assert line.startswith("ref ranks 2 of 5 at async AP@0.7")
    assert "ahead of low +12.00 [+9.00, +15.00]" in line and "within noise of near -1.00 [-3.00, +1.00]" in line
    assert "behind top -8.00 [-10.00, -6.00]" in line and "no difference for new" in line
    # a row whose mean is above the reference's but whose interval holds zero is not "behind"
    diffs["top"] = diff(-8.0, -10.0, +0.5)
    assert "within noise of top -8.00 [-10.00, +0.50], near -1.00" in rank_summary(rows, "ref", diffs)
