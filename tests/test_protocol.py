"""data.protocol=opencood reproduces OpenCOOD's ego and agent-set rule; the default is unchanged."""

import dataclasses
import shutil

import numpy as np
import pytest

from world4v2x.config import load_config
from world4v2x.data import CoopDataset
from world4v2x.data.dataset import DatasetError, index_split


def opencood_rule(folder_names, max_cav):
    """OpenCOOD's indexing, restated: sorted(os.listdir) as strings; if the first is negative it
    goes to the end; the first is the ego; only the first max_cav are kept."""
    cav_list = sorted(folder_names)
    if int(cav_list[0]) < 0:
        cav_list = cav_list[1:] + [cav_list[0]]
    return [int(c) for c in cav_list[:max_cav]]


@pytest.fixture(scope="module")
def renamed(tiny_data, tmp_path_factory):
    """The simulator's tiny test split with its agents renamed to trigger every case: CAV ids of
    different lengths (447 vs 2764), an RSU -1 and, in a second copy, two RSUs (-1 and a copy as -2)."""
    root = tmp_path_factory.mktemp("proto")
    out = {}
    for case, extra_rsu in (("one_rsu", False), ("two_rsus", True)):
        dst = root / case
        shutil.copytree(tiny_data / "test", dst / "test")
        for scn in (dst / "test").iterdir():
            agents = sorted(int(p.name) for p in scn.iterdir() if p.is_dir())
            cavs, rsus = [a for a in agents if a >= 0], [a for a in agents if a < 0]
            assert len(cavs) == 2 and len(rsus) <= 1
            (scn / str(cavs[0])).rename(scn / "tmp_a")
            (scn / str(cavs[1])).rename(scn / "tmp_b")
            if rsus:
                (scn / str(rsus[0])).rename(scn / "tmp_r")
            (scn / "tmp_a").rename(scn / "447")
            (scn / "tmp_b").rename(scn / "2764")
            if rsus:
                (scn / "tmp_r").rename(scn / "-1")
            else:  # this scenario has no RSU: a copy of a CAV's frames stands in as one
                shutil.copytree(scn / "447", scn / "-1")
            if extra_rsu:
                shutil.copytree(scn / "-1", scn / "-2")
        out[case] = dst
    return out


def _cfg(root, *extra):
    return load_config("tiny", [f"data.root={root}", *extra])


@pytest.mark.parametrize("case", ["one_rsu", "two_rsus"])
@pytest.mark.parametrize("setting", ["sync", "async"])
@pytest.mark.parametrize("cap", [2, 5])
def test_opencood_ego_and_agent_set(renamed, case, setting, cap):
    cfg = _cfg(renamed[case], "data.protocol=opencood", f"data.max_agents={cap}", "data.comm_range=1000")
    ds = CoopDataset(cfg.data, dataclasses.replace(cfg.wild, setting=setting), "test")
    for scn in ds.scenarios:
        expect = opencood_rule([p.name for p in scn.path.iterdir() if p.is_dir()], cap)
        ego = ds.test_ego(scn)
        assert ego == expect[0]
        for t in range(len(scn)):
            s = ds.sample(scn, t, ego)
            assert [a.agent_id for a in s.agents] == expect  # every agent in (huge) range: exactly the rule
    if case == "two_rsus":
        assert ds.test_ego(ds.scenarios[0]) == -2  # OpenCOOD's ego is a roadside unit here
    else:
        assert ds.test_ego(ds.scenarios[0]) == 2764  # '2764' < '447' as strings


def test_opencood_range_uses_the_transmitted_pose(renamed):
    """Range check after the cap, on the delayed + noisy pose: an agent is in exactly when that
    pose lies within comm_range of the ego."""
    cfg = _cfg(renamed["one_rsu"], "data.protocol=opencood", "wild.pose_noise_xy=3.0")
    wild = dataclasses.replace(cfg.wild, setting="async")
    ds = CoopDataset(cfg.data, wild, "test")
    scn = ds.scenarios[0]
    ego = ds.test_ego(scn)
    checked = 0
    for t in range(len(scn)):
        metas = {a: ds._meta(scn, a, t) for a in scn.agents}
        ego_xy = np.asarray(metas[ego]["lidar_pose"][:2])
        # put the threshold between the agents' distances so that the rule is really exercised
        d = {a: float(np.hypot(*(ds.transmitted_pose(scn, t, a, wild, metas)[:2] - ego_xy))) for a in scn.agents if a != ego}
        thr = float(np.mean(list(d.values())))
        ds.data = dataclasses.replace(ds.data, comm_range=thr)
        s = ds.sample(scn, t, ego)
        expect = [ego] + [a for a in opencood_rule([str(x) for x in scn.agents], cfg.data.max_agents) if a != ego and d[a] <= thr]
        assert [a.agent_id for a in s.agents] == expect
        checked += len(expect) < len(scn.agents)
    assert checked > 0


def test_default_protocol_is_unchanged(renamed):
    cfg = _cfg(renamed["two_rsus"], "data.max_agents=2", "data.comm_range=1000")
    ds = CoopDataset(cfg.data, cfg.wild, "test")
    scn = ds.scenarios[0]
    assert cfg.data.protocol == "world4v2x" and ds.test_ego(scn) == 447  # the smallest CAV id
    s = ds.sample(scn, 0, 447)
    assert s.agents[0].agent_id == 447 and len(s.agents) == 2  # ego + its nearest


def test_non_canonical_agent_folder_is_reported(renamed, tmp_path):
    root = tmp_path / "bad"
    shutil.copytree(renamed["one_rsu"] / "test", root / "test")
    scn = next((root / "test").iterdir())
    (scn / "447").rename(scn / "0447")
    with pytest.raises(DatasetError, match="0447.*not a canonical CARLA id"):
        index_split(root, "test")
