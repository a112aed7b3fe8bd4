"""Issue 10, 6.2: why the barycentric sub-policies trail the ANN under the library preset (GPOMDP, running-mean
baseline b0 -1 rate 1e-3, sigma^2 0.3), one factor at a time, each factor a block of ``--runs`` runs x
``--episodes`` episodes.

    OMP_NUM_THREADS=1 .venv/bin/python experiments/issue10/cable_barycentric.py --out /tmp/cable

Each mesh structure (cells per axis, bounds) is one ``BatchedRunner``; inside it, block j of the batch runs
factor j: a per-run factor on the SGD step (``ScaledGPOMDP``: alpha x k), a per-run exploration variance
(``GaussianHead``'s ``sigma2`` buffer as ``[runs, 1]``, broadcast over the two actions), or the node values'
initial range (scaled per block). Every block starts from the same node draws (``init_streams``), as the
recipe. Measured per block: the mean over runs of each 100-episode block, the mean of episodes 951-1000
and the runs at or above the goal -13.6 (15% from the proportional controller's -11.84).

``--coverage DIR`` reads a full run's checkpoints (``DIR/checkpoints/gpomdp_{ann,barycentric}.pt`` of
``recipes/cable_tracking_sim.py``) and replays both learned policies (stochastic and mean, 10 episodes per run,
one step per observation until the cable is lost): the return, the episodes that lose the cable, where the
visited states lie relative to ``OBS_BOUNDS`` and the share of steps per cell of a 10 x 10 mesh, and the share
of each mesh's nodes that learning moved.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch

from auv_torchrl.envs.cable_tracking import CableTrackingEnv
from auv_torchrl.envs.cable_tracking.env import DOF_OBS, OBS_BOUNDS
from auv_torchrl.modules import ANN, BarycentricInterpolator, GaussianHead, PolicyActor, uniform_mesh
from auv_torchrl.objectives import GPOMDPLoss
from auv_torchrl.training.cable import DOFS, SubPolicyMeans
from auv_torchrl.training.runner import BatchedRunner, Learner, init_streams

GOAL = -13.6
LIB = dict(alpha=1.0, sigma2=0.3, init=1.0, brate=1e-3)  # alpha as a factor of the recipe's 0.001
Z = dict(init=0.0)  # the library preset's zero start
FACTORS = {
    "base": {},
    "alpha_x2": dict(alpha=2.0),
    "alpha_x3": dict(alpha=3.0),
    "alpha_x5": dict(alpha=5.0),
    "sigma2_0.2": dict(sigma2=0.2),
    "sigma2_0.5": dict(sigma2=0.5),
    "init_0": dict(init=0.0),
    "init_0.3": dict(init=0.3),
    # zero start combined with one other factor
    "z_alpha_x2": dict(Z, alpha=2.0),
    "z_alpha_x3": dict(Z, alpha=3.0),
    "z_alpha_x5": dict(Z, alpha=5.0),
    "z_sigma2_0.2": dict(Z, sigma2=0.2),
    "z_sigma2_0.5": dict(Z, sigma2=0.5),
    "z_brate_1e-2": dict(Z, brate=1e-2),
    "z_brate_1e-4": dict(Z, brate=1e-4),
}
# mesh structures: (approximator, cells per axis, fraction of OBS_BOUNDS the mesh spans: one for both axes of a
# sub-policy, or (position axis, rate axis))
STRUCTURES = {
    "bary10": ("barycentric", 10, 1.0),
    "bary4": ("barycentric", 4, 1.0),
    "bary5": ("barycentric", 5, 1.0),
    "bary20": ("barycentric", 20, 1.0),
    "bary10_half": ("barycentric", 10, 0.5),
    "bary10_rate_half": ("barycentric", 10, (1.0, 0.5)),
    "bary5_half": ("barycentric", 5, 0.5),
    "ann": ("ann", 3, 1.0),
}


class ScaledGPOMDP(GPOMDPLoss):
    """``GPOMDPLoss`` whose update is multiplied per run by ``factor`` (a per-run alpha under SGD(alpha))."""

    def __init__(self, *args, factor: torch.Tensor, **kwargs):
        super().__init__(*args, **kwargs)
        self.register_buffer("factor", factor)

    def online_gradient(self, tensordict):
        return [g * self.factor.reshape(-1, *([1] * (g.dim() - 1))).to(g) for g in super().online_gradient(tensordict)]


def mean_module(kind: str, cells: int, span: float, runs: int, seed: int):
    streams = init_streams(runs, seed)
    if kind == "ann":
        return ANN(4, cells, 2, batch_shape=(runs,), streams=streams)
    meshes = []
    for d in DOFS:  # as training.cable.sub_policy_mesh, with the bounds scaled by span
        spans = span if isinstance(span, tuple) else (span, span)
        b = [f * v for f, v in zip(spans, OBS_BOUNDS[DOF_OBS[d]])]
        meshes.append(
            BarycentricInterpolator(
                uniform_mesh([-v for v in b], b, cells), 1, batch_shape=(runs,), init_bound=1.0, streams=streams
            )
        )
    return SubPolicyMeans(*meshes)


def run_structure(name: str, factors: list[str], a) -> dict:
    kind, cells, span = STRUCTURES[name]
    cfgs = [{**LIB, **FACTORS[f]} for f in factors]
    R = a.runs
    N = R * len(cfgs)

    def per_run(key):
        return torch.tensor([c[key] for c in cfgs], dtype=torch.float32).repeat_interleave(R)

    mean = mean_module(kind, cells, span, R, a.seed)
    mean = _repeat_blocks(mean, len(cfgs), kind, cells, span, N)
    with torch.no_grad():  # initial range per block (node values / weights scaled)
        for p in mean.parameters():
            p.mul_(per_run("init").reshape(-1, *([1] * (p.dim() - 1))))
    head = GaussianHead(mean, 0.3)
    head.sigma2 = per_run("sigma2")[:, None]  # [N, 1]: each block's exploration variance
    actor = PolicyActor(head)
    loss = ScaledGPOMDP(actor, lmbda=0.98, baseline=-1.0, baseline_rate=1e-3, factor=per_run("alpha"))
    loss.eligibility.baseline_rate = per_run("brate").to(loss.eligibility.b)  # [N]: each block's baseline rate
    learner = Learner(actor, loss, torch.optim.SGD(actor.parameters(), lr=a.alpha))
    env = CableTrackingEnv(batch_size=(N,), reward="discrete")
    runner = BatchedRunner(env, learner, runs=N, episodes=a.episodes, seed=a.seed, metrics="return", compile=a.compile)
    t0 = time.perf_counter()
    curves = runner.run().curves.numpy()
    wall = time.perf_counter() - t0
    np.save(Path(a.out) / f"{name}.npy", curves)
    out = {"wall_s": wall, "steps": runner.step_count, "blocks": {}}
    for j, f in enumerate(factors):
        c = curves[j * R : (j + 1) * R]
        last = c[:, 950:1000].mean(1) if c.shape[1] >= 1000 else c[:, -50:].mean(1)
        row = {
            "settings": cfgs[j],
            "block100_mean": [round(float(v), 2) for v in c.reshape(R, -1, min(100, c.shape[1])).mean(-1).mean(0)],
            "last50_mean": float(last.mean()),
            "last50_std": float(last.std(ddof=1)),
            "runs_at_goal": int((last >= GOAL).sum()),
        }
        out["blocks"][f] = row
        print(
            f"{name} {f}: last-50 {row['last50_mean']:.2f} +- {row['last50_std']:.2f}, {row['runs_at_goal']}/{R} "
            f">= {GOAL}; 100-episode means {row['block100_mean']}",
            flush=True,
        )
    print(f"{name}: {wall:.0f} s wall, {runner.step_count} steps", flush=True)
    return out


def _repeat_blocks(mean, n_blocks, kind, cells, span, N):
    """The R-run module's initial parameters repeated for every block: a module of N = n_blocks R runs."""
    big = mean_module(kind, cells, span, N, 0)
    with torch.no_grad():
        for pb, ps in zip(big.parameters(), mean.parameters()):
            pb.copy_(ps.repeat(n_blocks, *([1] * (ps.dim() - 1))))
    return big


