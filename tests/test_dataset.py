import dataclasses
import multiprocessing
import os
import shutil

import numpy as np
import pytest
import torch
import yaml

from world4v2x.config import DataConfig, WildConfig, load_config
from world4v2x.data import (ClipDataset, CoopDataset, DatasetError, StreamDataset, collate, collate_clips, index_split,
                            loader_iter, prepare_cache, voxelize)
from world4v2x.geometry import pose_to_matrix

DATA = DataConfig(eval_range=[-100, -40, -3, 100, 40, 1], use_cache=True)
SYNC = WildConfig()
ASYNC = WildConfig(setting="async", seed=7)


def _ds(root, wild=SYNC, **kw):
    return CoopDataset(dataclasses.replace(DATA, **kw), wild, "test", root=root)


def test_index_and_roles(handmade):
    (scn,) = index_split(handmade, "test")
    assert scn.agents == [-1, 10, 20, 30] and scn.rsus == [-1] and scn.cavs == [10, 20, 30]
    assert scn.stems == [f"{68 + 2 * t:06d}" for t in range(6)]
    ds = _ds(handmade)
    assert ds.test_ego(scn) == 10  # smallest CAV id, never the RSU


def test_sample_members_gt_and_body(handmade):
    ds = _ds(handmade)
    scn = ds.scenarios[0]
    s = ds.sample(scn, 3, 10)
    ids = [a.agent_id for a in s.agents]
    assert ids[0] == 10 and set(ids) == {10, 20, -1}  # CAV 30 is 500 m away: out of range
    assert [a.is_rsu for a in s.agents] == [False, False, True] or s.agents[2].is_rsu or s.agents[1].is_rsu
    # ground truth merged over members, deduplicated, in the ego frame at t
    assert sorted(s.gt_ids.tolist()) == [100, 200]
    g = dict(zip(s.gt_ids.tolist(), s.gt_boxes))
    np.testing.assert_allclose(g[100][:3], [15, 3, 0.75 - 1.9], atol=1e-6)
    np.testing.assert_allclose(g[200][:2], [35, -3], atol=1e-6)
    # own body removed (5 planted body returns), nothing else
    assert all(len(a.points) <= 495 for a in s.agents)
    assert not ((np.abs(s.agents[0].points[:, 0] - 0.5) < 1e-6) & (np.abs(s.agents[0].points[:, 1] - 0.2) < 1e-6)).any()
    # nearest first, capped
    s2 = _ds(handmade, max_agents=2).sample(scn, 3, 10)
    assert [a.agent_id for a in s2.agents] == [10, 20]
    # ego motion: the ego drove 10 m along +x, so the previous frame's origin is at x = -10 now
    np.testing.assert_allclose((s.ego_motion @ [0, 0, 0, 1])[:3], [-10, 0, 0], atol=1e-9)
    assert ds.sample(scn, 0, 10).scenario_start


def test_gt_range_filter(handmade):
    ds = _ds(handmade, eval_range=[-20, -10, -3, 20, 10, 1])
    s = ds.sample(ds.scenarios[0], 3, 10)
    assert s.gt_ids.tolist() == [100]  # vehicle 200 at x = 35 lies outside


