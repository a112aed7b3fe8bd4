"""Issue 10, 6.4 step 2 from a finished step-1 NAC checkpoint (``step10_step1.py --checkpoint``): the recipe's own
``transfer_run``, ``real_learning`` (5 reality-gap tests, long runs, altitude 0.8 -> 1.2 -> 0.8 m), ``layouts_test``
and ``altitude_sweep``, with its step-2 figures and report sections, without rerunning step 1's GPOMDP.

    OMP_NUM_THREADS=1 .venv/bin/python experiments/issue10/step10_step2.py \
        --checkpoint results/issue10/step1_nac_library.pt --out results/issue10/step2_library [--set preset=thesis]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import time
from pathlib import Path

import numpy as np
import torch
from step10_step1 import load_recipe, parse_value

from auv_torchrl import io
from auv_torchrl.training.cable import DOFS
from auv_torchrl.training.cli import select_preset


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--checkpoint", required=True, help="a finished step-1 NAC runner checkpoint")
    ap.add_argument("--out", required=True)
    ap.add_argument("--set", action="append", default=[], help="FIELD=VALUE of two_step.Args")
    a = ap.parse_args()
    ts = load_recipe()
    overrides = {k: parse_value(v) for k, v in (kv.split("=", 1) for kv in a.set)}
    preset = overrides.pop("preset", "library")
    state = torch.load(a.checkpoint, weights_only=True)
    cfg = state["config"]
    args = ts.Args(runs=cfg["runs"], episodes=cfg["episodes"], seed=cfg["seed"], preset=preset, out=a.out)
    args = dataclasses.replace(args, **overrides)
    object.__setattr__(args, "_explicit_fields", frozenset(overrides) | {"runs", "episodes", "seed", "out"})
    args = select_preset(args, ts.PRESETS)
    out = Path(a.out)
    curves = {d: state["curves"][i, :, :-1].numpy() for i, d in enumerate(cfg["metrics"])}
    best = ts.transfer_run(curves["sway"], curves["yaw"])
    nac = {d: L["loss"] for d, L in zip(DOFS, state["learners"])} | {"best": best}
    io.save_torch(out / "nac_step1.pt", nac)
    t0 = time.perf_counter()
    real = ts.real_learning(args, torch.load(out / "nac_step1.pt", weights_only=True), out)
    wall_real = time.perf_counter() - t0
    layouts = ts.layouts_test(args, real["actor"])
    t1 = time.perf_counter()
    real["altitude_sweep"] = ts.altitude_sweep(args, torch.load(out / "nac_step1.pt", weights_only=True))
    wall_sweep = time.perf_counter() - t1
    traces = real["traces"]
    figs = [
        *ts.first_run_figures(out, traces, args),
        *ts.learning_run_figures(out, traces, args),
        *ts.real_reward_figures(out, real["total"], args),
        ts.layouts_figure(out, layouts),
        ts.altitude_figure(out, real["altitude_sweep"]),
    ]
    load = os.getloadavg()
    head = (
        f"# Step 2 from {a.checkpoint} (run {best} transferred; preset {args.preset})\n\n"
        f"Step 2 {wall_real:.0f} s wall, altitude sweep {wall_sweep:.0f} s; load average at the end "
        f"{load[0]:.1f} / {load[1]:.1f} / {load[2]:.1f} (2 cores).\n"
    )
    text = head + ts.step2_report(real, layouts, args) + ts.altitude_report(real["altitude_sweep"], args)
    io.write_text(out / "step2_report.md", text)
    io.write_json(
        out / "step2.json",
        {
            "transferred_run": best,
            "preset": args.preset,
            "wall_s": {"step2": wall_real, "altitude_sweep": wall_sweep},
            "reward_per_run": {"total": real["total"].tolist(), **{d: v.tolist() for d, v in real["per_dof"].items()}},
            "final_gains": {d: np.asarray(v).tolist() for d, v in real["gains"].items()},
            "altitude_sweep": {f"{k:g}": v for k, v in real["altitude_sweep"].items()},
            "figures": [str(f) for f in figs],
        },
    )
    print(text)
    print(json.dumps({"out": str(out), "best": best}))


if __name__ == "__main__":
    torch.set_num_threads(1)
    main()