@torch.no_grad()
def coverage(ckpt: Path, episodes: int = 10, seed: int = 3) -> None:
    """Where the learned policies go: see the module docstring (``--coverage``)."""
    bounds = torch.tensor(OBS_BOUNDS)
    means = {}
    for name in ("gpomdp_ann", "gpomdp_barycentric"):
        state = torch.load(ckpt / f"{name}.pt", weights_only=False)["learners"][0]["loss"]
        p = {k.split("policy.mean.")[1]: v for k, v in state.items() if "policy.mean." in k}
        R = next(iter(p.values())).shape[0]
        if name == "gpomdp_ann":
            mean = ANN(4, p["W1"].shape[-2], 2, batch_shape=(R,))
        else:
            mean = SubPolicyMeans(
                *(BarycentricInterpolator([p[f"{d}.nodes_{i}"] for i in range(2)], 1, batch_shape=(R,)) for d in DOFS)
            )
            for d in DOFS:
                v = p[f"{d}.values"]
                print(f"{name} {d}: {float((v.abs() > 1e-3).float().mean()):.2f} of the nodes moved from 0")
        mean.load_state_dict(p, strict=False)
        means[name] = (mean, float(state["actor_network.policy.sigma2"]), R)
    for name, (mean, sigma2, R) in means.items():
        for std in (sigma2**0.5, 0.0):
            gen = torch.Generator().manual_seed(seed)
            rets, lost, obs = [], [], []
            for e in range(episodes):
                env = CableTrackingEnv(batch_size=(R,), reward="discrete", seed=seed + e)
                td, alive, ret = env.reset(), torch.ones(R, dtype=torch.bool), torch.zeros(R)
                for _ in range(env.max_steps):
                    o = td["observation"]
                    obs.append(o[alive])
                    a = mean(o) + std * torch.randn(R, 2, generator=gen)
                    td = env.transition(td.set("action", a))
                    ret += td["reward"][:, 0] * alive
                    alive &= ~td["terminated"][:, 0]
                rets.append(ret)
                lost.append(~alive)
            ret, lost, o = torch.cat(rets), torch.cat(lost), torch.cat(obs) / bounds
            q = np.quantile(o.abs().numpy(), 0.9, axis=0)
            print(
                f"{name}, action noise sd {std:.2f}: return {float(ret.mean()):.2f}, {float(lost.float().mean()):.3f} "
                f"of episodes lose the cable (return {float(ret[lost].mean()) if lost.any() else 0.0:.1f}, the "
                f"others {float(ret[~lost].mean()):.2f}); 90% of |obs|/bound (Theta, dTheta, x_g, dx_g) <= "
                f"{[round(float(v), 2) for v in q]}"
            )
            if std:
                for d in DOFS:
                    cell = ((o[:, DOF_OBS[d]].clamp(-1, 1) + 1) * 5).clamp(0, 9.999).long()
                    h = torch.zeros(10, 10).index_put_(tuple(cell.T), torch.ones(len(cell)), accumulate=True)
                    h = (h / h.sum()).flatten().sort(descending=True).values
                    busy = f"{h[:4].sum():.2f} / {h[:16].sum():.2f}"
                    print(f"  {d}: share of steps in the 4 / 16 busiest cells of 100: {busy}")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument(
        "--plan",
        nargs="+",
        default=["bary10:init_0,z_alpha_x2,z_alpha_x3,z_sigma2_0.5", "bary5:init_0,z_alpha_x2", "bary20:init_0"],
    )
    p.add_argument("--runs", type=int, default=20)
    p.add_argument("--episodes", type=int, default=1000)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--alpha", type=float, default=0.001)
    p.add_argument("--compile", action=argparse.BooleanOptionalAction, default=True)
    p.add_argument("--out")
    p.add_argument("--coverage", help="a full run's output folder: replay its learned policies instead")
    a = p.parse_args()
    if a.coverage:
        return coverage(Path(a.coverage) / "checkpoints")
    if not a.out:
        p.error("--out is required")
    Path(a.out).mkdir(parents=True, exist_ok=True)
    summary = {"args": vars(a), "structures": {}}
    for item in a.plan:
        name, factors = item.split(":")
        summary["structures"][name] = run_structure(name, factors.split(","), a)
        (Path(a.out) / "summary.json").write_text(json.dumps(summary, indent=1))


if __name__ == "__main__":
    main()
