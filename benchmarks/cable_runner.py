"""The runner's stepping rate on the 6.2 recipe's ANN learner (``recipes/cable_tracking_sim.py``: GPOMDP on the 4-3-2
ANN, sigma^2 0.1, discrete reward, ``fuse=16``, compiled with inductor's C++ wrapper) at N = ``--runs`` runs: the
compile warm-up (one fused call), then ``--calls`` fused calls timed through ``BatchedRunner.run``. The env step
(``CableTrackingEnv.transition``) is most of each step; ``benchmarks/cable_tracking.py --kernel`` times it alone.

    python benchmarks/cable_runner.py --runs 100 --calls 200
"""

from __future__ import annotations

import argparse
import time

import torch

from auv_torchrl.envs.cable_tracking import CableTrackingEnv
from auv_torchrl.modules import ANN, GaussianHead, PolicyActor
from auv_torchrl.objectives import GPOMDPLoss
from auv_torchrl.training.runner import BatchedRunner, Learner, init_streams

FUSE = 16  # recipes/cable_tracking_sim.py's FUSE["gpomdp_ann"]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--runs", type=int, default=100, help="runs N (6.2: 100)")
    parser.add_argument("--calls", type=int, default=200, help="fused calls timed")
    parser.add_argument("--repeats", type=int, default=3, help="timed repeats; the best is kept (a shared machine)")
    args = parser.parse_args()
    torch.set_num_threads(1)
    env = CableTrackingEnv(batch_size=(args.runs,), reward="discrete")
    actor = PolicyActor(GaussianHead(ANN(4, 3, 2, batch_shape=(args.runs,), streams=init_streams(args.runs, 0)), 0.1))
    learner = Learner(actor, GPOMDPLoss(actor, lmbda=0.98), torch.optim.SGD(actor.parameters(), lr=0.001))
    runner = BatchedRunner(env, learner, runs=args.runs, episodes=2000, metrics="return", compile=True, fuse=FUSE)
    t0 = time.perf_counter()
    runner.run(until_step=FUSE)
    warmup = time.perf_counter() - t0
    best = float("inf")
    for _ in range(args.repeats):
        t0 = time.perf_counter()
        runner.run(until_step=runner.step_count + FUSE * args.calls)
        best = min(best, time.perf_counter() - t0)
    steps = FUSE * args.calls
    print(
        f"6.2 ANN learner, N = {args.runs}, fuse {FUSE}: {best / steps * 1e6:.1f} us per batched step, "
        f"{steps * args.runs / best / 1e6:.3f}M run-steps/s (best of {args.repeats} x {steps} steps; "
        f"compile warm-up {warmup:.1f} s)"
    )


if __name__ == "__main__":
    main()
