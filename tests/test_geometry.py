import math

import numpy as np
import pytest
import torch
import yaml
from shapely.geometry import Point, Polygon

from world4v2x.geometry import (
    bev_iou, boxes_to_bev_corners, boxes_to_corners, corners_to_boxes, invert_rigid, pairwise_transforms,
    pose_to_matrix, relative_transform, vehicles_to_boxes,
)
from world4v2x.geometry.warp import bev_affine, warp_bev


def carla_matrix(x, y, z, roll, yaw, pitch):
    """CARLA Transform.get_matrix(), written out from its C++ source formula, by hand."""
    cy, sy = math.cos(math.radians(yaw)), math.sin(math.radians(yaw))
    cr, sr = math.cos(math.radians(roll)), math.sin(math.radians(roll))
    cp, sp = math.cos(math.radians(pitch)), math.sin(math.radians(pitch))
    return np.array([
        [cp * cy, cy * sp * sr - sy * cr, -cy * sp * cr - sy * sr, x],
        [sy * cp, sy * sp * sr + cy * cr, -sy * sp * cr + cy * sr, y],
        [sp, -cp * sr, cp * cr, z],
        [0, 0, 0, 1],
    ])


def test_pose_matrix_matches_carla_formula():
    pose = [144.33, -388.94, 1.93, 0.078, 174.18, 0.21]
    m = pose_to_matrix(pose)
    assert m.shape == (4, 4) and m.dtype == np.float64
    np.testing.assert_allclose(m, carla_matrix(*pose), atol=1e-12)
    # yaw 90: local +x maps to world +y (CARLA's yaw sense), exact values
    np.testing.assert_allclose(pose_to_matrix([1, 2, 3, 0, 90, 0])[:3, 0], [0, 1, 0], atol=1e-12)
    batch = pose_to_matrix(np.array([pose, [0, 0, 0, 10, 20, 30]]))
    assert batch.shape == (2, 4, 4)
    np.testing.assert_allclose(batch[1], carla_matrix(0, 0, 0, 10, 20, 30), atol=1e-12)
    # rotation is orthonormal with det +1 (R = Rz(yaw) Ry(-pitch) Rx(-roll))
    r = batch[1, :3, :3]
    np.testing.assert_allclose(r @ r.T, np.eye(3), atol=1e-12)
    assert np.linalg.det(r) == pytest.approx(1.0)


def test_pairwise_and_relative_transforms():
    poses = np.array([[0, 0, 1.9, 0, 0, 0], [10, 5, 1.9, 0, 90, 0], [-3, 2, 4.5, 1, -30, 2]], dtype=float)
    pair = pairwise_transforms(poses)
    for i in range(3):
        for j in range(3):
            np.testing.assert_allclose(pair[i, j], relative_transform(poses[i], poses[j]), atol=1e-9)
    np.testing.assert_allclose(pair[1, 0] @ pair[0, 1], np.eye(4), atol=1e-9)
    np.testing.assert_allclose(invert_rigid(pose_to_matrix(poses[2])), np.linalg.inv(pose_to_matrix(poses[2])), atol=1e-9)
    # a point 1 m ahead of agent 1 (heading +y in the world) is at (10, 6) in the world = (10, 6) in agent 0
    p = pair[1, 0] @ np.array([1, 0, 0, 1.0])
    np.testing.assert_allclose(p[:3], [10, 6, 0], atol=1e-9)


def test_fixture_vehicle_becomes_box(fixtures):
    meta = yaml.safe_load((fixtures / "opv2v_frame_example.yaml").read_text())
    boxes, ids = vehicles_to_boxes(meta["vehicles"], meta["lidar_pose"])
    assert ids.tolist() == [4796]
    b = boxes[0]
    v = meta["vehicles"][4796]
    np.testing.assert_allclose(b[3:6], 2 * np.array(v["extent"]), atol=1e-6)
    # centre: world location + center, seen from the LiDAR
    world_c = np.array(v["location"]) + np.array(v["center"])
    local = np.linalg.inv(pose_to_matrix(meta["lidar_pose"])) @ np.r_[world_c, 1]
    np.testing.assert_allclose(b[:3], local[:3], atol=1e-6)
    # the ego faces world -x (yaw 174 deg) and the car is 14 m further along world +x: behind it,
    # driving the same way (yaw -177.86 - 174.18 deg, wrapped: about +8 deg relative)
    assert -16 < b[0] < -12
    exp = math.radians(-177.86 - 174.18)
    assert math.cos(b[6] - exp) == pytest.approx(1.0, abs=1e-4)


def test_corner_round_trip():
    rng = np.random.default_rng(1)
    b = np.c_[rng.normal(0, 20, (50, 3)), rng.uniform(0.5, 6, (50, 3)), rng.uniform(-np.pi, np.pi, 50)]
    np.testing.assert_allclose(corners_to_boxes(boxes_to_corners(b)), b, atol=1e-9)


