"""Issue 10, 6.3 goals on a cart-pole recipe run's ``curves.npz`` (``python recipes/cartpole.py --out DIR``).

    .venv/bin/python experiments/issue10/cartpole_goals.py DIR [--best -1.875]

Prints per algorithm: the final level (mean of the last 10% of episodes, mean +- sd over runs), the mean of
every 100-episode block, the first block from which the mean stays within 5% of the best linear policy's
return (``--best``, issue 10's numerical optimum over linear gains under the same start law and noise), NAC's
lead over GPOMDP per block, and the runs whose last 10% ends below their first 50 episodes (the start gain's
level, measured on the same run's returns; also by more than 5%, as returns of a gain at the optimum fluctuate).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("out")
    p.add_argument("--best", type=float, default=-1.875)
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
    if {"nac", "gpomdp"} <= blocks.keys():
        lead = blocks["nac"] - blocks["gpomdp"]
        print(f"NAC - GPOMDP per block: min {lead.min():.3f}; NAC ahead in {(lead > 0).sum()} of {len(lead)} blocks")


if __name__ == "__main__":
    main()
