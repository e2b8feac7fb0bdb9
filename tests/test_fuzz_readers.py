"""Property-based tests of the two readers every frame passes through: the PCD reader and the
frame-yaml reader. Any input, however damaged (truncated, bytes flipped, header lines edited,
values of the wrong type, non-finite numbers), is either read into a valid array / mapping or
refused with the reader's one named error (``PCDError`` / ``DatasetError``) whose message names
the file; never another exception type.

The suite runs ``FUZZ_EXAMPLES`` examples per test (500 by default); a longer run is one setting
away: ``W4V_FUZZ_EXAMPLES=20000 bash scripts/test.sh tests/test_fuzz_readers.py``.
"""

from __future__ import annotations

import math
import os

import numpy as np
import pytest
import yaml

hypothesis = pytest.importorskip("hypothesis")
from hypothesis import HealthCheck, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

from world4v2x.data.dataset import DatasetError, load_meta  # noqa: E402
from world4v2x.io import PCDError, read_pcd, write_pcd  # noqa: E402

FUZZ_EXAMPLES = int(os.environ.get("W4V_FUZZ_EXAMPLES", "500"))
FUZZ = settings(max_examples=FUZZ_EXAMPLES, deadline=None, derandomize=os.environ.get("W4V_FUZZ_RANDOM") is None,
                suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])


def _good_pcd(tmp_path, binary: bool) -> bytes:
    rng = np.random.default_rng(0)
    pts = np.c_[rng.uniform(-20, 20, (6, 3)), rng.uniform(0, 1, 6)].astype(np.float32)
    p = tmp_path / "seed.pcd"
    write_pcd(p, pts, binary=binary)
    return p.read_bytes()


def _edit(raw: bytes, ops) -> bytes:
    """Applies ('cut', i) / ('flip', i, byte) / ('line', k, text) / ('insert', i, bytes) edits."""
    buf = bytearray(raw)
    for op in ops:
        if not buf:
            break
        if op[0] == "cut":
            del buf[op[1] % (len(buf) + 1):]
        elif op[0] == "flip":
            buf[op[1] % len(buf)] = op[2]
        elif op[0] == "insert":
            i = op[1] % (len(buf) + 1)
            buf[i:i] = op[2]
        else:  # replace one header line's value
            lines = bytes(buf).split(b"\n")
            k = op[1] % min(len(lines), 11)
            key = lines[k].split(b" ", 1)[0]
            lines[k] = key + b" " + op[2].encode("ascii", "replace")
            buf = bytearray(b"\n".join(lines))
    return bytes(buf)


_TOKENS = st.sampled_from(["0", "1", "-1", "2", "3", "4", "6", "8", "F", "U", "I", "x", "nan", "inf", "1e30",
                           "99999999999999999999", "ascii", "binary", "binary_compressed", "x y z", "x y z rgb",
                           "x y z intensity", "4 4 4 4", "F F F U", "1 1 1 1", "0 0 0 0", "F F F F", ""])
_OPS = st.lists(st.one_of(
    st.tuples(st.just("cut"), st.integers(0, 10_000)),
    st.tuples(st.just("flip"), st.integers(0, 10_000), st.integers(0, 255)),
    st.tuples(st.just("insert"), st.integers(0, 10_000), st.binary(min_size=1, max_size=8)),
    st.tuples(st.just("line"), st.integers(0, 10), st.lists(_TOKENS, min_size=1, max_size=4).map(" ".join)),
), min_size=1, max_size=4)


def _check_pcd(tmp_path, raw: bytes):
    p = tmp_path / "000068.pcd"
    p.write_bytes(raw)
    try:
        pts = read_pcd(p)
    except PCDError as exc:
        assert "000068.pcd" in str(exc) and "\n" not in str(exc)
        return
    assert pts.dtype == np.float32 and pts.ndim == 2 and pts.shape[1] == 4
    assert np.isfinite(pts[:, :3]).all()


@pytest.mark.parametrize("binary", [False, True], ids=["ascii", "binary"])
def test_pcd_reader_reads_or_refuses_any_damage(tmp_path, binary):
    good = _good_pcd(tmp_path, binary)

    @FUZZ
    @given(ops=_OPS)
    def run(ops):
        _check_pcd(tmp_path, _edit(good, ops))

    run()