def test_async_delay_noise_and_determinism(handmade):
    ds = _ds(handmade, wild=ASYNC)
    scn = ds.scenarios[0]
    s = ds.sample(scn, 4, 10)
    by = {a.agent_id: a for a in s.agents}
    assert by[10].delay == 0 and by[20].delay == 2  # (200 + 10) // 100
    np.testing.assert_allclose(by[20].true_pose[0], 20 + 10 * 2)  # pose from t - 2
    assert by[20].pose[0] != by[20].true_pose[0]  # noisy
    assert abs(by[20].pose[0] - by[20].true_pose[0]) < 1.5 and by[20].pose[2] == by[20].true_pose[2]
    np.testing.assert_array_equal(by[10].pose, by[10].true_pose)  # ego exact
    np.testing.assert_allclose(dict(zip(s.gt_ids.tolist(), s.gt_boxes))[100][:2], [15, 3], atol=1e-6)  # GT at t
    # clamped at the scenario start
    s1 = ds.sample(scn, 1, 10)
    assert {a.agent_id: a.delay for a in s1.agents}[20] == 1
    # reproducible, and no global RNG touched
    np.random.seed(0)
    before = np.random.get_state()[1].copy()
    again = _ds(handmade, wild=ASYNC).sample(scn, 4, 10)
    assert np.array_equal(np.random.get_state()[1], before)
    np.testing.assert_array_equal({a.agent_id: a.pose for a in again.agents}[20], by[20].pose)
    # different agents and frames get different draws (no shared offset, unlike OpenCOOD)
    other = {a.agent_id: a for a in ds.sample(scn, 5, 10).agents}
    assert other[20].pose[0] - other[20].true_pose[0] != by[20].pose[0] - by[20].true_pose[0]
    assert other[-1].pose[1] - other[-1].true_pose[1] != other[20].pose[1] - other[20].true_pose[1]


def test_message_loss(handmade):
    lossy = dataclasses.replace(SYNC, message_loss=0.5, seed=1)
    ds = _ds(handmade, wild=lossy)
    scn = ds.scenarios[0]
    kept = [[a.agent_id for a in ds.sample(scn, t, 10).agents] for t in range(6)]
    assert all(k[0] == 10 for k in kept)  # the ego never drops
    n = sum(len(k) for k in kept)
    assert 6 < n < 18  # some, not all, messages lost
    assert kept == [[a.agent_id for a in _ds(handmade, wild=lossy).sample(scn, t, 10).agents] for t in range(6)]
    assert ds.stats["dropped_messages"] == 18 - n
    everything = _ds(handmade, wild=dataclasses.replace(SYNC, message_loss=1.0))
    assert [a.agent_id for a in everything.sample(scn, 2, 10).agents] == [10]


def test_cache_is_used_and_identical(handmade):
    ds = _ds(handmade)
    a = ds.sample(ds.scenarios[0], 2, 10)
    assert prepare_cache(handmade, progress=False) == 24
    npy = next(handmade.rglob("*.npz"))
    assert npy.with_suffix(".pcd").is_file() and npy.with_suffix(".json").is_file()
    b = _ds(handmade).sample(ds.scenarios[0], 2, 10)
    for x, y in zip(a.agents, b.agents):
        np.testing.assert_array_equal(x.points, y.points)
        np.testing.assert_array_equal(x.pose, y.pose)
    np.testing.assert_allclose(a.gt_boxes, b.gt_boxes)
    # the cache is really read: a cache that claims to match its source but holds a broken
    # array is reported by name
    from world4v2x.data.dataset import source_fingerprint

    fp = source_fingerprint(npy.with_suffix(".pcd"))
    good = npy.read_bytes()
    np.savez(npy, points=np.zeros((3, 3)), source_blake2b=np.array(fp["blake2b"]), source_size=np.array(fp["size"]))
    scn = ds.scenarios[0]
    agent, stem = int(npy.parent.name), npy.stem
    with pytest.raises(DatasetError, match=str(npy.name)):
        _ds(handmade).sample(scn, scn.stems.index(stem), agent if agent > 0 else 10)
    npy.write_bytes(good)


