"""The vec-ISA record (auv_torchrl/_inductor.py): ``cpp.vec_isa_ok=True`` only where inductor's own probes accepted
every ISA the CPU reports, and then the same ISA and flags as probing."""

import json
import subprocess
import sys

import pytest

from auv_torchrl import _inductor

pytestmark = pytest.mark.skipif(_inductor._candidates_and_key() is None, reason="inductor probes no x86 ISA here")


@pytest.fixture()
def record_dir(tmp_path, monkeypatch):
    """A fresh temporary folder, so the record starts absent."""
    monkeypatch.setattr(_inductor.tempfile, "tempdir", str(tmp_path))
    return tmp_path


def test_first_call_records_inductors_own_probes(record_dir):
    from torch._inductor import cpu_vec_isa

    candidates, key = _inductor._candidates_and_key()
    truth = all(isa in cpu_vec_isa.valid_vec_isa_list() for isa in candidates)  # inductor's probes
    assert _inductor.vec_isa_ok.__wrapped__() == (True if truth else None)
    assert json.loads(_inductor.vec_isa_record_path().read_text()) == {key: truth}
    assert _inductor.inductor_options() in ({}, {"cpp.vec_isa_ok": True})


def test_a_failed_or_foreign_record(record_dir):
    _, key = _inductor._candidates_and_key()
    path = _inductor.vec_isa_record_path()
    path.parent.mkdir(parents=True)
    path.write_text(json.dumps({key: False}))  # this machine's probes rejected an ISA: probe as usual
    assert _inductor.vec_isa_ok.__wrapped__() is None
    other = json.loads(key) | {"compiler_version": "another compiler"}
    path.write_text(json.dumps({json.dumps(other, sort_keys=True): True}))  # another compiler's record: not ours
    found = _inductor.vec_isa_ok.__wrapped__()
    record = json.loads(path.read_text())
    assert set(record) == {json.dumps(other, sort_keys=True), key} and found == (True if record[key] else None)
    path.write_text("{not json")  # unreadable: probe again and rewrite
    assert _inductor.vec_isa_ok.__wrapped__() == found and key in json.loads(path.read_text())


def test_the_users_own_setting_wins(record_dir):
    import torch._inductor.config as inductor_config

    for value in (False, True):
        with inductor_config.patch(**{"cpp.vec_isa_ok": value}):
            assert _inductor.vec_isa_ok.__wrapped__() is value
    assert not _inductor.vec_isa_record_path().exists()


_PICK = """
import json, sys
import torch._inductor.config as c
from torch._inductor import cpu_vec_isa
c.cpp.vec_isa_ok = json.loads(sys.argv[1])
isa = cpu_vec_isa.pick_vec_isa()
print(json.dumps([str(isa), isa.build_arch_flags(), [str(i) for i in cpu_vec_isa.valid_vec_isa_list()]]))
"""


def test_a_recorded_pass_picks_what_probing_picks(record_dir):
    if _inductor.vec_isa_ok.__wrapped__() is not True:  # this machine's probes rejected an ISA: nothing skipped
        assert _inductor.inductor_options() == {} or _inductor.vec_isa_ok() is True
        return
    picked = [
        json.loads(subprocess.run([sys.executable, "-c", _PICK, v], capture_output=True, text=True, check=True).stdout)
        for v in ("null", "true")
    ]
    assert picked[0] == picked[1]  # the ISA, its compile flags (the ISA-specific checks' outcome) and the list
