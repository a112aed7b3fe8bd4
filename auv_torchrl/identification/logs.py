"""The CSV log format of an identification trial, and its reader (clear errors on bad logs).

One file per trial. Optional ``# key: value`` header lines (``# name: surge_03``,
``# dof: surge``), then a header row and one row per sample, comma separated:

    time_s                      time stamp [s], strictly increasing (uniform or resampled)
    x_m, y_m, z_m               world position [m] (z down, e.g. depth)
    roll_rad, pitch_rad, yaw_rad  attitude [rad] (z-y-x Euler angles; yaw may wrap)
    tau_x_N, tau_y_N, tau_z_N   body force of the thrusters [N] (from propeller speeds, eq. 4.5)
    tau_k_Nm, tau_m_Nm, tau_n_Nm  body moment [N m]
    setpoint                    (optional) the commanded STEP signal of the excited DoF

Extra columns are ignored, so richer logs (velocities from a DVL, ...) read as they are.
"""

from __future__ import annotations

import csv
import io
import os
from pathlib import Path

import numpy as np

from ..io import write_text
from .trials import Trial

POSE_COLUMNS = ("x_m", "y_m", "z_m", "roll_rad", "pitch_rad", "yaw_rad")
TAU_COLUMNS = ("tau_x_N", "tau_y_N", "tau_z_N", "tau_k_Nm", "tau_m_Nm", "tau_n_Nm")
COLUMNS = ("time_s", *POSE_COLUMNS, *TAU_COLUMNS)


def write_trial_csv(path: str | os.PathLike, trial: Trial) -> Path:
    """Write ``trial`` in the format above (atomically)."""
    buf = io.StringIO()
    buf.write(f"# name: {trial.name}\n# dof: {trial.dof}\n")
    header = list(COLUMNS) + (["setpoint"] if trial.setpoint is not None else [])
    cols = [trial.time_s[:, None], trial.pose, trial.tau]
    if trial.setpoint is not None:
        cols.append(np.asarray(trial.setpoint)[:, None])
    np.savetxt(buf, np.concatenate(cols, 1), delimiter=",", header=",".join(header), comments="", fmt="%.9g")
    return write_text(path, buf.getvalue())


def read_trial_csv(path: str | os.PathLike, dof: str | None = None, name: str | None = None) -> Trial:
    """Read one trial; ``dof``/``name`` override the file's ``# dof:``/``# name:`` lines.

    Raises ValueError naming the trial and the column for a missing column, a non-numeric or
    NaN entry, a trial too short, or time stamps that do not increase.
    """
    path = Path(path)
    meta, lines = {}, []
    with open(path, newline="") as f:
        for line in f:
            if line.startswith("#"):
                key, _, value = line[1:].partition(":")
                meta[key.strip()] = value.strip()
            elif line.strip():
                lines.append(line)
    name = name or meta.get("name") or path.stem
    dof = dof or meta.get("dof")
    if dof is None:
        raise ValueError(f"trial '{name}': no dof given (argument or '# dof:' header line)")
    if not lines:
        raise ValueError(f"trial '{name}': no header row")
    rows = list(csv.reader(lines))
    header = [h.strip() for h in rows[0]]
    for col in COLUMNS:
        if col not in header:
            raise ValueError(f"trial '{name}': column '{col}' missing (expected {', '.join(COLUMNS)})")
    wanted = list(COLUMNS) + (["setpoint"] if "setpoint" in header else [])
    data = np.empty((len(rows) - 1, len(wanted)))
    for j, col in enumerate(wanted):
        idx = header.index(col)
        for i, row in enumerate(rows[1:]):
            try:
                data[i, j] = float(row[idx])
            except (ValueError, IndexError):
                raise ValueError(f"trial '{name}': column '{col}' row {i + 1}: not a number "
                                 f"({row[idx] if idx < len(row) else 'missing'!r})") from None
        if np.isnan(data[:, j]).any():
            raise ValueError(f"trial '{name}': column '{col}' has NaN (first at row "
                             f"{int(np.argwhere(np.isnan(data[:, j]))[0][0]) + 1})")
    return Trial(name, dof, data[:, 0], data[:, 1:7], data[:, 7:13],
                 data[:, 13] if "setpoint" in wanted else None)