def test_cache_is_trusted_by_content_not_by_modification_time(handmade):
    """A source replaced by other content with its old modification time (cp -p, rsync -t, tar)
    is read from the source, not from the stale cache; prepare then refreshes the cache."""
    from world4v2x.io import write_pcd

    prepare_cache(handmade, progress=False)
    ds = _ds(handmade)
    scn = ds.scenarios[0]
    pcd = scn.frame_path(10, 2, ".pcd")
    yml = scn.frame_path(10, 2, ".yaml")
    before = ds.sample(scn, 2, 10)
    st_p, st_y = pcd.stat(), yml.stat()
    new_pts = np.array([[5.0, 1.0, -1.0, 0.5], [6.0, 1.5, -1.2, 0.25]], np.float32)
    write_pcd(pcd, new_pts)
    import yaml

    meta = yaml.safe_load(yml.read_text())
    meta["lidar_pose"][0] = 1.5
    yml.write_text(yaml.safe_dump(meta))
    for f, st in ((pcd, st_p), (yml, st_y)):
        os.utime(f, ns=(st.st_atime_ns, st.st_mtime_ns - 10**9))  # older than the cache
    after = _ds(handmade).sample(scn, 2, 10)
    np.testing.assert_allclose(after.agents[0].points[:, :3], new_pts[:, :3], atol=1e-5)
    assert after.agents[0].true_pose[0] == 1.5 != before.agents[0].true_pose[0]
    assert prepare_cache(handmade, progress=False) == 24
    again = _ds(handmade).sample(scn, 2, 10)
    np.testing.assert_array_equal(again.agents[0].points, after.agents[0].points)


def test_one_dataset_rereads_an_edited_frame_yaml(handmade):
    """The dataset keeps the frame yamls it read last (a clip reads each several times), but an
    edited yaml (or a prepared cache written since) is read anew by the same instance."""
    ds = _ds(handmade)
    scn = ds.scenarios[0]
    a = ds.sample(scn, 2, 10)
    assert ds.sample(scn, 2, 10).agents[0].true_pose[0] == a.agents[0].true_pose[0]
    yml = scn.frame_path(10, 2, ".yaml")
    meta = yaml.safe_load(yml.read_text())
    meta["lidar_pose"][0] += 2.0
    yml.write_text(yaml.safe_dump(meta))
    b = ds.sample(scn, 2, 10)
    assert b.agents[0].true_pose[0] == pytest.approx(a.agents[0].true_pose[0] + 2.0)
    prepare_cache(handmade, progress=False)  # the cache, written now, holds the edited yaml
    assert ds.sample(scn, 2, 10).agents[0].true_pose[0] == pytest.approx(b.agents[0].true_pose[0])


def test_source_fingerprint_follows_a_rewrite_in_the_same_process(tmp_path):
    """The per-process memo of source hashes is keyed by the file's status: a rewrite with the
    same size and the same modification time (ns) is still hashed anew."""
    from world4v2x.data.dataset import source_fingerprint

    f = tmp_path / "000000.pcd"
    f.write_bytes(b"x" * 100)
    st = f.stat()
    a = source_fingerprint(f)
    assert a == source_fingerprint(f) == source_fingerprint(f, b"x" * 100)  # memo hit: the same value
    f.write_bytes(b"y" * 100)
    os.utime(f, ns=(st.st_atime_ns, st.st_mtime_ns))
    b = source_fingerprint(f)
    assert b["size"] == a["size"] == 100 and b["blake2b"] != a["blake2b"]
    assert b == source_fingerprint(f, b"y" * 100)
    f.unlink()
    with pytest.raises(DatasetError, match="000000.pcd: cannot read"):
        source_fingerprint(f)