def test_pcd_reader_on_arbitrary_bytes(tmp_path):
    @FUZZ
    @given(raw=st.binary(max_size=400) | st.binary(max_size=200).map(lambda b: _good_pcd(tmp_path, False)[:60] + b))
    def run(raw):
        _check_pcd(tmp_path, raw)

    run()


# frame yamls: a valid one, then any key replaced, dropped or retyped
_GOOD_META = {"lidar_pose": [1.0, 2.0, 1.9, 0.0, 10.0, 0.0], "ego_speed": 10.0, "RSU": False,
              "true_ego_pos": [1.0, 2.0, 1.9, 0.0, 10.0, 0.0],
              "vehicles": {5: {"location": [1.0, 2.0, 0.0], "center": [0.0, 0.0, 0.75], "angle": [0.0, 30.0, 0.0],
                               "extent": [2.2, 1.0, 0.75], "speed": 3.0}}}
_VALUES = st.recursive(
    st.none() | st.booleans() | st.integers(-10**20, 10**20) | st.text(max_size=6)
    | st.floats(allow_nan=True, allow_infinity=True),
    lambda inner: st.lists(inner, max_size=7) | st.dictionaries(st.integers(-3, 3) | st.text(max_size=3), inner, max_size=3),
    max_leaves=12)
_PATHS = st.sampled_from([("lidar_pose",), ("ego_speed",), ("vehicles",), ("vehicles", 5),
                          ("vehicles", 5, "location"), ("vehicles", 5, "center"), ("vehicles", 5, "angle"),
                          ("vehicles", 5, "extent"), ("lidar_pose", 2), ("vehicles", 5, "extent", 1),
                          ("vehicles", 5, "angle", 1), ("RSU",)])


def _set(doc, path, value, drop):
    node = doc
    for k in path[:-1]:
        if isinstance(node, dict) and k in node:
            node = node[k]
        elif isinstance(node, list) and isinstance(k, int) and k < len(node):
            node = node[k]
        else:
            return
    last = path[-1]
    if isinstance(node, dict):
        if drop:
            node.pop(last, None)
        else:
            node[last] = value
    elif isinstance(node, list) and isinstance(last, int) and last < len(node):
        node[last] = value


def _copy(d):
    return yaml.safe_load(yaml.safe_dump(d))


def _check_meta(tmp_path, text: str):
    p = tmp_path / "000068.yaml"
    p.write_text(text)
    try:
        meta = load_meta(p, use_cache=False)
    except DatasetError as exc:
        assert "000068.yaml" in str(exc)
        return
    assert isinstance(meta, dict)
    assert len(meta["lidar_pose"]) == 6 and all(math.isfinite(float(v)) for v in meta["lidar_pose"])
    for v in meta["vehicles"].values():
        assert all(float(e) > 0 for e in v["extent"])


def test_frame_yaml_reader_reads_or_refuses_wrong_types_and_values(tmp_path):
    @FUZZ
    @given(edits=st.lists(st.tuples(_PATHS, _VALUES, st.booleans()), min_size=1, max_size=3))
    def run(edits):
        doc = _copy(_GOOD_META)
        for path, value, drop in edits:
            _set(doc, path, value, drop)
        _check_meta(tmp_path, yaml.safe_dump(doc))

    run()


def test_frame_yaml_reader_on_damaged_text(tmp_path):
    good = yaml.safe_dump(_GOOD_META).encode()

    @FUZZ
    @given(ops=st.lists(st.one_of(
        st.tuples(st.just("cut"), st.integers(0, 10_000)),
        st.tuples(st.just("flip"), st.integers(0, 10_000), st.integers(0, 255)),
        st.tuples(st.just("insert"), st.integers(0, 10_000), st.binary(min_size=1, max_size=6)),
    ), min_size=1, max_size=4))
    def run(ops):
        raw = _edit(good, ops)
        p = tmp_path / "000068.yaml"
        p.write_bytes(raw)
        try:
            load_meta(p, use_cache=False)
        except DatasetError as exc:
            assert "000068.yaml" in str(exc)

    run()
