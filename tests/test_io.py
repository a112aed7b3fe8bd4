import json
import os

import numpy as np
import pytest
import torch

from auv_torchrl import io


def test_atomic_json_roundtrip_and_no_temp_left(tmp_path):
    p = io.write_json(tmp_path / "a" / "summary.json", {"x": [1, 2.5]})
    assert json.loads(p.read_text()) == {"x": [1, 2.5]}
    assert os.listdir(p.parent) == ["summary.json"]


def test_failed_write_keeps_previous_file(tmp_path):
    p = io.write_json(tmp_path / "s.json", {"ok": 1})
    with pytest.raises(ValueError):
        io.write_json(p, {"bad": float("nan")})  # NaN is refused, old file intact
    assert json.loads(p.read_text()) == {"ok": 1}
    assert os.listdir(tmp_path) == ["s.json"]


def test_npz_and_torch(tmp_path):
    io.write_npz(tmp_path / "c.npz", curve=np.arange(3.0))
    assert np.load(tmp_path / "c.npz")["curve"].tolist() == [0.0, 1.0, 2.0]
    io.save_torch(tmp_path / "ck.pt", {"w": torch.ones(2)})
    assert torch.load(tmp_path / "ck.pt")["w"].sum() == 2


def test_npz_holds_what_savez_compressed_holds_deflated(tmp_path):
    """The same entries, dtypes, shapes and bits as numpy's own compressed writer (read back by np.load, NaN and
    -0.0 kept), each entry deflated (a repetitive curve takes far less than its raw bytes)."""
    rng = np.random.default_rng(0)
    arrays = {
        "qlearning": np.where(rng.random((3, 5000)) < 0.1, np.nan, np.rint(rng.normal(100, 20, (3, 5000)))),
        "gpomdp": np.array([[-0.0, 1.5, np.inf]]),
        "counts": np.arange(7, dtype=np.int16).reshape(7, 1),
    }
    ours = io.write_npz(tmp_path / "ours.npz", **arrays)
    np.savez_compressed(tmp_path / "numpy.npz", **arrays)
    with np.load(ours) as a, np.load(tmp_path / "numpy.npz") as b:
        assert sorted(a.files) == sorted(b.files) == sorted(arrays)
        for k in arrays:
            assert a[k].dtype == b[k].dtype and a[k].shape == b[k].shape
            assert a[k].tobytes() == b[k].tobytes() == arrays[k].tobytes()
    import zipfile

    with zipfile.ZipFile(ours) as z:
        info = z.getinfo("qlearning.npy")
        assert {i.compress_type for i in z.infolist()} == {zipfile.ZIP_DEFLATED}
        assert info.compress_size < info.file_size / 4


def test_npz_refuses_object_arrays(tmp_path):
    with pytest.raises(ValueError, match="bad: an object array"):
        io.write_npz(tmp_path / "o.npz", bad=np.array([{"a": 1}], dtype=object))
    assert not (tmp_path / "o.npz").exists()


@pytest.mark.parametrize("umask", [0o022, 0o077, 0o002], ids=["022", "077", "002"])
def test_written_files_get_open_s_permissions_not_the_temp_file_s(tmp_path, umask):
    """Results are readable by others under the usual umask 022 (0644), as open() would make them."""
    old = os.umask(umask)
    try:
        paths = [
            io.write_json(tmp_path / "s.json", {"a": 1}),
            io.write_text(tmp_path / "r.md", "x"),
            io.write_npz(tmp_path / "c.npz", x=np.zeros(2)),
            io.save_torch(tmp_path / "k.pt", {"w": 1}),
        ]
        with open(tmp_path / "plain.txt", "w") as f:  # the independent truth: what open() gives
            f.write("x")
    finally:
        os.umask(old)
    want = os.stat(tmp_path / "plain.txt").st_mode & 0o777
    assert want == 0o666 & ~umask
    assert [os.stat(p).st_mode & 0o777 for p in paths] == [want] * len(paths)
