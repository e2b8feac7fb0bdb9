"""What a person reads: the per-evaluation ``results.md`` line, the main job's ``report.md``, and
the frames kept for the figures. Tables of single results live in ``eval.report``."""

from __future__ import annotations

from pathlib import Path

from ..config import Config
from ..eval import method_table
from ..eval.report import interval_cell


def extras_line(r: dict) -> str:
    s, c, lat = r["stability"], r["communication"], r["latency_ms_per_frame"]
    return (f"stability: flip rate {s['flip_rate']:.3f} over {s['pairs']} consecutive GT pairs, centre jitter "
            f"{s['centre_jitter_m']:.3f} m; communication {c['mean_mb_per_frame']:.3f} MB/frame "
            f"(log2 bytes {c['log2_bytes']:.1f}); latency {lat['median']:.1f} ms/frame (median)"
            + (f"; {ghost_phrase(r['ghosts'])}" if r.get("ghosts") else "") + "\n")


def ghost_phrase(g: dict) -> str:
    return (f"ghosts {g['per_frame']:.2f}/frame (detections >= {g['distance_m']:g} m from every vehicle of the world "
            f"state), each lasting {g['mean_frames']:.1f} frames on average, longest {g['longest']}"
            + (f"; per frame by the frame's index in its scenario: "
               + ", ".join(f"{k} {v:.2f}" for k, v in g["per_frame_by_index"].items())
               if g.get("per_frame_by_index") else ""))


def agents_in_ego_frame(fin) -> list:
    """[(x, y, "ego"|"CAV"|"RSU", id)] of a frame's agents at their transmitted poses, ego frame."""
    from ..geometry import relative_transform

    out = []
    for k, (pose, rsu, aid) in enumerate(zip(fin.poses, fin.is_rsu, fin.agent_ids)):
        t = relative_transform(pose, fin.poses[0])
        out.append((float(t[0, 3]), float(t[1, 3]), "ego" if k == 0 else ("RSU" if rsu else "CAV"), aid))
    return out


class VisCollector:
    """Keeps a few consecutive frames of the first scenario for the figures."""

    def __init__(self, cfg: Config, start: int = 4, count: int = 4):
        self.cfg, self.start, self.count = cfg, start, count
        self.rows, self.maps, self.scenario = [], None, None
        self.map_agents, self.map_gt = [], None

    def __call__(self, fin, out, boxes, scores):
        if self.scenario is None:
            self.scenario = fin.scenario
        if fin.scenario != self.scenario or not self.start <= fin.frame < self.start + self.count:
            return
        agents = agents_in_ego_frame(fin)
        self.rows.append({"gt": fin.gt_boxes, "pred": boxes, "scores": scores, "title": f"frame {fin.frame}",
                          "agents": agents})
        if self.maps is None:
            self.maps = {"observability M^": out.m_hat[0, 0].cpu().numpy()}
            if out.belief is not None:
                self.maps["temporal belief |h| (mean over channels)"] = out.belief[0].abs().mean(0).cpu().numpy()
            self.map_agents, self.map_gt = agents, fin.gt_boxes

    def save(self, out: Path, tag: str):
        from ..viz import plot_detection_sequence, plot_maps

        if self.rows:
            plot_detection_sequence([(tag, self.rows)], out / f"{tag}_detections.png", self.cfg.data.eval_range)
        if self.maps:
            plot_maps(self.maps, out / f"{tag}_maps.png", self.cfg.data.lidar_range, self.map_agents, self.map_gt)


def bev_cell(results: dict, name: str) -> list | None:
    """The BEV cell size (m) a row was evaluated at, as its results record it (None if absent)."""
    return results[name]["sync"]["model"].get("bev_cell_m")


def bootstrap_cells(cmp: dict) -> str:
    """A minus B at sync / async AP@0.5 and AP@0.7 (global) as table cells; ``cmp``: setting ->
    ``pooled_bootstrap`` output."""
    return " | ".join(interval_cell(cmp[s]["ap"][thr]["global"]) for s in ("sync", "async") for thr in ("0.5", "0.7"))