def test_bev_iou_agrees_with_shapely():
    rng = np.random.default_rng(0)
    a = np.c_[rng.uniform(-4, 4, (120, 2)), np.zeros(120), rng.uniform(0.5, 5, (120, 3)), rng.uniform(-4, 4, 120)]
    b = np.c_[rng.uniform(-4, 4, (90, 2)), np.zeros(90), rng.uniform(0.5, 5, (90, 3)), rng.uniform(-4, 4, 90)]
    b[:10] = a[:10]  # identical pairs
    b[10:15] = a[10:15] + [0, 0, 0, 0, 0, 0, np.pi / 2]  # rotated by 90 degrees
    got = bev_iou(a, b)
    ca, cb = boxes_to_bev_corners(a), boxes_to_bev_corners(b)
    ref = np.array([[Polygon(p).intersection(Polygon(q)).area / Polygon(p).union(Polygon(q)).area for q in cb] for p in ca])
    np.testing.assert_allclose(got, ref, atol=1e-5)
    assert (got > 0).sum() > 500  # the case is not trivially disjoint
    assert bev_iou(np.zeros((0, 7)), b).shape == (0, 90)
    with pytest.raises(ValueError, match=r"\(N, 7\)"):
        bev_iou(a[:, :5], b)


def test_warp_round_trip_and_shift():
    rng = (-8.0, -4.0, 8.0, 4.0)  # 16 x 8 m, 1 m cells on a 16 x 8 map
    x = torch.zeros(1, 1, 8, 16)
    x[0, 0, 4, 5] = 1.0  # cell centre at (x, y) = (-2.5, 0.5)
    t = torch.eye(4)[None]
    t[0, 0, 3] = 3.0  # src -> dst: +3 m along x
    y = warp_bev(x, t, rng)
    assert y[0, 0, 4, 8] == pytest.approx(1.0, abs=1e-5) and y.sum() == pytest.approx(1.0, abs=1e-5)
    back = warp_bev(y, torch.linalg.inv(t), rng)
    torch.testing.assert_close(back, x, atol=1e-5, rtol=0)
    # 90 degree rotation about the origin maps (x, y) -> (-y, x)
    r = torch.tensor(pose_to_matrix([0, 0, 0, 0, 90, 0]), dtype=torch.float32)[None]
    z = torch.zeros(1, 1, 8, 8)
    z[0, 0, 4, 6] = 1.0  # square 8 x 8 m map, centre (2.5, 0.5)
    out = warp_bev(z, r, (-4, -4, 4, 4))
    assert out[0, 0, 6, 3] == pytest.approx(1.0, abs=1e-5)  # (-0.5, 2.5)
    theta = bev_affine(torch.eye(4)[None], rng)
    torch.testing.assert_close(theta, torch.tensor([[[1.0, 0, 0], [0, 1.0, 0]]]))


def test_warp_of_a_list_of_maps_equals_the_warp_of_their_stack():
    """The list form samples every map on one grid: the same values as warping the channel stack."""
    from world4v2x.geometry.warp import warp_with_validity

    g = torch.Generator().manual_seed(1)
    x, m = torch.rand(3, 5, 8, 16, generator=g), torch.rand(3, 1, 8, 16, generator=g)
    t = torch.eye(4).repeat(3, 1, 1)
    t[:, 0, 3] = torch.tensor([0.0, 2.5, -4.0])
    t[1, :2, :2] = torch.tensor([[0.8, -0.6], [0.6, 0.8]])
    rng = (-8.0, -4.0, 8.0, 4.0)
    stacked, ok = warp_with_validity(torch.cat([x, m], 1), t, rng)
    (wx, wm), ok2 = warp_with_validity([x, m], t, rng)
    assert torch.equal(wx, stacked[:, :5]) and torch.equal(wm, stacked[:, 5:]) and torch.equal(ok, ok2)
    assert not bool(ok[2].all()) and bool(ok[0].all())  # a 4 m shift leaves uncovered cells


def test_points_in_boxes_and_footprint_distance_agree_with_shapely():
    """One rotated-footprint test for every caller: the counts of points_in_boxes and the zero set
    of footprint_distance are shapely's containment of the box's BEV polygon (plus the height)."""
    from world4v2x.geometry import footprint_distance, points_in_boxes

    rng = np.random.default_rng(3)
    boxes = np.array([[5.0, -2.0, 1.0, 4.4, 1.9, 1.6, 0.6], [-8.0, 3.0, 0.8, 12.0, 2.55, 3.2, -1.2]])
    pts = np.column_stack([rng.uniform(-16, 12, 4000), rng.uniform(-10, 10, 4000), rng.uniform(-1, 4, 4000)])
    polys = [Polygon(c) for c in boxes_to_bev_corners(boxes)]
    dist = footprint_distance(pts, boxes)
    counts = points_in_boxes(pts, boxes)
    for j, poly in enumerate(polys):
        inside_xy = np.array([poly.distance(Point(p)) < 1e-9 for p in pts[:, :2]])
        assert np.array_equal(dist[:, j] == 0, inside_xy)
        # outside points: the distance is shapely's distance to the polygon
        out = ~inside_xy
        ref = np.array([poly.distance(Point(p)) for p in pts[out, :2]])
        np.testing.assert_allclose(dist[out, j], ref, atol=1e-9)
        in_h = np.abs(pts[:, 2] - boxes[j, 2]) <= boxes[j, 5] / 2
        assert counts[j] == int((inside_xy & in_h).sum()) > 0
    assert footprint_distance(np.zeros((0, 2)), boxes).shape == (0, 2)
    assert footprint_distance(np.zeros((0, 3)), boxes).shape == (0, 2)
