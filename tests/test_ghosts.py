"""The ghost rate: detections on empty ground (at least 2 m from every vehicle of the world state)
and how many frames each persists, tracked in the world frame while the ego moves."""

from __future__ import annotations

import numpy as np
import pytest

from world4v2x.eval.bootstrap import ghost_bootstrap
from world4v2x.eval.ghosts import frame_ghosts, ghost_rate
from world4v2x.geometry import footprint_distance


def box(x, y, yaw=0.0, length=4.0, width=2.0):
    return [x, y, 0.8, length, width, 1.5, yaw]


def pose(tx, ty=0.0, yaw=0.0):
    m = np.eye(4)
    m[:2, :2] = [[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]]
    m[:2, 3] = tx, ty
    return m


def test_footprint_distance_of_a_rotated_box():
    b = np.array([box(10.0, 0.0, yaw=np.pi / 2)])  # 4 m long along y, 2 m wide along x
    d = footprint_distance(np.array([[10.0, 1.9], [10.0, 5.0], [14.0, 0.0], [13.0, 6.0]]), b)[:, 0]
    # inside; 3 m past the far end; 3 m beside; diagonal from the corner (11, 2): hypot(2, 4)
    np.testing.assert_allclose(d, [0.0, 3.0, 3.0, np.hypot(2.0, 4.0)], atol=1e-12)


def test_a_ghost_is_far_from_every_vehicle_and_above_the_score_threshold():
    world = np.array([box(10.0, 0.0), box(-20.0, 5.0)])
    pred = np.array([box(10.5, 0.3), box(12.5, 0.0), box(14.1, 0.0), box(30.0, 30.0), box(40.0, 0.0)])
    scores = np.array([0.9, 0.9, 0.9, 0.9, 0.1])
    # on the car; 0.5 m past its end (a bad box, not a ghost); 2.1 m past it; open ground; below threshold
    assert frame_ghosts(pred, scores, world, 0.2).tolist() == [False, False, True, True, False]
    assert frame_ghosts(pred, scores, np.zeros((0, 7)), 0.2).tolist() == [True, True, True, True, False]


def test_persistence_is_tracked_in_the_world_frame_while_the_ego_drives():
    """One ghost stays at world (50, 10) for 4 frames while the ego drives 3 m per frame (so its
    ego-frame position moves), then a gap frame; a second ghost jumps 5 m every frame (a new track
    each time)."""
    world = np.array([box(0.0, 0.0)])  # the ego itself
    frames = []
    for t in range(6):
        ego = pose(3.0 * t)
        preds = [] if t == 4 else [box(50.0 - 3.0 * t, 10.0)]  # world (50, 10) seen from the ego
        preds.append(box(20.0 + 5.0 * t - 3.0 * t, -15.0))
        frames.append({"scenario": "s", "frame": t, "pred_boxes": np.array(preds), "pred_scores": np.full(len(preds), 0.5),
                       "world_boxes": world, "ego_pose": ego})
    g = ghost_rate(frames, 0.2)
    per = g["per_scenario"]["s"]
    # ghost 1: a 4-frame track, then a 1-frame one after the gap; ghost 2: six 1-frame tracks
    assert per == {"frames": 6, "ghosts": 11, "tracks": 8, "longest": 4}
    assert g["per_frame"] == pytest.approx(11 / 6) and g["mean_frames"] == pytest.approx(11 / 8)
    # by the frame's index in the scenario (bins of 10 frames): frames 0-5 hold 11 ghosts
    assert g["per_frame_by_index"] == {"0-9": pytest.approx(11 / 6)}
    late = [{**f, "frame": f["frame"] + 8} for f in frames]  # frames 8-13: 2 + 2 in 0-9, 2 + 2 + 1 + 2 in 10-19
    assert ghost_rate(late, 0.2)["per_frame_by_index"] == {"0-9": pytest.approx(2.0), "10-19": pytest.approx(7 / 4)}
    # a missing frame of the stream (frame 3 cut out) breaks the track as well
    cut = [f for f in frames if f["frame"] != 3]
    assert ghost_rate(cut, 0.2)["per_scenario"]["s"]["longest"] == 3
    # without the world state there is no ghost rate
    assert ghost_rate([{**frames[0], "world_boxes": None}], 0.2) is None


def test_ghost_bootstrap_is_a_paired_difference_per_frame():
    def res(ghosts):
        per = {f"s{i}": {"frames": 10, "ghosts": g, "tracks": max(g, 1), "longest": 1} for i, g in enumerate(ghosts)}
        return {"per_scenario": {n: {"num_gt": 5} for n in per}, "ghosts": {"per_scenario": per}}

    a, b = res([30, 40, 50, 60]), res([10, 10, 20, 20])
    out = ghost_bootstrap([(a, b)], n_boot=200)
    assert out["a"] == pytest.approx(4.5) and out["b"] == pytest.approx(1.5) and out["diff"] == pytest.approx(3.0)
    assert 0 < out["low"] <= 3.0 <= out["high"] and out["excludes_zero"]
    assert ghost_bootstrap([(a, {"per_scenario": a["per_scenario"]})]) is None
