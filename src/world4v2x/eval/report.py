"""Results as JSON and markdown tables."""

from __future__ import annotations


def ap_table(results: dict, title: str = "") -> str:
    """One results dict (``evaluate`` output) -> markdown table, both orders labelled."""
    rows = ["| IoU | AP (global sort) | AP (local sort, OpenCOOD/OPV2V paper) |", "|---|---|---|"]
    for thr, v in results["ap"].items():
        rows.append(f"| {thr} | {100 * v['global']:.2f} | {100 * v['local']:.2f} |")
    head = f"**{title}** (GT {results['num_gt']}, detections {results['num_pred']})\n\n" if title else ""
    return head + "\n".join(rows) + "\n"


def method_table(rows: dict, order: str = "global", labels: dict | None = None) -> str:
    """Paper Table 1 shape: rows = methods, columns = sync/async AP@0.5 and AP@0.7, then the
    async MB per frame and flip rate, and the async ghosts per frame, when the results hold them.

    ``rows``: method -> {"sync": evaluate-output, "async": evaluate-output}; ``labels``: method ->
    what the row is (a column when given).
    """
    label = {"global": "global sort: all detections of the split ranked by score (the standard)",
             "local": "local sort: per-frame lists in frame order (OpenCOOD default, OPV2V paper)"}[order]
    extra = any("communication" in (r.get("async") or {}) for r in rows.values())
    ghosts = any("ghosts" in (r.get("async") or {}) for r in rows.values())
    head = "| Method |" + (" what |" if labels else "") + " Sync AP@0.5 | Sync AP@0.7 | Async AP@0.5 | Async AP@0.7 |"
    head += " MB/frame | flip rate |" if extra else ""
    head += " ghosts/frame |" if ghosts else ""
    out = [f"AP in %, {label}", "", head, "|---|" + ("---|" if labels else "") + "---|" * (4 + 2 * extra + ghosts)]
    for name, r in rows.items():
        cells = [labels.get(name, "")] if labels else []
        for setting in ("sync", "async"):
            for thr in ("0.5", "0.7"):
                v = r.get(setting)
                cells.append(f"{100 * v['ap'][thr][order]:.2f}" if v else "-")
        if extra:
            a = r.get("async") or {}
            cells.append(f"{a['communication']['mean_mb_per_frame']:.3f}" if "communication" in a else "-")
            cells.append(f"{a['stability']['flip_rate']:.3f}" if "stability" in a else "-")
        if ghosts:
            g = (r.get("async") or {}).get("ghosts")
            cells.append(f"{g['per_frame']:.2f}" if g else "-")
        out.append(f"| {name} | " + " | ".join(cells) + " |")
    return "\n".join(out) + "\n"


def visibility_table(results: dict) -> str:
    """Recall by visibility class and AP by distance (results evaluated with data.gt = all)."""
    rv, ad = results.get("recall_by_visibility"), results.get("ap_by_distance")
    if not rv:
        return ""
    if results.get("ground_truth") == "recent":
        dc = results.get("dont_care") or {}
        head = (f"Ground truth that remembers (`--gt recent`): visible now, seen by a member agent within the last "
                f"frames, and the CAVs; {dc.get('boxes', 0)} unseen vehicle-frames are don't-care, "
                f"{dc.get('detections_removed', 0)} detections on them neither TP nor FP.")
    else:
        head = "Ground truth: every vehicle in range, CAVs included (`--gt all`)."
    out = [f"{head} Recall of the detections behind the AP figure, by class:", "",
           "| class | objects | recall@0.5 | recall@0.7 |", "|---|---|---|---|"]
    cell = lambda v: "-" if v is None else f"{100 * v:.1f}"  # noqa: E731
    for name, r in rv.items():
        out.append(f"| {name} | {r['objects']} | {cell(r['recall@0.5'])} | {cell(r['recall@0.7'])} |")
    ra = results.get("recall_by_age")
    if ra:
        out += ["", "Recall of the occluded_recent vehicles by the frames since a member agent last hit them (10 Hz):", "",
                "| frames out of sight | objects | recall@0.5 | recall@0.7 |", "|---|---|---|---|"]
        for name, r in ra.items():
            out.append(f"| {name} | {r['objects']} | {cell(r['recall@0.5'])} | {cell(r['recall@0.7'])} |")
    if ad:
        out += ["", "| distance from the ego (m) | GT | AP@0.5 (global) | AP@0.7 (global) |", "|---|---|---|---|"]
        for name, r in ad.items():
            out.append(f"| {name} | {r['num_gt']} | {100 * r['ap']['0.5']['global']:.2f} | {100 * r['ap']['0.7']['global']:.2f} |")
    return "\n".join(out) + "\n"


