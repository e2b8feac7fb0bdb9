"""Paired bootstrap over scenarios: is method A's AP different from method B's, beyond noise?

Both results must come from the same split (the same scenarios). One bootstrap replicate draws
the split's scenarios with replacement and computes each method's AP over that multiset exactly
(the per-scenario match records of ``evaluate(..., per_scenario=True)`` concatenated, in the
method's local order or re-sorted globally), then the difference. The interval is the 2.5 / 97.5
percentile of the replicates (95 %); the point estimate is the difference on the split itself.
Scenarios, not frames, are resampled: frames of one scenario are strongly correlated.
"""

from __future__ import annotations

import numpy as np

from .ap import voc_ap


class CompareError(ValueError):
    """The two results cannot be compared; the message says why."""


def _records(per: dict, names: list, thr_index: int):
    return [(np.asarray(per[n]["scores"], dtype=np.float64), np.asarray(per[n]["tp"][thr_index], dtype=bool),
             int(per[n]["num_gt"])) for n in names]


ORDERS = ("global", "local")


class _MultisetAP:
    """The AP (both ``ORDERS``) of any multiset of scenarios, from their match records, exactly as
    ``ap_from_matches`` computes it on the scenarios' records concatenated in the draw's order,
    without a sort per multiset.

    Local order: the concatenation itself. Global order: the stable sort of the concatenation by
    score is the one ranking of all the split's detections (sorted once), each repeated as often as
    its scenario was drawn, except inside a tie of equal scores: there the concatenation's position
    decides, i.e. the draw order of the scenarios. A tie whose TP flags are all equal ranks to the
    same flag sequence in any order; only ties mixing TP and FP (a few per split) are laid out in
    draw order. The flag sequence equals the sorted concatenation's, so ``voc_ap`` returns the
    same floats (tested against the concatenate-and-sort computation)."""

    def __init__(self, recs):
        self.tp = [r[1] for r in recs]
        self.num_gt = np.array([r[2] for r in recs], dtype=np.int64)
        lens = [len(r[0]) for r in recs]
        sc = np.concatenate([r[0] for r in recs]) if recs else np.zeros(0)
        tp = np.concatenate(self.tp) if recs else np.zeros(0, bool)
        scn = np.repeat(np.arange(len(recs)), lens)
        o = np.argsort(-sc, kind="stable")
        self.tp_sorted, self.scn_sorted, ss = tp[o], scn[o], sc[o]
        bounds = np.r_[0, np.nonzero(ss[1:] != ss[:-1])[0] + 1, len(ss)] if len(ss) else np.zeros(1, np.int64)
        self.mixed = []  # (first, end, {scenario: its flags in the tie, in its own order})
        for a, b in zip(bounds[:-1], bounds[1:]):
            if b - a > 1 and self.tp_sorted[a:b].any() and not self.tp_sorted[a:b].all():
                g, f = self.scn_sorted[a:b], self.tp_sorted[a:b]
                self.mixed.append((int(a), int(b), {int(i): f[g == i] for i in np.unique(g)}))
        # the mixed ties' detections as flat arrays (tie, scenario, flag), grouped by scenario and,
        # inside a scenario, by tie and then the scenario's own order: a draw lays every tie out
        # with a few array operations, not a loop over the ties (bf16 scores make hundreds)
        pos = np.concatenate([np.arange(a, b) for a, b, _ in self.mixed]) if self.mixed else np.zeros(0, np.int64)
        tie = np.repeat(np.arange(len(self.mixed)), [b - a for a, b, _ in self.mixed]).astype(np.int64)
        by_scn = np.argsort(self.scn_sorted[pos], kind="stable")
        self.m_tie, self.m_tp = tie[by_scn], self.tp_sorted[pos][by_scn]
        self.m_count = np.bincount(self.scn_sorted[pos], minlength=len(recs)).astype(np.int64)
        self.m_start = np.r_[0, np.cumsum(self.m_count)[:-1]].astype(np.int64)
        self.m_first = np.array([a for a, _, _ in self.mixed], dtype=np.int64)

    def __call__(self, idx) -> np.ndarray:
        ngt = int(self.num_gt[idx].sum())
        local = np.concatenate([self.tp[i] for i in idx]) if len(idx) else np.zeros(0, bool)
        w = np.bincount(idx, minlength=len(self.tp))[self.scn_sorted]
        glob = np.repeat(self.tp_sorted, w)
        if self.mixed:
            # every drawn copy of a mixed tie's detections, in draw order (scenario by scenario),
            # then stably by tie: each tie's flags in the concatenation's order, ties in rank order
            lens = self.m_count[idx]
            total = int(lens.sum())
            if total:
                offs = np.r_[0, np.cumsum(lens)[:-1]]
                e = np.repeat(self.m_start[idx] - offs, lens) + np.arange(total)
                ties = self.m_tie[e]
                o = np.argsort(ties, kind="stable")
                n_t = np.bincount(ties, minlength=len(self.mixed))
                end = np.cumsum(w)
                at = np.where(self.m_first > 0, end[np.maximum(self.m_first - 1, 0)], 0)
                first = np.cumsum(n_t) - n_t
                glob[np.repeat(at - first, n_t) + np.arange(total)] = self.m_tp[e[o]]
        ap = {"global": voc_ap(glob, ngt), "local": voc_ap(local, ngt)}
        return np.array([ap[o] for o in ORDERS])


