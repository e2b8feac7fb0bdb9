"""The paired bootstrap's AP of a multiset of scenarios (``eval.bootstrap._MultisetAP``), against
concatenating the drawn scenarios' records and ranking them (the definition), on bf16-like scores.

    python benchmarks/bootstrap_speed.py --json bench_out/bootstrap_speed.json

A split like Table 1's (24 scenarios, 600 detections each, one IoU threshold, both sort orders);
scores rounded to bf16's 8-bit significand, as a bf16 evaluation writes them, so hundreds of
score ties mix true and false positives. Both implementations run the same draws; the AP they
return must be the same floats. ``compare`` runs this 2,000 times per threshold and model.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import write_json  # noqa: E402

import numpy as np


def bf16(x: np.ndarray) -> np.ndarray:
    """float32 values with their significand cut to bf16's 8 bits (round to nearest even)."""
    u = np.asarray(x, np.float32).view(np.uint32)
    u = (u + 0x7FFF + ((u >> 16) & 1)) & 0xFFFF0000
    return u.view(np.float32).astype(np.float64)


def make_records(scenarios: int, per: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    recs = []
    for _ in range(scenarios):
        tp = rng.random(per) < 0.45
        sc = bf16(np.clip(np.where(tp, rng.beta(5, 2, per), rng.beta(2, 5, per)), 0.01, 1.0))
        recs.append((sc, tp, int(tp.sum() + rng.integers(20, 80))))
    return recs


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenarios", type=int, default=24)
    ap.add_argument("--detections", type=int, default=600, help="per scenario")
    ap.add_argument("--draws", type=int, default=500)
    ap.add_argument("--json", default=None)
    a = ap.parse_args()
    from world4v2x.eval.ap import ap_from_matches
    from world4v2x.eval.bootstrap import ORDERS, _draws, _MultisetAP

    recs = make_records(a.scenarios, a.detections)
    draws = _draws(a.scenarios, a.draws, 0)
    t0 = time.perf_counter()
    ms = _MultisetAP(recs)
    setup = time.perf_counter() - t0
    t0 = time.perf_counter()
    ours = [ms(idx) for idx in draws]
    t_ours = time.perf_counter() - t0
    t0 = time.perf_counter()
    ref = []
    for idx in draws:
        sc = np.concatenate([recs[i][0] for i in idx])
        tp = np.concatenate([recs[i][1] for i in idx])
        r = ap_from_matches(sc, tp[None], sum(recs[i][2] for i in idx), (0.5,))["0.5"]
        ref.append([r[o] for o in ORDERS])
    t_ref = time.perf_counter() - t0
    same = all([float(v) for v in o] == r for o, r in zip(ours, ref))
    out = {"scenarios": a.scenarios, "detections_per_scenario": a.detections, "draws": a.draws,
           "mixed_ties": len(ms.mixed), "setup_ms": 1000 * setup, "ours_ms_per_draw": 1000 * t_ours / a.draws,
           "concatenate_and_sort_ms_per_draw": 1000 * t_ref / a.draws, "identical_ap": same}
    print(f"{a.scenarios} scenarios x {a.detections} detections, bf16 scores ({len(ms.mixed)} ties mixing TP and FP), "
          f"{a.draws} draws")
    print("| implementation | ms per draw (both orders) |\n|---|---|")
    print(f"| _MultisetAP (sorted once, ties laid out per draw) | {out['ours_ms_per_draw']:.2f} (+ {out['setup_ms']:.0f} ms once) |")
    print(f"| concatenate and sort per draw | {out['concatenate_and_sort_ms_per_draw']:.2f} |")
    print(f"identical AP on every draw: {same}")
    write_json(a.json, out)
    return 0 if same else 1


if __name__ == "__main__":
    sys.exit(main())