def test_broken_layouts_name_the_file(handmade):
    scn = handmade / "test" / "2021_08_22_21_41_24"
    (scn / "10" / "000068.pcd").rename(scn / "10" / "x.bak")
    with pytest.raises(DatasetError, match=r"000068.yaml: frame yaml without its .pcd"):
        index_split(handmade, "test")
    (scn / "10" / "x.bak").rename(scn / "10" / "000068.pcd")
    shutil.copy(scn / "10" / "000068.pcd", scn / "10" / "000099.pcd")
    with pytest.raises(DatasetError, match=r"000099.pcd: point cloud without its .yaml"):
        index_split(handmade, "test")
    shutil.copy(scn / "10" / "000068.yaml", scn / "10" / "000099.yaml")
    with pytest.raises(DatasetError, match="different frame lists"):
        index_split(handmade, "test")
    for f in (scn / "10").glob("000099.*"):
        f.unlink()
    meta = yaml.safe_load((scn / "20" / "000070.yaml").read_text())
    del meta["lidar_pose"]
    (scn / "20" / "000070.yaml").write_text(yaml.safe_dump(meta))
    ds = _ds(handmade)
    with pytest.raises(DatasetError, match=r"20/000070.yaml: missing key 'lidar_pose'"):
        ds.sample(ds.scenarios[0], 1, 10)
    (scn / "20" / "000070.yaml").write_text("vehicles: {1: {location: [0, 0]}}\nlidar_pose: [0,0,0,0,0,0]\n")
    with pytest.raises(DatasetError, match=r"000070.yaml: vehicle 1 'location' must be 3 numbers"):
        ds.sample(ds.scenarios[0], 1, 10)
    with pytest.raises(DatasetError, match="no such split"):
        index_split(handmade, "train")


def test_no_neighbour_is_counted(handmade):
    ds = _ds(handmade, comm_range=5.0)
    s = ds.sample(ds.scenarios[0], 0, 10)
    assert len(s.agents) == 1 and ds.stats["no_neighbour"] == 1


def test_voxelize_caps_and_coords():
    pts = np.array([[0.1, 0.1, 0, 1], [0.2, 0.3, 0, 1], [1.1, 0.1, 0, 1], [99, 0, 0, 1]] + [[0.3, 0.3, 0, 0.5]] * 40, np.float32)
    f, c, n = voxelize(pts, [0, 0, -3, 4, 2, 1], [0.4, 0.4, 4], max_points=32, max_pillars=10)
    assert f.shape == (2, 32, 4) and c.tolist() == [[0, 0], [0, 2]]  # (iy, ix); x = 99 cropped
    assert n.tolist() == [32, 1]  # 42 points in the first pillar, capped at 32
    f2, c2, n2 = voxelize(pts, [0, 0, -3, 4, 2, 1], [0.4, 0.4, 4], max_points=32, max_pillars=1)
    assert c2.tolist() == [[0, 0]]  # the densest pillar kept
    assert voxelize(np.zeros((0, 4), np.float32), [0, 0, -3, 4, 2, 1], [0.4, 0.4, 4], 32, 10)[0].shape == (0, 32, 4)


def test_voxelize_cell_sort_is_numpys_stable_sort():
    from world4v2x.data.voxelize import _stable_argsort_cells

    rng = np.random.default_rng(0)
    for cells, n in ((1, 5), (8192, 3000), (1 << 16, 3000), ((1 << 16) + 1, 3000), (704 * 200, 20000), (1 << 40, 500)):
        lin = rng.integers(0, cells, n)
        np.testing.assert_array_equal(_stable_argsort_cells(lin, cells), np.argsort(lin, kind="stable"))


def test_collate_contract(handmade):
    cfg = load_config("tiny", [f"data.root={handmade}", "data.eval_range=[-100, -40, -3, 100, 40, 1]"])
    base = CoopDataset(cfg.data, ASYNC, "test")
    stream = StreamDataset(base, cfg)
    assert [(i[0].name, i[1]) for i in stream.items][:3] == [(base.scenarios[0].name, t) for t in range(3)]
    frames = [stream[3], stream[4]]
    b = collate(frames)
    assert b.record_len.tolist() == [3, 3] and b.pairwise_t.shape == (2, 3, 3, 4, 4)
    assert b.pillar_coords[:, 0].max() == 5 and b.pillars.shape[1:] == (cfg.data.max_points_per_pillar, 4)
    assert b.gt_boxes.shape[0] == 2 and b.gt_mask.sum(1).tolist() == [2, 2]
    assert b.delay[0].tolist() == [0, 2, 2] and b.is_rsu[0].tolist().count(True) == 1
    # pairwise from the transmitted (noisy) poses: T[i, j] = inv(W_j) W_i
    p = frames[0].poses
    np.testing.assert_allclose(b.pairwise_t[0, 1, 0].numpy(), np.linalg.inv(pose_to_matrix(p[0])) @ pose_to_matrix(p[1]), atol=1e-4)
    assert not b.scenario_start.any() and collate([stream[0]]).scenario_start.all()
    clips = ClipDataset(base, cfg)
    steps = collate_clips([clips[0], clips[1]])
    assert len(steps) == cfg.data.clip_length and steps[0].scenario_start.all() and not steps[1].scenario_start.any()
    assert steps[0].ego_id == steps[1].ego_id