def paired_bootstrap(res_a: dict, res_b: dict, n_boot: int = 2000, seed: int = 0, level: float = 0.95) -> dict:
    """``res_a``/``res_b``: one setting's results (with ``per_scenario``). Returns, per threshold
    and order, AP of A, AP of B, A - B and its ``level`` interval (AP in %), plus the scenario count."""
    return pooled_bootstrap([(res_a, res_b)], n_boot, seed, level)


def pooled_bootstrap(pairs: list, n_boot: int = 2000, seed: int = 0, level: float = 0.95, memo: dict | None = None) -> dict:
    """Several training seeds of the same two methods: ``pairs`` = [(res_a, res_b), ...], one per
    seed (or every A seed with every B seed: ``seed_pairs``), all on the same split. The statistic
    is the mean over the pairs of A - B; every replicate draws
    ONE multiset of scenarios and applies it to every seed's pair, so the interval covers both the
    scenario sampling and (through the mean) the seeds actually trained. ``a`` / ``b`` are seed
    means; ``per_seed`` the pairs' own differences. With one pair this is ``paired_bootstrap``.

    Each result's AP is drawn once per replicate however many pairs it is in; ``memo``, a dict the
    caller keeps, carries those replicates over to later calls with the same split, ``n_boot`` and
    ``seed`` (``table``: the reference row against every other row); it keys each result by
    identity and keeps it alive. The same floats either way."""
    if not pairs:
        raise CompareError("no pair of results to compare")
    for res_a, res_b in pairs:
        _check_pair(res_a, res_b)
    names = sorted(pairs[0][0]["per_scenario"])
    for res_a, _ in pairs[1:]:
        if sorted(res_a["per_scenario"]) != names:
            raise CompareError("the seeds' results cover different scenarios: the same split is needed for every seed")
    thr = pairs[0][0].get("thresholds") or list(pairs[0][0]["ap"])
    draws = _draws(len(names), n_boot, seed)
    out = {"scenarios": len(names), "n_boot": n_boot, "level": level, "pairs": len(pairs), "ap": {}}
    memo = {} if memo is None else memo
    for k, t in enumerate(thr):
        def multiset(res):  # one per result and threshold; from the memo, its replicates come too
            key = ("ap", id(res), k, n_boot, seed, tuple(names))
            if key not in memo:  # the result is kept with it, so that its id stays its own
                memo[key] = (_MultisetAP(_records(res["per_scenario"], names, k)), res)
            return memo[key][0]

        recs = [(multiset(a), multiset(b)) for a, b in pairs]
        out["ap"][t] = dict(zip(ORDERS, _pooled_intervals(recs, _MultisetAP.__call__, draws, level, memo)))
    return out


def seed_pairs(a: list, b: list) -> list:
    """The (A, B) pairs that make a seed-pooled comparison of A's and B's training seeds: paired in
    order when both have as many, every A with every B otherwise. Either way the pooled statistic,
    the mean over the pairs of A - B, is the mean over A's seeds minus the mean over B's (each seed
    weighs the same), and every replicate applies one draw of scenarios to all of them."""
    if not a or not b:
        raise CompareError("no results to compare: each side needs one per training seed")
    return list(zip(a, b)) if len(a) == len(b) else [(x, y) for x in a for y in b]


def _draws(n: int, n_boot: int, seed: int) -> np.ndarray:
    """(n_boot, n) scenario indices: one multiset of the n scenarios per replicate."""
    return np.random.default_rng(seed).integers(0, n, size=(n_boot, n))


