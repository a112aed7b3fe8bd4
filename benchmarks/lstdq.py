"""NAC's critic solve: one LSTDQ step (Algorithm 10: accumulate, solve, gate) with the "lu" solve (a batched LU,
O(D^3)) against "sherman_morrison" (the kept A^-1, O(D^2)) as batched torch ops (``kernel="torch"``) and as the fused
C++ op (``kernel="fused"``), and the NAC cart-pole through ``BatchedRunner`` with each.

    python benchmarks/lstdq.py                       # the table below, benchmarks/results/lstdq.json
    python benchmarks/lstdq.py --runs 100 --dims 15  # one cell

Part 1, per LSTDQ step (microseconds), for N runs and D = n_critic + n_actor: 15 (the cart-pole's 11 quadratic
features + 4 gains, 6.3.3) and 6 (a cable-tracking sub-policy's 4 features + 2 gains, 6.4.2), eager and
``torch.compile(dynamic=False)``. The transitions are a fixed policy's on the linear cart-pole (D = 15) or on a
damped double integrator (D = 6), recorded beforehand; the statistics are warmed up first so that the timing
sees the steady state (a valid inverse; the in-step refactorisations that still happen are counted and
included). Part 2: NAC on the cart-pole as recipes/cartpole.py's full preset runs it (N = 100, the library
preset's learner, compiled, 256 steps per call) with each solver, run-steps per second and the first call
(compilation included; ``run`` compiles with inductor's C++ wrapper; the Sherman-Morrison critic refactorises every
``maintain_every`` transitions inside its own step). One thread; the machine may be shared, so each time is the best of
``--repeats`` and the solvers alternate within a cell: compare the ratios.
"""

from __future__ import annotations

import argparse
import math
import platform
import time
from pathlib import Path

import torch

from auv_torchrl.envs import references
from auv_torchrl.envs.cartpole import CartPoleEnv
from auv_torchrl.io import write_json
from auv_torchrl.modules import LinearGaussian, PolicyActor, QuadraticFeatures
from auv_torchrl.objectives import LSTDQ, NACLoss
from auv_torchrl.training.runner import BatchedRunner, Learner, init_streams

ROOT = Path(__file__).resolve().parents[1]
VARIANTS = {
    "lu": {"solver": "lu"},
    "sm_torch": {"solver": "sherman_morrison", "kernel": "torch"},
    "sm_fused": {"solver": "sherman_morrison", "kernel": "fused"},
}
SOLVERS = tuple(VARIANTS)
POOL = 64  # recorded transitions, cycled through while timing


def transitions(n: int, D: int, count: int):
    """``count`` LSTDQ inputs of a fixed linear-Gaussian policy for ``n`` runs: the cart-pole (D = 15) or a damped
    double integrator (D = 6), quadratic critic features, 200-step episodes."""
    g = torch.Generator().manual_seed(0)
    dim = {15: 4, 6: 2}[D]
    if dim == 4:
        env = CartPoleEnv(action_max=1e9, p_max=1e9, theta_max=1e9, dtype=torch.float64)
        dynamics = lambda x, a: env.dynamics(x, a)[:2]
        K = torch.tensor([4.7, 7.7, -48.1, -12.8], dtype=torch.float64)  # ~K*/2, stabilising
    else:
        dt = 0.1
        dynamics = lambda x, a: (
            torch.stack([x[:, 0] + dt * x[:, 1], 0.9 * x[:, 1] + dt * a[:, 0]], -1),
            -(x.square().sum(-1, keepdim=True) + 0.01 * a.square()),
        )
        K = torch.tensor([-1.0, -1.5], dtype=torch.float64)
    pol = LinearGaussian(dim, 1, sigma2=0.1, batch_shape=(n,), dtype=torch.float64)
    with torch.no_grad():
        pol.mean.K.copy_(K.expand(n, 1, dim))
    feats = QuadraticFeatures(dim)
    x = (torch.rand(n, dim, generator=g, dtype=torch.float64) - 0.5) * 0.1
    out = []
    for t in range(count):
        with torch.no_grad():
            a = pol.mean(x) + math.sqrt(0.1) * torch.randn(n, 1, generator=g, dtype=torch.float64)
            nxt, r = dynamics(x, a)
            score = torch.cat([s.reshape(n, -1) for s in pol.log_prob_and_score(x, a)[1]], -1)
        start = torch.full((n,), t % 200 == 0)
        out.append((feats(x), feats(nxt), score, r[:, 0], torch.zeros(n, dtype=torch.bool), start))
        x = nxt if (t + 1) % 200 else (torch.rand(n, dim, generator=g, dtype=torch.float64) - 0.5) * 0.1
    return out


def step_times(n: int, D: int, steps: int, repeats: int, warm: int) -> dict:
    """Best microseconds per LSTDQ step, {solver: {mode: us}}, and the Sherman-Morrison refactorisations during
    the timed steps (run-steps that took the O(D^3) branch)."""
    torch._dynamo.reset()  # each cell compiles fresh graphs (dynamo's recompile limit counts per code object)
    n_critic = {15: 11, 6: 4}[D]
    data = transitions(n, D, warm + POOL)
    cores = {
        s: {m: LSTDQ(n_critic, D - n_critic, (n,), gamma=0.95, **VARIANTS[s]) for m in ("eager", "compiled")}
        for s in SOLVERS
    }
    fns = {}
    for s in SOLVERS:
        for m, core in cores[s].items():
            for x in data[:warm]:
                core.step(*x)
            fns[s, m] = torch.compile(core.step, dynamic=False) if m == "compiled" else core.step
            fns[s, m](*data[warm])  # compile
    before = {m: int(cores["sm_fused"][m].refactors.sum()) for m in ("eager", "compiled")}
    best = {key: math.inf for key in fns}
    pool = data[warm:]
    for _ in range(repeats):
        for key, f in fns.items():  # the solvers alternate: load changes hit both
            t0 = time.perf_counter()
            for k in range(steps):
                f(*pool[k % POOL])
            best[key] = min(best[key], (time.perf_counter() - t0) / steps * 1e6)
    refactors = {m: int(cores["sm_fused"][m].refactors.sum()) - before[m] for m in before}
    return {
        "us_per_step": {s: {m: best[s, m] for m in ("eager", "compiled")} for s in SOLVERS},
        "sherman_morrison_refactored_run_steps": refactors,
        "timed_run_steps": n * steps * repeats,
    }


