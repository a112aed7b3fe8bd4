"""Issue 10, 6.3: the cause of NAC's late drift on the cart-pole (library preset: gamma 0.995, KL cap 1e-5,
K = c K*, c ~ U(0.4, 2)), one factor at a time, each factor a block of ``--runs`` runs x ``--episodes``.

    OMP_NUM_THREADS=1 .venv/bin/python experiments/issue10/cartpole_drift.py --out /tmp/drift \
        --configs base alpha_half alpha_decay beta_0.99 lmbda_0.95 gamma_0.99 eps_0.25deg

All configurations run in ONE batch (``len(configs) * runs`` independent runs; block j holds config j's
runs, with the same initial gains in every block), so a factor costs no extra wall time. The factors
that a block changes are per-run tensors of the public NAC core: ``LSTDQ``'s ``lmbda`` / ``gamma`` (they
multiply ``[runs, D]`` statistics and broadcast per run), ``beta`` and ``epsilon`` (used per run in the
angle gate), and a per-run factor on the actor step (``ScaledNAC`` below: a constant factor, or a
decay alpha / (1 + n / T) in the run's actor steps n). Factors that are not per run (``max_kl``,
``lag``) get their own process (``--max-kl``, ``--lag``).

Process-level factors: the env (``--action-max 1e30`` no clipping, ``--no-terminate`` no failure bounds,
``--max-steps``: the same LQR without clipping / termination, where NAC's fixed point should be K_gamma) and the
critic (``--noise-features``: ``NACLoss(noise_features=True)``).

Measured per block: the mean return of every 100-episode block (mean over runs), the final level (last
10% of episodes), where each run's K ends relative to K_gamma (``references.cartpole_lqr(env, gamma)``)
every 200 episodes, and the score J(K) of each run's start and end gain under the same start law and
exploration noise (Monte Carlo, ``--eval-episodes`` episodes per gain, common random numbers): the
runs that end below their start are counted on J, not on the noisy episode returns.
"""

from __future__ import annotations

import argparse
import json
import math
import time
from pathlib import Path

import numpy as np
import torch

from auv_torchrl.envs import references
from auv_torchrl.envs.cartpole import CartPoleEnv
from auv_torchrl.modules import LinearGaussian, PolicyActor, QuadraticFeatures
from auv_torchrl.objectives import NACLoss
from auv_torchrl.training.runner import BatchedRunner, Learner, init_streams

BEST_LINEAR = -1.875  # issue 10's numerical optimum over linear gains, same start law and noise (previous note)
BASE = dict(alpha=1.0, decay=math.inf, beta=0.9, lmbda=0.8, gamma=0.995, epsilon=math.pi / 180)
CONFIGS = {
    "base": {},
    "alpha_half": dict(alpha=0.5),
    "alpha_quarter": dict(alpha=0.25),
    "alpha_x2": dict(alpha=2.0),
    "alpha_x4": dict(alpha=4.0),
    "alpha_decay": dict(decay=1e5),  # alpha / (1 + n / 1e5), n the run's actor steps (~1 per transition)
    "beta_0.99": dict(beta=0.99),
    "beta_0.999": dict(beta=0.999),
    "beta_1": dict(beta=1.0),
    "lmbda_0.95": dict(lmbda=0.95),
    "lmbda_0.5": dict(lmbda=0.5),
    "lmbda_1": dict(lmbda=1.0),  # the Monte-Carlo critic: no TD bias from V features that miss the true V
    "gamma_0.99": dict(gamma=0.99),
    "eps_0.25deg": dict(epsilon=math.pi / 720),
    # at alpha x4 the learner reaches its own fixed point within ~400 episodes: what moves that point
    "x4_lmbda_0.95": dict(alpha=4.0, lmbda=0.95),
    "x4_lmbda_1": dict(alpha=4.0, lmbda=1.0),
    "x4_eps_10deg": dict(alpha=4.0, epsilon=math.pi / 18),
    "x4_beta_0.99": dict(alpha=4.0, beta=0.99),
    "x4_beta_0.999": dict(alpha=4.0, beta=0.999),
    "x4_beta_1": dict(alpha=4.0, beta=1.0),
    "x4_eps_5deg": dict(alpha=4.0, epsilon=math.pi / 36),
    "x4_gamma_0.999": dict(alpha=4.0, gamma=0.999),
    "x4_lmbda_0.95_beta_0.99": dict(alpha=4.0, lmbda=0.95, beta=0.99),
}