def _pooled_intervals(recs: list, stat, draws: np.ndarray, level: float, memo: dict | None = None) -> list:
    """``recs``: per seed (A's records, B's records); ``stat(records, scenario indices)`` K
    fractions at once (an array; the AP in both orders from one concatenation). Per statistic, the
    seed-mean of A - B on the split and its ``level`` interval over ``draws`` (each replicate
    applied to every seed), in %. A records object in several pairs is evaluated once per draw;
    ``memo`` keeps those evaluations (with the object, so that its id stays its own)."""
    full = np.arange(draws.shape[1])
    memo = {} if memo is None else memo

    def evaluated(r):
        key = ("stat", id(r))
        if key not in memo:
            memo[key] = (np.atleast_1d(stat(r, full)), np.array([np.atleast_1d(stat(r, idx)) for idx in draws]), r)
        return memo[key]

    ev = [(evaluated(ra), evaluated(rb)) for ra, rb in recs]
    a = np.array([ea[0] for ea, _ in ev])  # (seeds, K)
    b = np.array([eb[0] for _, eb in ev])
    d = np.mean([ea[1] - eb[1] for ea, eb in ev], axis=0)  # (n_boot, K)
    lo, hi = np.percentile(d, [100 * (1 - level) / 2, 100 * (1 + level) / 2], axis=0)
    return [{"a": 100 * a[:, k].mean(), "b": 100 * b[:, k].mean(), "diff": 100 * (a[:, k] - b[:, k]).mean(),
             "low": 100 * lo[k], "high": 100 * hi[k], "excludes_zero": bool(lo[k] > 0 or hi[k] < 0),
             "per_seed": [100 * v for v in (a[:, k] - b[:, k])]} for k in range(a.shape[1])]


def flip_bootstrap(pairs: list, n_boot: int = 2000, seed: int = 0, level: float = 0.95) -> dict | None:
    """The temporal flip rate (``eval.stability``) of A minus B with the same scenario resampling as
    ``pooled_bootstrap`` (one multiset of scenarios per replicate for every seed; a replicate's
    flip rate is its flips over its pairs). Flip rates in %, lower is steadier. None when a result
    has no per-scenario stability counts (written before they existed)."""
    if not pairs or any("per_scenario" not in r.get("stability", {}) for pr in pairs for r in pr):
        return None
    for res_a, res_b in pairs:
        _check_pair(res_a, res_b)
        if set(res_a["stability"]["per_scenario"]) != set(res_b["stability"]["per_scenario"]):
            raise CompareError("the two results' stability counts cover different scenarios: same split needed")
    names = sorted(pairs[0][0]["stability"]["per_scenario"])

    def counts(r):
        per = r["stability"]["per_scenario"]
        return (np.array([per[n]["flips"] for n in names], dtype=np.float64),
                np.array([per[n]["pairs"] for n in names], dtype=np.float64))

    def rate(c, idx):
        f, p = c[0][idx].sum(), c[1][idx].sum()
        return f / p if p > 0 else 0.0

    recs = [(counts(a), counts(b)) for a, b in pairs]
    return _pooled_intervals(recs, rate, _draws(len(names), n_boot, seed), level)[0] | {"scenarios": len(names)}


def ghost_bootstrap(pairs: list, n_boot: int = 2000, seed: int = 0, level: float = 0.95) -> dict | None:
    """Ghosts per frame (``eval.ghosts``) of A minus B, with the same scenario resampling as
    ``pooled_bootstrap`` (a replicate's rate is its ghosts over its frames); lower is better.
    Not in %: ghosts per frame. None when a result has no ghost counts (no world state)."""
    if not pairs or any("per_scenario" not in (r.get("ghosts") or {}) for pr in pairs for r in pr):
        return None
    for res_a, res_b in pairs:
        _check_pair(res_a, res_b)
        if set(res_a["ghosts"]["per_scenario"]) != set(res_b["ghosts"]["per_scenario"]):
            raise CompareError("the two results' ghost counts cover different scenarios: same split needed")
    names = sorted(pairs[0][0]["ghosts"]["per_scenario"])

    def counts(r):
        per = r["ghosts"]["per_scenario"]
        return (np.array([per[n]["ghosts"] for n in names], dtype=np.float64),
                np.array([per[n]["frames"] for n in names], dtype=np.float64))

    def rate(c, idx):
        g, f = c[0][idx].sum(), c[1][idx].sum()
        return g / f if f > 0 else 0.0

    recs = [(counts(a), counts(b)) for a, b in pairs]
    iv = _pooled_intervals(recs, rate, _draws(len(names), n_boot, seed), level)[0]
    unscale = {k: (v / 100 if isinstance(v, float) else [x / 100 for x in v] if k == "per_seed" else v) for k, v in iv.items()}
    return unscale | {"scenarios": len(names)}


def _check_pair(res_a: dict, res_b: dict) -> None:
    for name, r in (("A", res_a), ("B", res_b)):
        if "per_scenario" not in r:
            raise CompareError(f"results {name} hold no per-scenario records (written before `compare` existed: "
                               "re-run `world4v2x eval`)")
    pa, pb = res_a["per_scenario"], res_b["per_scenario"]
    if set(pa) != set(pb):
        only = sorted(set(pa) ^ set(pb))[:4]
        raise CompareError(f"the two results cover different scenarios (e.g. {', '.join(only)}): same split needed")
    for n in pa:
        if pa[n]["num_gt"] != pb[n]["num_gt"]:
            raise CompareError(f"scenario {n}: {pa[n]['num_gt']} vs {pb[n]['num_gt']} GT boxes: not the same ground truth")


