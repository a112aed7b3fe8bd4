"""Inductor settings shared by the library's compiled paths (``BatchedRunner.run``, ``envs._base.compile_tensor_fn``).

Inductor decides which SIMD ISA its C++ kernels use by probing (``torch._inductor.cpu_vec_isa.valid_vec_isa_list``):
for every ISA the CPU reports it compiles a small file including ATen's vector headers with that ISA's flags and
loads the library in a child process, then compiles the ISA's own checks (AVX-512 BF16, VNNI, AMX). The libraries
are kept in inductor's cache folder, so the builds are paid once per fresh cache folder and the loads once per
process. ``cpp.vec_isa_ok=True`` skips the first kind of probe (the header builds and loads, most of the time) but
would wrongly accept an ISA the compiler cannot build. ``vec_isa_ok`` sets it only where a record says that
inductor's own probes, run earlier on this machine with this compiler and this torch, accepted every ISA the CPU
reports: then ``True`` selects the same ISA with the same flags (the ISA-specific checks still run), and anywhere
else the probes run as before and their outcome is recorded.
"""

from __future__ import annotations

import functools
import json
import os
import platform
import sys
import tempfile
from pathlib import Path

import torch


def vec_isa_record_path() -> Path:
    """Where the probes' outcome is kept: per machine and user, beside inductor's precompiled headers (the
    temporary folder); a fresh ``TMPDIR`` probes again."""
    return Path(tempfile.gettempdir()) / "auv_torchrl" / "vec_isa.json"


def _candidates_and_key():
    """The ISAs inductor would probe on this CPU (``supported_vec_isa_list`` filtered by the CPU's flags, as
    ``valid_vec_isa_list`` does) and the record's key: torch's version and location, the C++ compiler's path and
    version text (inductor's own probe fingerprint), the CPU's ISA flags, the candidates. None where inductor's
    probing is not the x86 Linux one this covers."""
    from torch._inductor import config, cpu_vec_isa
    from torch._inductor.cpp_builder import get_compiler_version_info, get_cpp_compiler

    if sys.platform != "linux" or platform.machine() != "x86_64" or config.is_fbcode():
        return None
    cpu_flags = cpu_vec_isa.x86_isa_checker()
    candidates = [isa for isa in cpu_vec_isa.supported_vec_isa_list if all(f in cpu_flags for f in str(isa).split())]
    if not candidates:
        return None
    compiler = get_cpp_compiler()
    key = json.dumps(
        {
            "torch": torch.__version__,
            "torch_dir": os.path.dirname(torch.__file__),
            "compiler": compiler,
            "compiler_version": get_compiler_version_info(compiler),
            "cpu_flags": sorted(cpu_flags),
            "candidates": [str(isa) for isa in candidates],
        },
        sort_keys=True,
    )
    return candidates, key


def _read_record(path: Path) -> dict:
    try:
        record = json.loads(path.read_text())
    except (OSError, ValueError):
        return {}
    return record if isinstance(record, dict) else {}


@functools.cache
def vec_isa_ok() -> bool | None:
    """``True`` where inductor's probes are known to accept every ISA this CPU reports (with this compiler and
    torch), so that ``cpp.vec_isa_ok=True`` skips their header builds and picks the same ISA; else ``None`` (probe
    as usual). The first call on a machine without a matching record runs inductor's probes (which its first
    kernel would run anyway) and records their outcome; a user's own ``cpp.vec_isa_ok`` is returned unchanged."""
    from torch._inductor import config

    if config.cpp.vec_isa_ok is not None:
        return config.cpp.vec_isa_ok
    try:
        found = _candidates_and_key()
    except Exception:  # pragma: no cover - inductor's private ISA helpers moved (another torch)
        return None
    if found is None:
        return None
    candidates, key = found
    path = vec_isa_record_path()
    record = _read_record(path)
    if key not in record:
        from torch._inductor import cpu_vec_isa

        valid = cpu_vec_isa.valid_vec_isa_list()  # inductor's probes, under vec_isa_ok=None
        record[key] = all(isa in valid for isa in candidates)
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            tmp = path.with_name(f"{path.name}.{os.getpid()}")
            tmp.write_text(json.dumps(record))
            os.replace(tmp, path)
        except OSError:
            pass
    return True if record[key] is True else None


def inductor_options() -> dict:
    """The ``torch._inductor.config.patch`` entries every compiled path of the library uses besides its own."""
    ok = vec_isa_ok()
    return {} if ok is None else {"cpp.vec_isa_ok": ok}