def demo_report(results, comparisons, curves, timings, ckpts, missing, data, trained, rows, visibility=None, sweeps=None,
            sweep_frames=0, bandwidth=None, pairs=None, references=None, reused=0, reference_rows=(),
                sweep_tables=None, bandwidth_md="", occlusion=None) -> str:
    """The main job's report.md. ``references``: row -> the World4V2X row it was compared with
    (every row of ``comparisons``); ``reference_rows``: the rows that are references themselves;
    ``sweep_tables`` (kind -> markdown) and ``bandwidth_md``: the sweeps' and the curve's own tables."""
    any_res = next(iter(next(iter(results.values())).values()))
    lines = ["# World4V2X demo report", "",
             f"Dataset: simulated `demo` preset in `{data}` (test split: {len(any_res.get('per_scenario', {}))} scenarios, "
             f"{any_res['frames']} frames, {any_res['num_gt']} GT boxes; fixed ego = "
             f"{any_res['protocol']['test_ego']}, protocol `{any_res['protocol']['name']}`). "
             f"Models: {'trained in this run' if trained else 'shipped checkpoints'} "
             f"({', '.join(f'{k}: `{v}`' for k, v in ckpts.items())}).",
             "Async = 200 ms transmission + 10 ms backbone delay (2 frames) and pose noise 0.2 m / 0.2 deg on non-ego agents.",
             "Numbers come from simulated data and CPU-sized training: they are not comparable in kind with the "
             "paper's V2XSet figures.", ""]
    if missing:
        lines += [f"Not available (no {'training step' if trained else 'shipped checkpoint'}): {', '.join(missing)}.", ""]
    labels = {n: rows.get(n, ("", n))[1] for n in results}
    lines += ["## AP (paper Table 1 shape)", "",
              "Every row: the same PointPillars encoder and CenterPoint head, the same recipe, the same protocol; "
              "MB/frame and flip rate in the async setting.", "",
              method_table(results, "global", labels), method_table(results, "local", labels)]
    if comparisons:
        lines += ["## Every row against World4V2X (Table 2 ablations first): World4V2X minus the row, AP % (global sort)", "",
                  "Each row against the World4V2X row of its own BEV grid (column `against`); 95 % paired bootstrap "
                  "interval over the test scenarios (2,000 replicates); a positive difference means World4V2X is ahead.", "",
                  "| Row | what | against | cell (m) | sync AP@0.5 | sync AP@0.7 | async AP@0.5 | async AP@0.7 |",
                  "|---|---|---|---|---|---|---|---|"]
        for name, cmp in comparisons.items():
            cell = bev_cell(results, name)
            lines.append(f"| {name} | {rows.get(name, ('', name))[1]} | {references[name]} | "
                         f"{f'{cell[0]:g}' if cell else '?'} | " + bootstrap_cells(cmp) + " |")
        no_ref = [n for n in results if n not in reference_rows and n not in comparisons]
        if no_ref:
            lines += ["", f"Not compared (no World4V2X row on their grid): {', '.join(no_ref)}."]
        lines += ["", "`*`: the interval excludes zero.", ""]
    if pairs:
        lines += ["## What TCE + CDR add: each World4V2X row minus its Model 3 control, AP % (global sort)", "",
                  "The same change (grid, aggregation) made to both rows, the same recipe; 95 % paired bootstrap "
                  "interval over the test scenarios.", "",
                  "| World4V2X row | its control | sync AP@0.5 | sync AP@0.7 | async AP@0.5 | async AP@0.7 |",
                  "|---|---|---|---|---|---|"]
        for (a, b), cmp in pairs.items():
            lines.append(f"| {a} | {b} | " + bootstrap_cells(cmp) + " |")
        lines += ["", "`*`: the interval excludes zero.", ""]
    lines += ["## Stability, communication, latency (async)", "",
              "| Method | flip rate | centre jitter (m) | ghosts/frame | ghost frames (mean) | MB/frame | log2 bytes | ms/frame |",
              "|---|---|---|---|---|---|---|---|"]
    for name, r in results.items():
        a = r["async"]
        g = a.get("ghosts")
        ghosts = f"{g['per_frame']:.2f} | {g['mean_frames']:.1f}" if g else "- | -"
        lines.append(f"| {name} | {a['stability']['flip_rate']:.3f} | {a['stability']['centre_jitter_m']:.3f} | {ghosts} | "
                     f"{a['communication']['mean_mb_per_frame']:.3f} | {a['communication']['log2_bytes']:.1f} | "
                     f"{a['latency_ms_per_frame']['median']:.1f} |")
    if visibility:
        lines += ["", "## What a world model is for: every vehicle as ground truth (async)", "",
                  "Ground truth: every vehicle within the evaluation range, CAVs included (`--gt all`; the field's "
                  "protocol above counts only vehicles a member agent hits now). Recall at IoU 0.5 / 0.7 of the "
                  "detections behind the AP figure, by class: `visible` (hit now by a member agent), "
                  "`occluded_recent` (not hit now, hit within the last 1 s), `unseen`, `cav` (another CAV).", "",
                  "| Method | " + " | ".join(f"{c} (n) | {c} R@0.5 | {c} R@0.7" for c in next(iter(visibility.values()))["recall_by_visibility"]) + " |",
                  "|---|" + "---|---|---|" * len(next(iter(visibility.values()))["recall_by_visibility"])]
        for name, r in visibility.items():
            cells = []
            for c, v in r["recall_by_visibility"].items():
                f = lambda x: "-" if x is None else f"{100 * x:.1f}"  # noqa: E731
                cells += [str(v["objects"]), f(v["recall@0.5"]), f(v["recall@0.7"])]
            lines.append(f"| {name} | " + " | ".join(cells) + " |")
        lines += ["", "AP by distance from the ego (`--gt all`, async, AP@0.7 global):", "",
                  "| Method | " + " | ".join(next(iter(visibility.values()))["ap_by_distance"]) + " |",
                  "|---|" + "---|" * len(next(iter(visibility.values()))["ap_by_distance"])]
        for name, r in visibility.items():
            lines.append(f"| {name} | " + " | ".join(f"{100 * v['ap']['0.7']['global']:.2f} (GT {v['num_gt']})"
                                                     for v in r["ap_by_distance"].values()) + " |")
    elif visibility is not None:
        lines += ["", "Recall by visibility: the test data has no `world_state.json` (simulated before it existed, "
                  "or real data): not measured."]
    if sweeps:
        lines += ["", f"## Robustness sweeps (async setting, one quantity changed; first {sweep_frames} test frames)", ""]
        for kind, res in sweeps.items():
            lines += [(sweep_tables or {}).get(kind, ""), f"![sweep {kind}](sweep_{kind}.png)", ""]
    if bandwidth:
        lines += ["", f"## AP against communication volume (async; first {sweep_frames} test frames)", "",
                  "Each method at several levels of its own bandwidth setting (an evaluation override: the weights "
                  "are the same). World4V2X sends only the cells whose observability M exceeds the threshold.", "",
                  bandwidth_md, "![bandwidth](bandwidth.png)", ""]
    if occlusion:
        o = occlusion
        lines += ["", "## Beyond the sensors: a vehicle hidden behind an occluder (urban)", "",
                  f"`urban_occlusion.gif`: the urban test scenario `{o['scenario']}`, where vehicle {o['vehicle']} stays "
                  f"in range but hit by no agent for {o['frames']} frames from frame {o['first_frame']}"
                  f"{' and then comes back into view' if o['seen_again'] else ''}; streamed by `{o['checkpoint']}` "
                  f"({o['setting']}) with the observability M^ and the belief |h| beside the frame, ground truth that "
                  "remembers (`--gt recent`), GT coloured by visibility class.", "", "![urban](urban_occlusion.gif)", ""]
    lines += ["", "## Figures", "",
              "- `fig5_detections.png`: consecutive async frames of the first test scenario, ego frame in metres; "
              "true positives (IoU >= 0.5) green, false positives red, missed GT dashed blue; ego, CAVs and RSUs marked",
              "- `fig6_maps.png`: observability M^ and temporal belief h of World4V2X, agents and GT marked",
              "- `fig4_pose_noise.png`: AP@0.7 against pose-noise level (the noise sweep)",
              "- `sweep_{delay,loss,noise}.png`: AP@0.7 and AP@0.5 against each sweep's level", "",
              "![fig5](fig5_detections.png)", "", "![fig6](fig6_maps.png)", "", "![fig4](fig4_pose_noise.png)", "",
              "## Timings (s)", "", *(f"- {k}: {v:.0f}" for k, v in timings.items()), "",
              f"{reused} of the visibility, sweep and bandwidth runs were the async evaluation's own setting and were "
              "served from it (the same detections: the stream is deterministic), not streamed again.", ""]
    return "\n".join(lines)
