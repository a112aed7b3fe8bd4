"""Issue 10, 6.3: the mean actor step of NAC's critic at a FIXED gain (no learning), on the cart-pole's dynamics
without clipping or failure (the LQR, where the natural gradient is exact from the Lyapunov equations and 0 at K_gamma).

    OMP_NUM_THREADS=1 .venv/bin/python experiments/issue10/cartpole_step_bias.py [--runs 200 --steps 3000]

For each (gain scale c, beta, noise feature): ``--runs`` runs of N(a | c K_gamma x, 0.1) with 200-step episodes
from the env's start law feed ``NACLoss`` (lambda 0.8, gamma 0.995, epsilon 1 deg, the "lu" solve) one transition
at a time; printed: the fraction of transitions the angle test passes and the mean over runs of each run's mean
step w * stepped (after the first 400 transitions), +- its standard error. At c = 1 an unbiased step has mean 0.
"""

from __future__ import annotations

import argparse
import math

import torch
from tensordict import TensorDict

from auv_torchrl.envs import references
from auv_torchrl.envs.cartpole import CartPoleEnv
from auv_torchrl.modules import LinearGaussian, PolicyActor, QuadraticFeatures
from auv_torchrl.objectives import NACLoss


def mean_step(scale, beta, noise, runs, steps, gamma=0.995, sigma2=0.1, seed=0):
    env = CartPoleEnv(action_max=1e30, p_max=1e30, theta_max=1e30, dtype=torch.float64)
    K = torch.as_tensor(references.cartpole_lqr(env, gamma)[0]) * scale
    pol = LinearGaussian(4, 1, sigma2=sigma2, batch_shape=(runs,), dtype=torch.float64)
    with torch.no_grad():
        pol.mean.K.copy_(K.expand(runs, 1, 4))
    loss = NACLoss(PolicyActor(pol), QuadraticFeatures(4), 0.8, gamma, beta, solver="lu", noise_features=noise)
    g = torch.Generator().manual_seed(seed)
    start = lambda: (torch.rand(runs, 4, generator=g, dtype=torch.float64) - 0.5) * 0.1
    x, w_sum, passed = start(), torch.zeros(runs, 4, dtype=torch.float64), 0.0
    for t in range(steps):
        a = pol.mean(x).detach() + math.sqrt(sigma2) * torch.randn(runs, 1, generator=g, dtype=torch.float64)
        nxt, r, _ = env.dynamics(x, a)
        end = torch.full((runs, 1), (t + 1) % 200 == 0)
        td = TensorDict(
            {
                "observation": x,
                "action": a,
                "next": {"observation": nxt, "reward": r, "done": end, "terminated": torch.zeros_like(end)},
            },
            [runs],
        )
        out = loss(td)
        if t >= 400:
            w_sum += out["w"] * out["stepped"].unsqueeze(-1)
            passed += out["stepped"].double().mean().item()
        x = start() if bool(end[0]) else nxt
    per_run = w_sum / (steps - 400)
    return K, passed / (steps - 400), per_run.mean(0), per_run.std(0) / math.sqrt(runs)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--runs", type=int, default=200)
    p.add_argument("--steps", type=int, default=3000)
    a = p.parse_args()
    torch.set_num_threads(1)
    for scale, beta, noise in [
        (1.0, 0.9, False),
        (1.0, 0.9, True),
        (0.8, 0.9, False),
        (0.8, 0.9, True),
        (1.0, 0.99, False),
    ]:
        K, frac, m, se = mean_step(scale, beta, noise, a.runs, a.steps)
        print(
            f"K = {scale} K_0.995, beta {beta}, noise feature {noise}: angle test passed {frac:.0%}; mean step "
            f"{[round(v, 5) for v in m.tolist()]} +- {[round(v, 5) for v in se.tolist()]}",
            flush=True,
        )


if __name__ == "__main__":
    main()
