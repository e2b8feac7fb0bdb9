import numpy as np
import pytest

from world4v2x.io import PCDError, read_pcd, write_pcd


def _expected(fixtures):
    return np.loadtxt(fixtures / "open3d_ascii.expected.csv", delimiter=",", comments="#", dtype=np.float64)


@pytest.mark.parametrize("name", ["open3d_ascii.pcd", "open3d_binary.pcd"])
def test_reads_open3d_fixtures(fixtures, name):
    pts = read_pcd(fixtures / name)
    exp = _expected(fixtures)
    assert pts.dtype == np.float32 and pts.shape == (256, 4)
    np.testing.assert_allclose(pts, exp, atol=1e-6)
    assert len(np.unique(pts[:, 3])) > 10  # intensity really decoded from the red byte


def test_float_declared_rgb_and_plain_intensity(tmp_path, fixtures):
    exp = _expected(fixtures).astype(np.float32)
    bits = (np.rint(exp[:, 3] * 255).astype(np.uint32) << 16)
    # older writers: rgb declared F, the same 32 bits stored as a float32 (binary keeps them exact)
    head = ("VERSION 0.7\nFIELDS x y z rgb\nSIZE 4 4 4 4\nTYPE F F F F\nCOUNT 1 1 1 1\nWIDTH 256\nHEIGHT 1\n"
            "VIEWPOINT 0 0 0 1 0 0 0\nPOINTS 256\nDATA binary\n")
    rec = np.empty(256, dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("rgb", "<f4")])
    rec["x"], rec["y"], rec["z"] = exp[:, 0], exp[:, 1], exp[:, 2]
    rec["rgb"] = bits.view(np.float32)
    (tmp_path / "f.pcd").write_bytes(head.encode() + rec.tobytes())
    np.testing.assert_allclose(read_pcd(tmp_path / "f.pcd"), exp, atol=1e-6)
    # plain intensity field, ASCII
    lines = "\n".join(f"{x:.6f} {y:.6f} {z:.6f} {i:.6f}" for x, y, z, i in exp)
    (tmp_path / "i.pcd").write_text("VERSION 0.7\nFIELDS x y z intensity\nSIZE 4 4 4 4\nTYPE F F F F\nCOUNT 1 1 1 1\n"
                                    f"WIDTH 256\nHEIGHT 1\nPOINTS 256\nDATA ascii\n{lines}\n")
    np.testing.assert_allclose(read_pcd(tmp_path / "i.pcd"), exp, atol=1e-5)


@pytest.mark.parametrize("binary", [False, True])
def test_writer_round_trip_and_open3d_layout(tmp_path, fixtures, binary):
    exp = _expected(fixtures).astype(np.float32)
    write_pcd(tmp_path / "w.pcd", exp, binary=binary)
    np.testing.assert_allclose(read_pcd(tmp_path / "w.pcd"), exp, atol=1e-6)
    ours = (tmp_path / "w.pcd").read_bytes()
    ref = (fixtures / ("open3d_binary.pcd" if binary else "open3d_ascii.pcd")).read_bytes()
    cut = ours.index(b"DATA") + 12
    assert ours[:cut] == ref[:cut]  # identical header
    if not binary:
        # the same text Open3D writes for every point (10 significant digits, integer colour)
        assert ours.splitlines()[11:20] == ref.splitlines()[11:20]
    else:
        assert ours == ref


def test_bad_files_name_the_file(tmp_path, fixtures):
    text = (fixtures / "open3d_ascii.pcd").read_text().splitlines()
    (tmp_path / "trunc.pcd").write_text("\n".join(text[:-10]) + "\n")
    with pytest.raises(PCDError, match=r"trunc.pcd.*truncated"):
        read_pcd(tmp_path / "trunc.pcd")
    raw = (fixtures / "open3d_binary.pcd").read_bytes()
    (tmp_path / "tb.pcd").write_bytes(raw[:-100])
    with pytest.raises(PCDError, match=r"tb.pcd.*truncated"):
        read_pcd(tmp_path / "tb.pcd")
    bad = text[:11] + ["nan 1 2 0"] + text[12:]
    (tmp_path / "nan.pcd").write_text("\n".join(bad) + "\n")
    with pytest.raises(PCDError, match=r"nan.pcd.*NaN"):
        read_pcd(tmp_path / "nan.pcd")
    (tmp_path / "noheader.pcd").write_text("hello\n")
    with pytest.raises(PCDError, match="noheader.pcd"):
        read_pcd(tmp_path / "noheader.pcd")
    with pytest.raises(PCDError, match="missing.pcd"):
        read_pcd(tmp_path / "missing.pcd")
    words = text[:11] + ["1 2 3 abc"] + text[12:]
    (tmp_path / "word.pcd").write_text("\n".join(words) + "\n")
    with pytest.raises(PCDError, match="word.pcd"):
        read_pcd(tmp_path / "word.pcd")


def test_empty_cloud(tmp_path):
    write_pcd(tmp_path / "e.pcd", np.zeros((0, 4), np.float32))
    assert read_pcd(tmp_path / "e.pcd").shape == (0, 4)
