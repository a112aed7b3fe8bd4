"""Issue 10, 6.4 step 1: the yaw run that never learns. Continuous yaw return (6.4.2) of fixed linear yaw gains
K = (k_Theta, k_dTheta), sway at a learned gain, on the env's start law, deterministic (mean actions): is the
negative-gain corner that NAC's runs 62 and 4 climb into a local optimum of the linear yaw policy?

    OMP_NUM_THREADS=1 .venv/bin/python experiments/issue10/step10_yaw_basin.py
"""

from __future__ import annotations

import json
from pathlib import Path

import torch

from auv_torchrl.envs.cable_tracking.references import mean_returns

SWAY = (6.0, 5.4)  # the median learned sway gain (step10_step1.py, 100 x 2000)
GAINS = [
    (-0.73, -0.69),  # run 62's start
    (-1.46, -6.67),  # run 62 after 200 episodes
    (-3.34, -11.91),  # run 62 at 2000 episodes
    (-3.34, -8.0),
    (-3.34, -16.0),
    (-2.0, -11.91),
    (-5.0, -11.91),
    (0.0, -11.91),
    (0.73, 0.69),  # the same start with the signs of K_ref
    (8.55, 6.4),  # a learned gain (run 12)
    (2.0, 0.3),  # the proportional controller's
    # a straight path from run 62's end to a learned gain: is there a barrier?
    (1.0, -11.91),
    (2.0, -11.91),
    (4.0, -11.91),
    (2.0, -6.0),
    (2.0, -2.0),
    (2.0, 0.0),
    (0.0, 0.0),
    (-1.0, 0.0),
]


def linear(k_yaw):
    def policy(obs):
        theta, dtheta, x_g, dx_g = obs.unbind(-1)
        a = torch.stack([SWAY[0] * x_g + SWAY[1] * dx_g, k_yaw[0] * theta + k_yaw[1] * dtheta], -1)
        return a.clamp(-1, 1)

    return policy


def main():
    torch.set_num_threads(1)
    rows = {str(k): round(mean_returns(linear(k), 500, 0, reward="continuous")["yaw"], 2) for k in GAINS}
    text = json.dumps({"sway_gain": SWAY, "starts": 500, "seed": 0, "yaw_return": rows}, indent=1)
    print(text)
    (Path(__file__).parent / "out" / "step10_yaw_basin.json").write_text(text + "\n")


if __name__ == "__main__":
    main()
