"""The proportional reference controller's episode returns with the geometric and the vision observation
of ``CableTrackingEnv`` on the same starts (issue 11): mean and 95% CI over the episodes.

    python benchmarks/vision_vs_geometric.py --episodes 50 --layout straight
"""

from __future__ import annotations

import argparse
import json
import math

import torch

from auv_torchrl.envs.cable_tracking.references import episode_returns, proportional_action


def returns(episodes: int, seed: int, **kwargs) -> dict[str, torch.Tensor]:
    """Per-episode discrete and continuous returns and the step at which the cable was lost (-1: never)."""
    d = episode_returns(proportional_action, episodes, seed, reward="discrete", **kwargs)
    return {"discrete": d["reward"], "continuous": d["sway"] + d["yaw"], "lost_at": d["lost_at"]}


def ci95(x: torch.Tensor) -> list[float]:
    m, h = x.mean().item(), 1.96 * x.std().item() / math.sqrt(x.numel())
    return [m, m - h, m + h]


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--episodes", type=int, default=50)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--layout", default="straight")
    a = p.parse_args()
    res = {}
    for mode in ("geometric", "vision"):
        r = returns(a.episodes, a.seed, layout=a.layout, observation=mode)
        res[mode] = {
            "discrete_mean_ci95": ci95(r["discrete"]),
            "continuous_mean_ci95": ci95(r["continuous"]),
            "lost": int((r["lost_at"] > 0).sum()),
            "lost_at_steps": r["lost_at"][r["lost_at"] > 0].tolist(),
        }
        res[mode]["_returns"] = r
    diff = {k: ci95(res["vision"]["_returns"][k] - res["geometric"]["_returns"][k]) for k in ("discrete", "continuous")}
    for mode in res:
        del res[mode]["_returns"]
    print(
        json.dumps(
            {
                "layout": a.layout,
                "episodes": a.episodes,
                "seed": a.seed,
                **res,
                "paired_difference_vision_minus_geometric_ci95": diff,
            },
            indent=1,
        )
    )


if __name__ == "__main__":
    main()
