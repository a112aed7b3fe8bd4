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