def test_primed_source_hashes_reach_a_forked_loader_worker(tiny_data, monkeypatch):
    """``prime_for_workers`` hashes the split's sources in the parent; a forked worker inherits
    them and hashes nothing (here a worker that would hash fails), so each evaluation stream's
    or training epoch's new worker no longer re-hashes every file it reads."""
    import multiprocessing

    import torch

    import world4v2x.data.dataset as D

    if (multiprocessing.get_start_method(allow_none=True) or multiprocessing.get_all_start_methods()[0]) != "fork":
        pytest.skip("loader workers are not forked on this platform: nothing is inherited, priming is a no-op")
    cfg = load_config("tiny", [f"data.root={tiny_data}"])

    def forbid_hashing(_):
        def fail(data):
            raise RuntimeError("the worker hashed a source file")
        D._fingerprint = fail

    def stream_in_a_worker():
        base = CoopDataset(cfg.data, cfg.wild, "test")
        primed = base.prime_for_workers(1)
        loader = torch.utils.data.DataLoader(StreamDataset(base, cfg, cfg.wild, max_frames=3), batch_size=None,
                                             num_workers=1, collate_fn=lambda x: x, worker_init_fn=forbid_hashing)
        with loader_iter(loader) as it:  # the worker stops as the block ends, also when it raises
            return primed, [f.frame for f in it]

    monkeypatch.setattr(D, "_FINGERPRINTS", {})
    primed, frames = stream_in_a_worker()
    n_files = sum(2 * len(s.agents) * len(s) for s in CoopDataset(cfg.data, cfg.wild, "test").scenarios)
    assert primed == n_files and frames == [0, 1, 2]
    assert CoopDataset(cfg.data, cfg.wild, "test").prime_for_workers(0) == 0  # no workers: nothing to do
    monkeypatch.setattr(D, "_FINGERPRINTS", {})
    monkeypatch.setattr(CoopDataset, "prime_for_workers", lambda self, n: 0)  # as before: the worker must hash
    with pytest.raises(RuntimeError, match="hashed a source file"):
        stream_in_a_worker()


class _FailsAtOne(torch.utils.data.Dataset):
    def __len__(self):
        return 6

    def __getitem__(self, i):
        if i == 1:
            raise DatasetError("frame 1: bad")
        return i


def test_loader_iter_stops_the_workers_when_a_worker_error_ends_the_loop():
    """A worker's error ends the loop with that error, and the worker is gone as the block ends
    (a plain loop leaves it to the garbage collector, which then waits 5 s to kill it)."""
    loader = torch.utils.data.DataLoader(_FailsAtOne(), batch_size=None, num_workers=1)
    seen = []
    with pytest.raises(DatasetError, match="frame 1: bad"):
        with loader_iter(loader) as it:
            for x in it:
                seen.append(int(x))
    assert seen == [0]
    assert not multiprocessing.active_children()
    # a loop ended by the caller stops them too, and a loop that runs out leaves none
    with loader_iter(torch.utils.data.DataLoader(list(range(6)), batch_size=None, num_workers=1)) as it:
        assert int(next(it)) == 0
    assert not multiprocessing.active_children()
    with loader_iter(torch.utils.data.DataLoader(list(range(3)), batch_size=None)) as it:
        assert [int(x) for x in it] == [0, 1, 2]
