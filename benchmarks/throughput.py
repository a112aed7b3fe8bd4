"""Env steps per second of the batched torch envs against gymnasium, in one run (machine noise cancels
in the ratios).

For each batch size N: our ``MountainCarEnv`` and ``CartPoleEnv`` stepped (a) through TorchRL
(``env.step_and_maybe_reset``: ``step`` + ``step_mdp`` + partial resets) and (b) through the raw
``transition`` with a ``torch.where`` restart of the finished elements; against gymnasium's
``MountainCar-v0`` (one env, ``.unwrapped``, reset on termination) and gymnasium's vectorised
``CartPole-v1`` (``make_vec(..., vectorization_mode="vector_entry_point")``, N envs, autoreset).
Random actions are drawn before the timed loop. Prints a table and writes ``throughput.json``.

    python benchmarks/throughput.py --out benchmarks/results
"""

from __future__ import annotations

import argparse
import platform
import time
from pathlib import Path

import gymnasium
import numpy as np
import torch

from auv_torchrl.envs import CartPoleEnv, MountainCarEnv
from auv_torchrl.training.io import write_json

CHUNK = 50  # steps between clock reads


def _rate(step, n_envs: int, seconds: float) -> float:
    """Env steps per second of ``step()`` (one batched step of ``n_envs`` envs), after a warm-up."""
    for _ in range(CHUNK):
        step()
    steps, t0 = 0, time.perf_counter()
    while (elapsed := time.perf_counter() - t0) < seconds:
        for _ in range(CHUNK):
            step()
        steps += CHUNK
    return steps * n_envs / elapsed


def _random_actions(env, count: int):
    """``count`` pre-drawn action batches for ``env`` (indices for mountain car, U(-1, 1) for cart-pole)."""
    g = torch.Generator().manual_seed(0)
    if isinstance(env, MountainCarEnv):
        return torch.randint(0, 3, (count, *env.batch_size), generator=g)
    return torch.rand(count, *env.batch_size, 1, generator=g) * 2 - 1


def ours_torchrl(cls, n: int, seconds: float) -> float:
    env = cls(batch_size=(n,), seed=0)
    actions = _random_actions(env, 256)
    td = env.reset()
    k = 0

    def step():
        nonlocal td, k
        td.set("action", actions[k % 256])
        _, td = env.step_and_maybe_reset(td)
        k += 1

    return _rate(step, n, seconds)


def ours_raw(cls, n: int, seconds: float) -> float:
    env = cls(batch_size=(n,), seed=0)
    actions = _random_actions(env, 256)
    g = torch.Generator().manual_seed(0)
    state, count = env.reset()["observation"], torch.zeros(n, dtype=torch.int64)
    k = 0

    def step():
        nonlocal state, count, k
        state, _, terminated = env.transition(state, actions[k % 256])
        count += 1
        done = terminated[:, 0] | (count >= env.max_steps)
        fresh = env.start_states(torch.rand(n, env.obs_dim, generator=g))
        state = torch.where(done[:, None], fresh, state)
        count.masked_fill_(done, 0)
        k += 1

    return _rate(step, n, seconds)


def gym_mountain_car(seconds: float) -> float:
    env = gymnasium.make("MountainCar-v0").unwrapped
    env.reset(seed=0)
    actions = np.random.default_rng(0).integers(0, 3, 256).tolist()
    k = 0

    def step():
        nonlocal k
        if env.step(actions[k % 256])[2]:
            env.reset()
        k += 1

    return _rate(step, 1, seconds)


def gym_cartpole_vec(n: int, seconds: float) -> float:
    env = gymnasium.make_vec("CartPole-v1", num_envs=n, vectorization_mode="vector_entry_point")
    env.reset(seed=0)
    actions = np.random.default_rng(0).integers(0, 2, (256, n))
    k = 0

    def step():
        nonlocal k
        env.step(actions[k % 256])
        k += 1

    return _rate(step, n, seconds)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, default=Path("benchmarks/results"), help="folder of throughput.json")
    parser.add_argument("--sizes", type=int, nargs="+", default=[1, 64, 1024, 4096], help="batch sizes N")
    parser.add_argument("--seconds", type=float, default=1.0, help="timed seconds per measurement")
    parser.add_argument("--threads", type=int, default=1, help="torch intra-op threads")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)

    gym_mc = gym_mountain_car(args.seconds)
    rows = []
    for n in args.sizes:
        for name, cls, theirs_name, theirs in (
            ("MountainCarEnv", MountainCarEnv, "gymnasium MountainCar-v0 (1 env)", gym_mc),
            ("CartPoleEnv", CartPoleEnv, f"gymnasium CartPole-v1 vector ({n} envs)", gym_cartpole_vec(n, args.seconds)),
        ):
            torchrl_sps, raw_sps = ours_torchrl(cls, n, args.seconds), ours_raw(cls, n, args.seconds)
            rows.append({"env": name, "N": n, "torchrl_steps_per_s": torchrl_sps, "raw_steps_per_s": raw_sps,
                         "baseline": theirs_name, "baseline_steps_per_s": theirs,
                         "ratio_torchrl": torchrl_sps / theirs, "ratio_raw": raw_sps / theirs})

    header = f"{'env':<15}{'N':>6}{'torchrl/s':>13}{'raw/s':>13}{'baseline/s':>13}{'ratio tr':>10}{'ratio raw':>11}  baseline"
    print(header)
    print("-" * len(header))
    for r in rows:
        print(f"{r['env']:<15}{r['N']:>6}{r['torchrl_steps_per_s']:>13.3g}{r['raw_steps_per_s']:>13.3g}"
              f"{r['baseline_steps_per_s']:>13.3g}{r['ratio_torchrl']:>10.2f}{r['ratio_raw']:>11.2f}  {r['baseline']}")
    meta = {"torch": torch.__version__, "gymnasium": gymnasium.__version__, "threads": args.threads,
            "seconds_per_measurement": args.seconds, "machine": platform.platform(),
            "time": time.strftime("%Y-%m-%dT%H:%M:%S")}
    path = write_json(args.out / "throughput.json", {"meta": meta, "rows": rows})
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
