"""The runner's stepping rate on a 6.2 recipe learner (``recipes/cable_tracking_sim.py``: GPOMDP on the 4-3-2 ANN or
the two barycentric sub-policies, discrete reward, compiled with inductor's C++ wrapper), built by the recipe's own
``make_env`` and ``make_runner`` at its ``--preset`` (default: the recipe's default) and ``FUSE``, at N = ``--runs``
runs: the compile warm-up (one fused call), then ``--calls`` fused calls timed through ``BatchedRunner.run``. The env
step (``CableTrackingEnv.transition``) is most of each step; ``benchmarks/cable_tracking.py --kernel`` times it alone.

    python benchmarks/cable_runner.py --runs 100 --calls 200
    python benchmarks/cable_runner.py --policy barycentric --preset thesis
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import torch

from auv_torchrl.training.cli import select_preset

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "recipes"))
import cable_tracking_sim  # (recipes/ is a folder of scripts)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--runs", type=int, default=100, help="runs N (6.2: 100)")
    parser.add_argument("--calls", type=int, default=200, help="fused calls timed")
    parser.add_argument("--repeats", type=int, default=3, help="timed repeats; the best is kept (a shared machine)")
    parser.add_argument("--policy", choices=("ann", "barycentric"), default="ann", help="the approximator")
    parser.add_argument(
        "--preset", choices=sorted(cable_tracking_sim.PRESETS), default=cable_tracking_sim.Args.preset, help="preset"
    )
    args = parser.parse_args()
    torch.set_num_threads(1)
    name = f"gpomdp_{args.policy}"
    recipe_args = cable_tracking_sim.Args(runs=args.runs, preset=args.preset, compile=True)
    recipe_args = select_preset(recipe_args, cable_tracking_sim.PRESETS)
    runner = cable_tracking_sim.make_runner(recipe_args, name, cable_tracking_sim.make_env(recipe_args, name))
    fuse = runner.fuse
    t0 = time.perf_counter()
    runner.run(until_step=fuse)
    warmup = time.perf_counter() - t0
    best = float("inf")
    for _ in range(args.repeats):
        t0 = time.perf_counter()
        runner.run(until_step=runner.step_count + fuse * args.calls)
        best = min(best, time.perf_counter() - t0)
    steps = fuse * args.calls
    print(
        f"6.2 {name} learner ({args.preset} preset), N = {args.runs}, fuse {fuse}: {best / steps * 1e6:.1f} us per "
        f"batched step, {steps * args.runs / best / 1e6:.3f}M run-steps/s (best of {args.repeats} x {steps} steps; "
        f"compile warm-up {warmup:.1f} s)"
    )


if __name__ == "__main__":
    main()
