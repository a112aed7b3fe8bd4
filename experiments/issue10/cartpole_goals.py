"""Issue 10, 6.3 goals on a cart-pole recipe run's ``curves.npz`` (``python recipes/cartpole.py --out DIR``).

    .venv/bin/python experiments/issue10/cartpole_goals.py DIR [--best -1.875]

Prints per algorithm: the final level (mean of the last 10% of episodes, mean +- sd over runs), the mean of
every 100-episode block, the first block from which the mean stays within 5% of the best linear policy's
return (``--best``, issue 10's numerical optimum over linear gains under the same start law and noise), NAC's
lead over GPOMDP per block, and the runs whose last 10% ends below their first 50 episodes (the start gain's
level, measured on the same run's returns; also by more than 5%, as returns of a gain at the optimum fluctuate).
With ``--eval-episodes N``: the same count on J(K) instead (``cartpole_drift.score_gains``: N episodes with common
random numbers per gain) of each run's start gain (the recipe's ``initial_gain`` for the run's preset) and its end
gain (``DIR/checkpoints/ALGO.pt``, the last checkpoint).
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import sys
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[2]


def _module(path: Path, name: str):
    spec = importlib.util.spec_from_file_location(name, path)
    mod = importlib.util.module_from_spec(spec)
    sys.modules[name] = mod
    spec.loader.exec_module(mod)
    return mod


def gain_scores(out: Path, names, episodes: int) -> dict:
    """{algo: (J of the start gains [runs], J of the end gains [runs])} of a recipe run in ``out``."""
    from auv_torchrl.envs import references
    from auv_torchrl.envs.cartpole import CartPoleEnv
    from auv_torchrl.training.cli import select_preset

    cp = _module(ROOT / "recipes" / "cartpole.py", "cartpole_recipe")
    drift = _module(Path(__file__).with_name("cartpole_drift.py"), "cartpole_drift")
    summary = json.loads((out / "summary.json").read_text())
    env = CartPoleEnv(max_steps=200)
    args = select_preset(cp.Args(preset=summary["preset"], seed=summary["seed"]), cp.PRESETS)
    args.runs = next(iter(np.load(out / "curves.npz").values())).shape[0]
    k_lqr = torch.as_tensor(references.cartpole_lqr(env)[0], dtype=torch.float32)
    K0 = cp.initial_gain(args, k_lqr)[:, 0]
    res = {}
    for name in names:
        state = torch.load(out / "checkpoints" / f"{name}.pt", weights_only=False)["learners"][0]["loss"]
        K1 = state["actor_network.policy.mean.K"][:, 0]
        J = drift.score_gains(env, torch.cat([K0, K1]), args.sigma2, episodes, args.seed + 1)
        res[name] = (J[: len(K0)], J[len(K0) :])
    return res


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("out")
    p.add_argument("--best", type=float, default=-1.875)
    p.add_argument("--eval-episodes", type=int, default=0, help="also count runs ending below start on J(K)")
    a = p.parse_args()
    curves = dict(np.load(Path(a.out) / "curves.npz"))
    band = a.best * 1.05  # returns are negative: 5% below the best
    blocks = {}
    for name, c in curves.items():
        runs, episodes = c.shape
        tail = c[:, -episodes // 10 :].mean(1)
        blocks[name] = c[:, : episodes // 100 * 100].reshape(runs, -1, 100).mean((0, 2))
        inside = blocks[name] >= band
        first = next((i for i in range(len(inside)) if inside[i:].all()), None)
        start = c[:, :50].mean(1)
        below, below5 = int((tail < start).sum()), int((tail < start * 1.05).sum())
        print(
            f"{name}: final {tail.mean():.3f} +- {tail.std():.3f} (sd over {runs} runs); within 5% of {a.best} "
            f"(>= {band:.3f}) from episode {'never' if first is None else (first + 1) * 100} on; runs ending below "
            f"their first 50 episodes: {below} (by more than 5%: {below5})"
        )
        print("  100-episode means: " + " ".join(f"{v:.3f}" for v in blocks[name]))
    if a.eval_episodes:
        for name, (J0, J1) in gain_scores(Path(a.out), curves, a.eval_episodes).items():
            print(
                f"{name}: J(K) of the start gains {J0.mean():.3f}, of the end gains {J1.mean():.3f} +- {J1.std():.3f}"
                f" (worst {J1.min():.3f}); runs with J_end < J_start: {int((J1 < J0).sum())}, by more than 5%: "
                f"{int((J1 < J0 * 1.05).sum())}"
            )
    if {"nac", "gpomdp"} <= blocks.keys():
        lead = blocks["nac"] - blocks["gpomdp"]
        print(f"NAC - GPOMDP per block: min {lead.min():.3f}; NAC ahead in {(lead > 0).sum()} of {len(lead)} blocks")


if __name__ == "__main__":
    main()
