"""Issue 11 / 10: 6.4 step 2 with the vision system (rendered images -> detector -> Kalman filter, 5.4) beside the
geometric cable sensor (camera model + the reality gap's injected noise), from the same transferred step-1 NAC
learner (a ``BatchedRunner`` checkpoint of ``two_step``'s step 1), the same reality-gap vehicles and seeds.

    OMP_NUM_THREADS=1 .venv/bin/python experiments/issue10/step10_vision.py --checkpoint CK.pt \
        --observation vision --out results/issue10/step2_vision [--set real_runs=100]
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
    ap.add_argument("--checkpoint", required=True, help="a step-1 NAC runner checkpoint")
    ap.add_argument("--observation", choices=("geometric", "vision"), required=True)
    ap.add_argument("--out", required=True)
    ap.add_argument("--set", action="append", default=[], help="FIELD=VALUE of two_step.Args")
    a = ap.parse_args()
    ts = load_recipe()
    overrides = {k: parse_value(v) for k, v in (kv.split("=", 1) for kv in a.set)}
    state = torch.load(a.checkpoint, weights_only=True)
    cfg = state["config"]
    args = ts.Args(runs=cfg["runs"], episodes=cfg["episodes"], seed=cfg["seed"], out=a.out, observation=a.observation)
    args = select_preset(dataclasses.replace(args, **overrides), ts.PRESETS)
    out = Path(a.out)
    done = state["ep_count"].min().item()
    curves = {d: state["curves"][i, :, :done].numpy() for i, d in enumerate(cfg["metrics"])}
    best = ts.transfer_run(curves["sway"], curves["yaw"])
    nac = {d: L["loss"] for d, L in zip(DOFS, state["learners"])} | {"best": best}
    io.save_torch(out / "nac_step1.pt", nac)
    t0 = time.perf_counter()
    real = ts.real_learning(args, torch.load(out / "nac_step1.pt", weights_only=True), out)
    wall = time.perf_counter() - t0
    load = os.getloadavg()
    result = {
        "observation": args.observation,
        "checkpoint": a.checkpoint,
        "step1_steps": state["step_count"],
        "step1_episodes_done": done,
        "transferred_run": best,
        "tests": args.tests,
        "runs": args.real_runs,
        "wall_s": wall,
        "load_at_end": load,
        "reward_per_run": {"total": real["total"].tolist(), **{d: v.tolist() for d, v in real["per_dof"].items()}},
        "true_cost_per_run": {k: v.tolist() for k, v in real["true"].items()},
        "steps_per_run": real["steps"].tolist(),
        "detection_rate_per_run": None if real["detection_rate"] is None else real["detection_rate"].tolist(),
        "final_gains": {d: np.asarray(v).tolist() for d, v in real["gains"].items()},
    }
    io.write_json(out / "step2_ab.json", result)
    print(json.dumps({k: v for k, v in result.items() if not isinstance(v, (dict, list))}))


if __name__ == "__main__":
    torch.set_num_threads(1)
    main()