def interval_cell(v: dict) -> str:
    """One bootstrap difference (``pooled_bootstrap`` entry) as ``+d [lo, hi]``, `` *`` where the
    interval excludes zero."""
    return f"{v['diff']:+.2f} [{v['low']:+.2f}, {v['high']:+.2f}]{' *' if v['excludes_zero'] else ''}"


def rank_summary(rows: dict, ref: str, diffs: dict, setting: str = "async", thr: str = "0.7") -> str:
    """Where ``ref`` stands among the rows at one setting's AP@``thr`` (global sort, seed means):
    its rank, then the other rows by what ``ref`` minus the row says: ahead of it (interval above
    zero), within noise (interval holds zero), behind it (interval below zero), each with its
    interval. ``rows`` and ``diffs`` as for :func:`table_one`; a row without a difference is
    left out of the three lists and said so."""
    def ap(seeds):
        return _mean([100 * r[setting]["ap"][thr]["global"] for r in seeds])

    order = sorted(rows, key=lambda n: -ap(rows[n]))
    groups = {"ahead of": [], "within noise of": [], "behind": []}
    missing = []
    for name in order:
        if name == ref:
            continue
        v = ((diffs.get(name) or {}).get(setting) or {}).get("ap", {}).get(thr, {}).get("global")
        if v is None:
            missing.append(name)
            continue
        key = "within noise of" if not v["excludes_zero"] else ("ahead of" if v["diff"] > 0 else "behind")
        groups[key].append(f"{name} {interval_cell(v).removesuffix(' *')}")
    line = (f"{ref} ranks {order.index(ref) + 1} of {len(order)} at {setting} AP@{thr} (global sort, seed means); "
            + "; ".join(f"{k} {', '.join(v)}" for k, v in groups.items() if v))
    if missing:
        line += f"; no difference for {', '.join(missing)}"
    return line + "."


def _mean(values) -> float | None:
    values = [v for v in values if v is not None]
    return sum(values) / len(values) if values else None


def table_one(rows: dict, ref: str | None = None, diffs: dict | None = None, latency: dict | None = None) -> str:
    """The README's Table 1 in one table: per method the seed means of sync / async AP@0.5 and
    AP@0.7 as ``global (local)``, the async MB per frame, flip rate and ghosts per frame, the
    ego-side latency where ``latency`` (method -> ms) has it, and ``ref`` minus the row at sync and
    async AP@0.7 with its interval (``diffs``: method -> {setting: ``pooled_bootstrap`` output}).

    ``rows``: method -> list of {"sync": evaluate-output, "async": evaluate-output}, one per
    training seed."""
    head = ["Row", "seeds", "sync AP@0.5", "sync AP@0.7", "async AP@0.5", "async AP@0.7", "MB/frame", "async flip rate",
            "ghosts/frame"]
    if latency is not None:
        head.append("ego-side ms")
    if ref is not None:
        head += [f"{ref} minus the row, sync AP@0.7", f"{ref} minus the row, async AP@0.7"]
    out = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for name, seeds in rows.items():
        cells = [name, str(len(seeds))]
        for setting in ("sync", "async"):
            for thr in ("0.5", "0.7"):
                g = _mean([100 * r[setting]["ap"][thr]["global"] for r in seeds])
                loc = _mean([100 * r[setting]["ap"][thr]["local"] for r in seeds])
                cells.append(f"{g:.2f} ({loc:.2f})")
        a = [r["async"] for r in seeds]
        mb = _mean([x["communication"]["mean_mb_per_frame"] if "communication" in x else None for x in a])
        flip = _mean([x["stability"]["flip_rate"] if "stability" in x else None for x in a])
        ghosts = _mean([x["ghosts"]["per_frame"] if x.get("ghosts") else None for x in a])
        cells += ["-" if mb is None else f"{mb:.3f}", "-" if flip is None else f"{flip:.3f}",
                  "-" if ghosts is None else f"{ghosts:.2f}"]
        if latency is not None:
            ms = latency.get(name)
            cells.append("-" if ms is None else f"{ms:.0f}")
        if ref is not None:
            for setting in ("sync", "async"):
                v = ((diffs or {}).get(name) or {}).get(setting)
                if name == ref or v is None:
                    cells.append("-")
                else:
                    cells.append(interval_cell(v["ap"]["0.7"]["global"]))
        out.append("| " + " | ".join(cells) + " |")
    return "\n".join(out) + "\n"