class ScaledNAC(NACLoss):
    """``NACLoss`` whose actor step is multiplied per run by ``factor / (1 + actor_steps / decay)``; the KL cap's
    alpha (``step_size``) is the run's factor * alpha."""

    def __init__(self, *args, factor: torch.Tensor, decay: torch.Tensor, **kwargs):
        super().__init__(*args, **kwargs)
        self.register_buffer("factor", factor.double())
        self.register_buffer("decay", decay.double())
        if self.max_kl is not None:  # the KL cap on each run's actual step factor * alpha * w (exact without decay)
            self.step_size = self.step_size * self.factor

    def online_gradient(self, tensordict):
        grads = super().online_gradient(tensordict)
        f = self.factor / (1 + self.actor_steps.double() / self.decay)
        return [g * f.reshape(-1, *([1] * (g.dim() - 1))).to(g) for g in grads]


def score_gains(env: CartPoleEnv, K: torch.Tensor, sigma2: float, episodes: int, seed: int) -> torch.Tensor:
    """J(K) per gain ``K [n, 4]``: mean undiscounted return of a = clip(K x + N(0, sigma2)) over ``episodes``
    episodes of the env's start law and 200-step cap; the same starts and noise for every gain."""
    g = torch.Generator().manual_seed(seed)
    n, h = K.shape[0], env.start_high.double()
    x0 = (2 * torch.rand(episodes, 4, generator=g, dtype=torch.float64) - 1) * h
    noise = torch.randn(env.max_steps, episodes, generator=g, dtype=torch.float64) * math.sqrt(sigma2)
    x = x0.expand(n, episodes, 4).clone()
    alive = torch.ones(n, episodes, dtype=torch.bool)
    total = torch.zeros(n, episodes, dtype=torch.float64)
    Kd = K.double()
    for t in range(env.max_steps):
        a = (x * Kd[:, None, :]).sum(-1, keepdim=True) + noise[t][None, :, None]
        x, r, term = env.dynamics(x, a)
        total += r[..., 0] * alive
        alive &= ~term[..., 0]
    return total.mean(-1)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--configs", nargs="+", default=["base"], choices=list(CONFIGS))
    p.add_argument("--runs", type=int, default=20)
    p.add_argument("--episodes", type=int, default=2000)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--max-kl", type=float, default=1e-5)
    p.add_argument("--lag", type=int, default=1)
    p.add_argument("--alpha", type=float, default=0.01)
    p.add_argument("--sigma2", type=float, default=0.1)
    p.add_argument("--snapshot", type=int, default=200, help="episodes between K snapshots")
    p.add_argument("--eval-episodes", type=int, default=2000)
    p.add_argument("--action-max", type=float, default=1.0, help="the env's action clip (1e30: no clipping)")
    p.add_argument("--terminate", action=argparse.BooleanOptionalAction, default=True, help="env's failure bounds")
    p.add_argument("--max-steps", type=int, default=200, help="episode length (truncation, bootstrapped)")
    p.add_argument("--noise-features", action="store_true", help="NACLoss(noise_features=True): e^2/sigma^2 - 1")
    p.add_argument("--compile", action=argparse.BooleanOptionalAction, default=True)
    p.add_argument("--out", required=True)
    a = p.parse_args()
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    cfgs = [{**BASE, **CONFIGS[c]} for c in a.configs]
    R, n_cfg = a.runs, len(cfgs)
    N = R * n_cfg

    def per_run(key):  # [N] float64: config j's value on block j
        return torch.tensor([c[key] for c in cfgs], dtype=torch.float64).repeat_interleave(R)

    bounds = {} if a.terminate else dict(p_max=1e30, theta_max=1e30)
    env = CartPoleEnv(max_steps=a.max_steps, action_max=a.action_max, **bounds)
    k_star = torch.as_tensor(references.cartpole_lqr(env)[0], dtype=torch.float32)
    c = 0.4 + 1.6 * init_streams(R, a.seed).uniform(1, 1)  # the recipe's "scaled" law, [R, 1, 1]
    K0 = (k_star * c).repeat(n_cfg, 1, 1)  # [N, 1, 4], the same starts in every block
    policy = LinearGaussian(4, 1, sigma2=a.sigma2, batch_shape=(N,))
    with torch.no_grad():
        policy.mean.K.copy_(K0)
    actor = PolicyActor(policy)
    kl = dict(max_kl=a.max_kl, fisher_rate=1e-3, step_size=a.alpha) if a.max_kl > 0 else {}
    loss = ScaledNAC(
        actor,
        QuadraticFeatures(4),
        lag=a.lag,
        factor=per_run("alpha"),
        decay=per_run("decay"),
        noise_features=a.noise_features,
        **BASE_SCALARS,
        **kl,
    )
    lq = loss.lstdq  # the per-run factors of the critic and the angle gate
    lq.lmbda, lq.gamma = per_run("lmbda")[:, None], per_run("gamma")[:, None]
    lq.beta, lq.epsilon = per_run("beta"), per_run("epsilon")
    learner = Learner(actor, loss, torch.optim.SGD(actor.parameters(), lr=a.alpha))
    runner = BatchedRunner(env, learner, runs=N, episodes=a.episodes, seed=a.seed, metrics="return", compile=a.compile)
    snaps, t0 = {0: K0[:, 0].clone()}, time.perf_counter()
    for e in range(a.snapshot, a.episodes + 1, a.snapshot):
        # stabilising gains never terminate: episode e ends at batched step max_steps e (a falling run ends sooner)
        res = runner.run(until_step=a.max_steps * e)
        snaps[e] = policy.K.detach()[:, 0].clone()
        J = score_gains(env, snaps[e], a.sigma2, a.eval_episodes, a.seed + 1).reshape(n_cfg, R)
        ret = res.curves.numpy()[:, e - a.snapshot : e].reshape(n_cfg, R, -1).mean((1, 2))
        print(
            f"episode {e}: {time.perf_counter() - t0:.0f} s; mean J(K) / mean return of the last {a.snapshot} "
            "episodes: " + ", ".join(f"{c} {j:.3f} / {r:.3f}" for c, j, r in zip(a.configs, J.mean(1), ret)),
            flush=True,
        )
        for j, name in enumerate(a.configs):  # where the gains are relative to the config's K_gamma
            k_g = torch.as_tensor(references.cartpole_lqr(env, cfgs[j]["gamma"])[0])
            rel = (snaps[e][j * R : (j + 1) * R].double() - k_g) / k_g.abs()
            print(f"  {name}: K offset vs K_gamma mean {np.round(rel.mean(0).tolist(), 3).tolist()}", flush=True)
    res = runner.run()
    wall = time.perf_counter() - t0
    curves = res.curves.numpy()  # [N, episodes]
    snaps[a.episodes] = policy.K.detach()[:, 0].clone()
    np.savez(out / "drift.npz", curves=curves, **{f"K_{e}": k.numpy() for e, k in snaps.items()})

    J0 = score_gains(env, K0[:, 0], a.sigma2, a.eval_episodes, a.seed + 1)
    J_snap = {e: score_gains(env, k, a.sigma2, a.eval_episodes, a.seed + 1) for e, k in snaps.items() if e}
    summary = {"args": vars(a), "wall_s": wall, "steps": res.steps, "configs": {}}
    for j, (name, cfg) in enumerate(zip(a.configs, cfgs)):
        s = slice(j * R, (j + 1) * R)
        k_g = torch.as_tensor(references.cartpole_lqr(env, cfg["gamma"])[0])
        J_g = score_gains(env, k_g[None].float(), a.sigma2, a.eval_episodes, a.seed + 1).item()
        blocks = curves[s].reshape(R, -1, 100).mean(-1).mean(0)
        K_end = snaps[a.episodes][s].double()
        rel = (K_end - k_g) / k_g.abs()
        J_end = J_snap[a.episodes][s]
        summary["configs"][name] = {
            "settings": cfg,
            "block100_mean": [round(float(v), 4) for v in blocks],
            "final_mean": float(curves[s][:, -a.episodes // 10 :].mean()),
            "J_start_mean": float(J0[s].mean()),
            "J_by_episode": {e: float(J[s].mean()) for e, J in J_snap.items()},
            "J_by_episode_worst": {e: float(J[s].min()) for e, J in J_snap.items()},
            "runs_J_end_below_start": int((J_end < J0[s]).sum()),
            "runs_J_end_below_start_5pct": int((J_end < J0[s] * 1.05).sum()),
            "K_gamma": k_g.tolist(),
            "J_K_gamma": J_g,
            "K_end_rel_offset_mean": rel.mean(0).tolist(),  # bias of the end gains relative to K_gamma
            "K_end_rel_offset_std": rel.std(0).tolist(),  # spread over runs
            "K_rel_dist_median_by_episode": {
                e: float(((k[s].double() - k_g) / k_g.abs()).norm(dim=-1).median()) for e, k in snaps.items()
            },
            "actor_steps_frac_median": float((loss.actor_steps[s].double() / res.steps).median()),
            "kl_capped_frac_median": (
                float((loss.kl_capped[s].double() / loss.actor_steps[s].clamp_min(1)).median()) if kl else None
            ),
        }
        row = summary["configs"][name]
        print(
            f"{name}: final {row['final_mean']:.3f}; J start {row['J_start_mean']:.3f} -> "
            + ", ".join(f"{e}: {v:.3f}" for e, v in row["J_by_episode"].items())
            + f"; J(K_gamma) {J_g:.3f}; below start {row['runs_J_end_below_start']}; "
            f"K offset mean {np.round(row['K_end_rel_offset_mean'], 3).tolist()} "
            f"std {np.round(row['K_end_rel_offset_std'], 3).tolist()}",
            flush=True,
        )
    (out / "summary.json").write_text(json.dumps(summary, indent=1))
    print(f"wall {wall:.0f} s, {res.steps} batched steps", flush=True)


BASE_SCALARS = dict(lmbda=0.8, gamma=0.995, beta=0.9, epsilon=math.pi / 180)

if __name__ == "__main__":
    main()