FUSE = 256  # recipes/cartpole.py's steps per compiled call


def runner_rate(solver: str, n: int, steps: int, repeats: int) -> dict:
    """NAC cart-pole through the compiled ``BatchedRunner`` as recipes/cartpole.py's full preset runs it (the
    library preset's learner: gamma 0.995, lambda 0.95, the noise feature, the KL cap 1e-5; starts K = c K*,
    c ~ U(0.4, 2.0); ``FUSE`` steps per call) with ``solver``: run-steps per second (wall clock and from this
    process's CPU time) and the first call's seconds (compilation included)."""
    torch._dynamo.reset()
    env = CartPoleEnv(max_steps=200)
    actor = PolicyActor(LinearGaussian(4, 1, sigma2=0.1, batch_shape=(n,)))
    k_lqr = torch.as_tensor(references.cartpole_lqr(env)[0], dtype=torch.float32)
    with torch.no_grad():
        actor.policy.mean.K.copy_(k_lqr * (0.4 + 1.6 * init_streams(n, 0).uniform(1, 1)))
    loss = NACLoss(
        actor,
        QuadraticFeatures(4),
        lmbda=0.95,
        gamma=0.995,
        beta=0.9,
        epsilon=math.pi / 180,
        **VARIANTS[solver],
        max_kl=1e-5,
        fisher_rate=1e-3,
        step_size=0.01,
        noise_features=True,
    )
    runner = BatchedRunner(
        env,
        Learner(actor, loss, torch.optim.SGD(loss.online_parameters(), lr=0.01)),
        runs=n,
        episodes=2000,
        metrics="return",
        compile=True,
        fuse=FUSE,
    )
    steps = max(FUSE, steps // FUSE * FUSE)
    t0 = time.perf_counter()
    runner.run(until_step=FUSE)
    first = time.perf_counter() - t0
    runner.run(until_step=runner.block)  # the rest of the first uniform block
    best, best_cpu = math.inf, math.inf
    for _ in range(repeats):
        start, t0, c0 = runner.step_count, time.perf_counter(), time.process_time()
        runner.run(until_step=start + steps)
        best, best_cpu = min(best, time.perf_counter() - t0), min(best_cpu, time.process_time() - c0)
    return {"run_steps_per_s": n * steps / best, "cpu_run_steps_per_s": n * steps / best_cpu, "first_call_s": first}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, nargs="+", default=[1, 100, 1000])
    ap.add_argument("--dims", type=int, nargs="+", default=[15, 6], choices=[15, 6])
    ap.add_argument("--steps", type=int, default=100, help="LSTDQ steps per timing")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--warm", type=int, default=300, help="transitions before timing (past the start)")
    ap.add_argument("--runner-runs", type=int, default=100)
    ap.add_argument(
        "--runner-steps", type=int, default=8 * FUSE, help="batched steps per runner timing (whole fused calls)"
    )
    ap.add_argument("--no-runner", action="store_true", help="skip part 2")
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "lstdq.json"))
    args = ap.parse_args()
    torch.set_num_threads(1)
    rows = []
    print(
        f"{'D':>3s} {'N':>6s} {'mode':9s} {'lu us':>9s} {'SM torch':>9s} {'SM fused':>9s} {'fused/torch':>12s} "
        f"{'SM refactored':>14s}"
    )
    for D in args.dims:
        for n in args.runs:
            r = step_times(n, D, args.steps, args.repeats, args.warm)
            r.update(D=D, runs=n)
            rows.append(r)
            for m in ("eager", "compiled"):
                lu, smt, smf = (r["us_per_step"][s][m] for s in SOLVERS)
                frac = r["sherman_morrison_refactored_run_steps"][m] / r["timed_run_steps"]
                print(
                    f"{D:3d} {n:6d} {m:9s} {lu:9.0f} {smt:9.0f} {smf:9.0f} {smt / smf:11.2f}x {frac:13.2%}", flush=True
                )
    result = {
        "machine": platform.processor() or platform.machine(),
        "torch": torch.__version__,
        "threads": torch.get_num_threads(),
        "lstdq_step": rows,
    }
    if not args.no_runner:
        rates = {s: runner_rate(s, args.runner_runs, args.runner_steps, args.repeats) for s in SOLVERS}
        result["nac_cartpole_runner"] = {"runs": args.runner_runs, "fuse": FUSE, **rates}
        for s, r in rates.items():
            print(
                f"NAC cart-pole, BatchedRunner N = {args.runner_runs} compiled, fuse {FUSE}, {s}: "
                f"{r['run_steps_per_s'] / 1e6:.2f}M run-steps/s ({r['cpu_run_steps_per_s'] / 1e6:.2f}M from CPU time), "
                f"first call {r['first_call_s']:.0f} s"
            )
    write_json(args.out, result)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
