"""Vehicle-steps per second of the batched AUV model (closed loop: velocity PIDs -> allocation ->
thrusters -> one RK4 step of eq. 4.1 per 0.1 s control period), float32, no autograd.

For N = 1, 100, 10,000 vehicles: ``AUV.step`` repeated for 100 s of simulated time (1000
periods at 10 Hz), set-points drawn before the timed loop. The goal of issue 4: 10,000 vehicles
for 100 s in a few seconds of wall time. Each measurement is repeated ``--repeats`` times and the
best kept (the machine is shared). glibc returns the step's ~0.5 MB temporaries to the OS after
each op (mmap threshold), so the run is measured twice: with the default allocator, then after
``mallopt`` keeps them on the heap (process-wide; an env may do the same). Prints a table and
writes ``auv_model.json``.

    python benchmarks/auv_model.py --out benchmarks/results
"""

from __future__ import annotations

import argparse
import ctypes
import platform
import time
from pathlib import Path

import torch

from auv_torchrl.auv import AUV
from auv_torchrl.training.io import write_json

DT_S = 0.1
M_TRIM_THRESHOLD, M_MMAP_THRESHOLD = -1, -3


def _wall(auv: AUV, n: int, steps: int, repeats: int) -> float:
    g = torch.Generator().manual_seed(0)
    setpoints = (torch.rand(steps, n, 6, generator=g) - 0.5) * torch.tensor([0.6, 0.4, 0.2, 0, 0, 0.4])
    best = float("inf")
    with torch.no_grad():
        for _ in range(repeats):
            state = auv.initial_state(n)
            state = auv.step(state, setpoints[0], DT_S)          # warm-up
            t0 = time.perf_counter()
            for k in range(steps):
                state = auv.step(state, setpoints[k], DT_S)
            best = min(best, time.perf_counter() - t0)
    return best


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="benchmarks/results")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--sim-s", type=float, default=100.0, help="simulated time per measurement [s]")
    args = parser.parse_args()
    torch.set_num_threads(1)
    steps = int(round(args.sim_s / DT_S))
    auv = AUV()
    rows = []
    for allocator in ("default", "heap (mallopt)"):
        if allocator != "default":
            libc = ctypes.CDLL("libc.so.6")
            libc.mallopt(M_MMAP_THRESHOLD, 1 << 30)
            libc.mallopt(M_TRIM_THRESHOLD, 1 << 30)
        for n in (1, 100, 10_000):
            wall = _wall(auv, n, steps, args.repeats)
            rows.append({"allocator": allocator, "vehicles": n, "periods": steps, "sim_s": args.sim_s,
                         "wall_s": wall, "vehicle_steps_per_s": n * steps / wall})
    print(f"{'allocator':<16}{'N':>8}{'wall [s] for ' + format(args.sim_s, 'g') + ' s sim':>24}{'vehicle-steps/s':>18}")
    for r in rows:
        print(f"{r['allocator']:<16}{r['vehicles']:>8}{r['wall_s']:>24.2f}{r['vehicle_steps_per_s']:>18.3g}")
    write_json(Path(args.out) / "auv_model.json",
               {"benchmark": "auv_model", "dt_s": DT_S, "threads": 1, "torch": torch.__version__,
                "machine": platform.processor() or platform.machine(), "rows": rows})


if __name__ == "__main__":
    main()