def recall_bootstrap(pairs: list, n_boot: int = 2000, seed: int = 0, level: float = 0.95) -> dict | None:
    """Recall by visibility class of A minus B (``results["recall_counts"]``, ``--gt all`` /
    ``recent``) with the same scenario resampling as ``pooled_bootstrap``: a replicate's recall of
    a class is its matched objects over its objects. ``{class: {"recall@0.5": interval, ...}}`` in
    %, only the classes with objects; None when a result has no recall counts."""
    if not pairs or any("recall_counts" not in r for pr in pairs for r in pr):
        return None
    for res_a, res_b in pairs:
        _check_pair(res_a, res_b)
        if set(res_a["recall_counts"]["per_scenario"]) != set(res_b["recall_counts"]["per_scenario"]):
            raise CompareError("the two results' recall counts cover different scenarios: same split needed")
    rc = pairs[0][0]["recall_counts"]
    thr = rc["thresholds"]
    # the rows every result counts (results written before the occlusion-age rows have the classes only)
    classes = [c for c in rc["classes"] if all(c in r["recall_counts"]["classes"] for pr in pairs for r in pr)]
    names = sorted(rc["per_scenario"])

    def counts(r):
        per, cols = r["recall_counts"]["per_scenario"], [r["recall_counts"]["classes"].index(c) for c in classes]
        return (np.array([per[n]["objects"] for n in names], dtype=np.float64)[:, cols],  # (S, C)
                np.array([per[n]["hits"] for n in names], dtype=np.float64)[:, :, cols])  # (S, T, C)

    recs = [(counts(a), counts(b)) for a, b in pairs]
    present = recs[0][0][0].sum(axis=0) > 0

    def recall(c, idx):
        obj, hit = c[0][idx].sum(axis=0), c[1][idx].sum(axis=0)  # (C,), (T, C)
        return (hit / np.maximum(obj, 1)).ravel()

    iv = _pooled_intervals(recs, recall, _draws(len(names), n_boot, seed), level)
    out = {}
    for k, t in enumerate(thr):
        for c, name in enumerate(classes):
            if present[c]:
                out.setdefault(name, {"objects": int(recs[0][0][0][:, c].sum())})[f"recall@{t}"] = iv[k * len(classes) + c]
    return out | {"scenarios": len(names)}


def compare_table(cmp: dict, setting: str, label_a: str, label_b: str) -> str:
    """Markdown table of one setting's comparison (with the flip-rate row when ``cmp["flip_rate"]``)."""
    lines = [f"**{setting}**: A = {label_a}, B = {label_b}; {cmp['scenarios']} scenarios, {cmp['n_boot']} paired "
             f"bootstrap replicates, {int(100 * cmp['level'])} % interval of A - B (AP %)", "",
             "| IoU | order | A | B | A - B | interval | excludes 0 |", "|---|---|---|---|---|---|---|"]
    for t, orders in cmp["ap"].items():
        for order, v in orders.items():
            lines.append(f"| {t} | {order} | {v['a']:.2f} | {v['b']:.2f} | {v['diff']:+.2f} | "
                         f"[{v['low']:+.2f}, {v['high']:+.2f}] | {'yes' if v['excludes_zero'] else 'no'} |")
    f = cmp.get("flip_rate")
    if f:
        lines.append(f"| flip rate % (lower is steadier) | - | {f['a']:.2f} | {f['b']:.2f} | {f['diff']:+.2f} | "
                     f"[{f['low']:+.2f}, {f['high']:+.2f}] | {'yes' if f['excludes_zero'] else 'no'} |")
    g = cmp.get("ghosts")
    if g:
        lines.append(f"| ghosts per frame (lower is better) | - | {g['a']:.2f} | {g['b']:.2f} | {g['diff']:+.2f} | "
                     f"[{g['low']:+.2f}, {g['high']:+.2f}] | {'yes' if g['excludes_zero'] else 'no'} |")
    for name, row in (cmp.get("recall") or {}).items():
        if name == "scenarios":
            continue
        for key, v in row.items():
            if key != "objects":
                lines.append(f"| {key} of {name} ({row['objects']} objects), % | - | {v['a']:.2f} | {v['b']:.2f} | "
                             f"{v['diff']:+.2f} | [{v['low']:+.2f}, {v['high']:+.2f}] | {'yes' if v['excludes_zero'] else 'no'} |")
    return "\n".join(lines)
