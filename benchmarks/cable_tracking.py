"""Env steps per second of ``CableTrackingEnv`` at N = 1, 100, 1000, and what that means for the
6.2 experiment's wall time.

For each N the env is stepped (a) through TorchRL (``env.step_and_maybe_reset``: step, step_mdp and
partial resets) and (b) through the raw ``transition`` with a ``torch.where`` restart of finished
vehicles from pre-drawn start states (the ``BatchedRunner`` path; with ``--compile`` also
``torch.compile``'d, as the recipes run at full scale), in the simulator and with the reality gap. Actions are pre-drawn U(-1, 1). Each measurement is repeated ``--repeats`` times,
interleaved, and the best rate is kept (the machine is shared; timing from ``throughput.py``). The env-only lower bound of the full 6.2 experiment
is ``2 approximators x 2000 episodes x 150 steps`` batched steps of N = 100 runs at the raw rate
(compiled when measured; learner time and early terminations not counted). Prints a table, writes ``cable_tracking.json``.

    python benchmarks/cable_tracking.py --out benchmarks/results
"""

from __future__ import annotations

import argparse
import platform
import time
from pathlib import Path

import torch

from auv_torchrl.envs.cable_tracking import CableTrackingEnv, RealityGap
from auv_torchrl.envs.cable_tracking.env import START_UNIFORMS
from auv_torchrl.io import write_json
from throughput import _best, torchrl_stepper  # benchmarks/throughput.py: interleaved best-of timing, TorchRL stepping

POOL = 64  # pre-drawn action batches, cycled


def _actions(n: int) -> torch.Tensor:
    return torch.rand(POOL, n, 2, generator=torch.Generator().manual_seed(0)) * 2 - 1


def torchrl_path(n: int, gap: bool):
    env = CableTrackingEnv(batch_size=(n,), seed=0, reality_gap=RealityGap() if gap else None)
    return torchrl_stepper(env, _actions(n))


def raw_path(n: int, gap: bool, compiled: bool = False):
    env = CableTrackingEnv(batch_size=(n,), seed=0, reality_gap=RealityGap() if gap else None)
    transition = torch.compile(env.transition, dynamic=False) if compiled else env.transition
    actions = _actions(n)
    starts = torch.stack([env.start_states(torch.rand(n, START_UNIFORMS, generator=torch.Generator().manual_seed(i)))
                          for i in range(8)])
    state, count, k = env.reset()["state"], torch.zeros(n, dtype=torch.int64), 0

    def step():
        nonlocal state, count, k
        state, _, terminated = transition(state, actions[k % POOL])
        count += 1
        done = terminated[:, 0] | (count >= env.max_steps)
        state = torch.where(done[:, None], starts[k % 8], state)
        count.masked_fill_(done, 0)
        k += 1

    return step


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, default=Path("benchmarks/results"), help="folder of cable_tracking.json")
    parser.add_argument("--sizes", type=int, nargs="+", default=[1, 100, 1000], help="batch sizes N")
    parser.add_argument("--seconds", type=float, default=1.0, help="timed seconds per measurement")
    parser.add_argument("--repeats", type=int, default=2, help="repeats; the best rate is kept")
    parser.add_argument("--threads", type=int, default=1, help="torch intra-op threads")
    parser.add_argument("--compile", action="store_true", help="also time the torch.compile'd raw path (~30 s warm-up per row)")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)

    rows = []
    for n in args.sizes:
        for gap in (False, True):
            makers = {"torchrl": lambda: torchrl_path(n, gap), "raw": lambda: raw_path(n, gap)}
            if args.compile:
                makers["compiled"] = lambda: raw_path(n, gap, compiled=True)
            best = _best(makers, dict.fromkeys(makers, n), args.seconds, args.repeats)
            rows.append({"N": n, "reality_gap": gap, "torchrl_steps_per_s": best["torchrl"], "raw_steps_per_s": best["raw"],
                         "raw_batched_steps_per_s": best["raw"] / n, "compiled_steps_per_s": best.get("compiled")})
    header = f"{'N':>6}{'gap':>6}{'torchrl env-steps/s':>22}{'raw env-steps/s':>18}{'raw batched steps/s':>22}{'compiled env-steps/s':>22}"
    print(header)
    print("-" * len(header))
    for r in rows:
        print(f"{r['N']:>6}{'yes' if r['reality_gap'] else 'no':>6}{r['torchrl_steps_per_s']:>22.4g}"
              f"{r['raw_steps_per_s']:>18.4g}{r['raw_batched_steps_per_s']:>22.4g}"
              f"{format(r['compiled_steps_per_s'], '.4g') if r['compiled_steps_per_s'] else '-':>22}")
    at100 = [r for r in rows if r["N"] == 100 and not r["reality_gap"]]
    estimate = None
    if at100:
        rate = at100[0]["compiled_steps_per_s"] or at100[0]["raw_steps_per_s"]
        estimate = 2 * 2000 * 150 / (rate / 100)
        print(f"6.2 at full scale, env only (2 x 2000 episodes x 150 steps at N = 100): >= {estimate / 60:.1f} min")
    meta = {"torch": torch.__version__, "threads": args.threads, "seconds_per_measurement": args.seconds,
            "repeats": args.repeats, "machine": platform.platform(), "time": time.strftime("%Y-%m-%dT%H:%M:%S")}
    path = write_json(args.out / "cable_tracking.json",
                      {"meta": meta, "rows": rows, "sim_6_2_env_only_lower_bound_s": estimate})
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
