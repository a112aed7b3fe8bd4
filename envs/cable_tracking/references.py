"""Reference levels for the cable-tracking learning curves: a hand-written proportional controller
on (x_g, Theta) and the do-nothing policy, on the env's own start law (6.2.1)."""

from __future__ import annotations

import torch

from .env import CableTrackingEnv

PROPORTIONAL_GAINS = (2.0, 0.5, 2.0, 0.3)
"""(x_g, dx_g/dt, Theta, dTheta/dt) gains: sway towards the cable, yaw along it."""


def proportional_action(obs: torch.Tensor, gains=PROPORTIONAL_GAINS) -> torch.Tensor:
    """(a_sway, a_yaw) = (k1 x_g + k2 dx_g/dt, k3 Theta + k4 dTheta/dt), clipped to [-1, 1] (obs ``[..., 4]``)."""
    theta, dtheta, x_g, dx_g = obs.unbind(-1)
    return torch.stack([gains[0] * x_g + gains[1] * dx_g, gains[2] * theta + gains[3] * dtheta], -1).clamp(-1, 1)


def zero_action(obs: torch.Tensor) -> torch.Tensor:
    """No sway, no yaw: the vehicle only surges while the cable is in the reward-0 zone."""
    return obs.new_zeros(*obs.shape[:-1], 2)


@torch.no_grad()
def episode_returns(policy, starts: int, seed: int = 0, **env_kwargs) -> dict[str, torch.Tensor]:
    """Per-episode results ``[starts]`` of a deterministic ``policy(obs) -> action`` from ``starts`` starts (one
    batch): the returns of ``"reward"`` (the env's reward mode) and of the per-DoF continuous rewards ``"sway"``,
    ``"yaw"`` (6.4.2), and ``"lost_at"``, the step at which the cable was lost (-1: never)."""
    env = CableTrackingEnv(batch_size=(starts,), seed=seed, **env_kwargs)
    td = env.reset()
    total = torch.zeros(starts, 3, dtype=torch.float64)
    alive = torch.ones(starts, dtype=torch.bool)
    lost_at = torch.full((starts,), -1)
    for step in range(env.max_steps):
        td = env.transition(td.set("action", policy(td["observation"])))
        total += torch.cat([td["reward"], td["reward_sway"], td["reward_yaw"]], -1).double() * alive[:, None]
        lost = td["terminated"][:, 0] & alive
        lost_at[lost] = step + 1
        alive &= ~lost
    return dict(zip(("reward", "sway", "yaw"), total.unbind(-1))) | {"lost_at": lost_at}


def mean_returns(policy, starts: int, seed: int = 0, **env_kwargs) -> dict[str, float]:
    """Mean episode returns of ``episode_returns``: ``"reward"``, ``"sway"``, ``"yaw"``."""
    r = episode_returns(policy, starts, seed, **env_kwargs)
    return {k: float(r[k].mean()) for k in ("reward", "sway", "yaw")}
