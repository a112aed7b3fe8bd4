"""Atomic result files: nothing half-written survives a crash (write to a temporary file in
the same folder, then ``os.replace``, which is atomic on POSIX). Files get the permissions ``open``
would give them (0666 less the umask: 0644 under the usual 022), not the temporary file's 0600."""

from __future__ import annotations

import io
import json
import os
import tempfile
import zipfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np


def _umask() -> int:
    """The process's umask, read without changing it where Linux shows it (``os.umask`` sets it to
    read it, a race with other threads creating files)."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except OSError:
        pass
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def _atomic_write(path: str | os.PathLike, write: Callable[[io.BufferedWriter], None]) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        os.fchmod(fd, 0o666 & ~_umask())
        with os.fdopen(fd, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return path


def write_bytes(path: str | os.PathLike, data: bytes) -> Path:
    return _atomic_write(path, lambda f: f.write(data))


def write_text(path: str | os.PathLike, text: str) -> Path:
    return write_bytes(path, text.encode("utf-8"))


def write_json(path: str | os.PathLike, obj: Any) -> Path:
    return write_text(path, json.dumps(obj, indent=2, sort_keys=False, allow_nan=False) + "\n")


def write_npz(path: str | os.PathLike, **arrays: np.ndarray) -> Path:
    """The file ``np.savez_compressed`` writes (a zip of ``NAME.npy`` entries, deflated; read by ``np.load``), at
    zlib's fastest level: the long QL curves (10 runs x 1e7 episodes of float64) deflate several times faster than at
    numpy's default level, into a file only slightly larger. Object arrays are refused (``np.load`` would not read
    them back without pickle)."""
    arrays = {name: np.asanyarray(a) for name, a in arrays.items()}
    for name, a in arrays.items():
        if a.dtype.hasobject:
            raise ValueError(f"{name}: an object array ({a.dtype}); results hold numeric arrays only")

    def write(f) -> None:
        with zipfile.ZipFile(f, "w", compression=zipfile.ZIP_DEFLATED, compresslevel=1, allowZip64=True) as z:
            for name, a in arrays.items():
                with z.open(f"{name}.npy", "w", force_zip64=True) as entry:
                    np.lib.format.write_array(entry, a, allow_pickle=False)

    return _atomic_write(path, write)


def save_torch(path: str | os.PathLike, obj: Any) -> Path:
    """``torch.save`` through the same atomic path (checkpoints)."""
    import torch

    return _atomic_write(path, lambda f: torch.save(obj, f))


def save_figure(path: str | os.PathLike, fig, **savefig_kwargs) -> Path:
    """Save a matplotlib figure atomically; the format comes from the file suffix."""
    fmt = Path(path).suffix.lstrip(".") or "png"
    return _atomic_write(path, lambda f: fig.savefig(f, format=fmt, **savefig_kwargs))
