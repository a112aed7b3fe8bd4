"""The thesis's 6.3 experiment in auv-torchrl against MushroomRL doing the same work, side by side in one call.

    python benchmarks/peers.py                   # ours: recipes/cartpole.py's full preset (100 runs x 2000 episodes,
                                                 # GPOMDP and NAC, compile included); MushroomRL: a sample,
                                                 # extrapolated linearly to 100 x 2000 per learner
    python benchmarks/peers.py --quick           # ours at 100 runs x 100 episodes (extrapolated), a smaller sample
    python benchmarks/peers.py --recipe-args="--nac-solver lu"   # extra flags for the recipe (e.g. new options)

The work: per learner, 100 independent runs of 2000 episodes each of the linearised cart-pole (eq. 6.4, 200-step
cap), the linear Gaussian policy N(a | K x, sigma^2) learnt by GPOMDP and by NAC. Ours is timed on the whole
work through the recipe's own code path (a subprocess: imports, LQR references, compilation, both learners,
figures and report). MushroomRL 1.10 (numpy, one run at a time; ``pip install -e ".[peers]"``) runs the same
numpy cart-pole (``_cartpole_numpy.py``, tested against our env's transitions) with its own ``GPOMDP`` and ``eNAC``
and ``GaussianPolicy`` over a ``LinearApproximator``, from the recipe's initial K per run; its time per episode
on a sample of runs x episodes, timed before and again after ours (the load of a shared machine drifts) and
pooled, is extrapolated linearly to the whole work (its runs are independent and sequential, so its cost is
linear in both). Without MushroomRL the script says so and times our side only.

Settings and their mismatches (MushroomRL's learners are episodic batch updates, ours online, one update per
transition):
- sigma^2, the initial K law (the recipe preset's) and the env are the same; actions are clipped in both envs.
- alpha: MushroomRL's ``SGDOptimizer(lr=alpha)`` steps once per fit of ``--fit-episodes`` episodes; ours steps
  alpha per transition (GPOMDP: alpha z_t r_t, Algorithm 4; NAC: alpha w when the angle test passes, Algorithm 10).
- GPOMDP: MushroomRL's fits >= 2 episodes (its assertion), with gamma = 1 (the thesis's GPOMDP does not
  discount) and its optimal per-step baseline; ours has the eligibility decay lambda, which it has no counterpart of.
- NAC: MushroomRL's eNAC regresses the episodes' returns on their summed scores and a constant (least squares
  over a fit's episodes, >= 5 for the 4 + 1 unknowns), gamma = the recipe's NAC gamma; ours is the online
  LSTD-Q(lambda) critic on 11 quadratic features with forgetting beta and the angle test (and, in the library
  preset, the KL trust region), which eNAC has no counterpart of.
Printed as a table, written to ``benchmarks/results/peers.json``. One thread each (``OMP_NUM_THREADS=1``); on a
shared machine the two sides see different loads: rerun for a second opinion.
"""

from __future__ import annotations

import argparse
import importlib.util
import os
import platform
import shlex
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from auv_torchrl.envs import references
from auv_torchrl.envs.cartpole import CartPoleEnv
from auv_torchrl.io import write_json

ROOT = Path(__file__).resolve().parents[1]
RECIPE = ROOT / "recipes" / "cartpole.py"
FULL_RUNS, FULL_EPISODES = 100, 2000
LEARNERS = {"gpomdp": "GPOMDP", "nac": "eNAC"}  # ours -> MushroomRL's counterpart


def _load(name: str, path: Path):
    spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module  # dataclasses look their module up while the file executes
    spec.loader.exec_module(module)
    return module


cartpole = _load("recipe_cartpole", RECIPE)
cpn = _load("_cartpole_numpy", Path(__file__).with_name("_cartpole_numpy.py"))


def recipe_args(preset: str):
    """The recipe's ``Args`` at its full preset ``preset`` (what ``recipes/cartpole.py --preset PRESET`` runs)."""
    return cartpole.select_preset(cartpole.Args(preset=preset), cartpole.PRESETS)


def time_ours(runs: int, episodes: int, preset: str, extra: list[str], out: Path) -> dict:
    """Wall time of ``recipes/cartpole.py`` on ``runs x episodes`` (a subprocess, everything included), and per
    learner the runner's stepping time (compilation included) and batched steps from its checkpoint."""
    cmd = [sys.executable, str(RECIPE), "--out", str(out), "--runs", str(runs), "--episodes", str(episodes)]
    cmd += ["--preset", preset, "--no-progress", *extra]
    env = dict(os.environ, OMP_NUM_THREADS="1")
    t0 = time.perf_counter()
    subprocess.run(cmd, check=True, env=env, stdout=subprocess.DEVNULL)
    wall = time.perf_counter() - t0
    learners = {}
    for name in LEARNERS:
        state = torch.load(out / "checkpoints" / f"{name}.pt", weights_only=True)
        learners[name] = {
            "runner_wall_s": state["wall_s"],
            "batched_steps": state["step_count"],
            "run_steps": state["step_count"] * runs,
            "run_steps_per_s": state["step_count"] * runs / state["wall_s"],
            "finished": bool((state["ep_count"] >= episodes).all()),
        }
    return {"command": shlex.join(cmd), "runs": runs, "episodes": episodes, "wall_s": wall, "learners": learners}


def mushroom_version() -> str | None:
    """MushroomRL's version, or None when it is not installed (or does not import)."""
    try:
        import mushroom_rl
    except ImportError:
        return None
    return mushroom_rl.__version__


def time_mushroom(learner: str, runs: int, episodes: int, fit_episodes: int, args, seed: int) -> dict:
    """MushroomRL's ``GPOMDP`` or ``eNAC`` on ``runs x episodes`` of the numpy cart-pole, one run after another
    (each from the recipe's initial K of that run); wall time, transitions and each episode's undiscounted return."""
    from mushroom_rl.algorithms.policy_search import GPOMDP, eNAC
    from mushroom_rl.approximators import Regressor
    from mushroom_rl.approximators.parametric import LinearApproximator
    from mushroom_rl.core import Core
    from mushroom_rl.policy import GaussianPolicy
    from mushroom_rl.utils.optimizers import SGDOptimizer

    if episodes % fit_episodes:
        raise ValueError(f"episodes: {episodes} is not a multiple of the fit size {fit_episodes}")
    k_lqr = torch.as_tensor(references.cartpole_lqr(CartPoleEnv(max_steps=200))[0], dtype=torch.float32)
    k0 = cartpole.initial_gain(args, k_lqr).double().numpy()  # [recipe runs, 1, 4]
    gamma = 1.0 if learner == "gpomdp" else args.nac_gamma
    alpha = args.gpomdp_alpha if learner == "gpomdp" else args.nac_alpha
    wall, steps, returns = 0.0, 0, []
    for r in range(runs):
        np.random.seed(seed * 100_003 + r)  # noqa: NPY002 (MushroomRL's policies draw from numpy's global stream)
        env = cpn.mushroom_env(gamma, seed=seed * 100_003 + r)
        mu = Regressor(LinearApproximator, input_shape=(4,), output_shape=(1,))
        mu.set_weights(k0[r % len(k0)].reshape(-1))
        policy = GaussianPolicy(mu, np.array([[args.sigma2]]))
        optimizer = SGDOptimizer(lr=alpha)
        agent = GPOMDP(env.info, policy, optimizer) if learner == "gpomdp" else eNAC(env.info, policy, optimizer)
        counted = _Counter()
        core = Core(agent, env, callback_step=counted)
        t0 = time.perf_counter()
        core.learn(n_episodes=episodes, n_episodes_per_fit=fit_episodes, quiet=True)
        wall += time.perf_counter() - t0
        steps += counted.steps
        returns.append(counted.returns)
    returns = np.array(returns)  # [runs, episodes]
    return {
        "algorithm": LEARNERS[learner],
        "runs": runs,
        "episodes": episodes,
        "fit_episodes": fit_episodes,
        "lr": alpha,
        "gamma": gamma,
        "sigma2": args.sigma2,
        "wall_s": wall,
        "transitions": steps,
        "steps_per_s": steps / wall,
        "s_per_episode": wall / (runs * episodes),
        "mean_episode_length": steps / (runs * episodes),
        "return_first_last": [float(returns[:, 0].mean()), float(returns[:, -1].mean())],
    }


def bracket(before: dict, after: dict) -> dict:
    """One learner's MushroomRL sample timed before and after ours, pooled (times, transitions and episodes
    summed), with each timing's seconds per episode kept."""
    out = dict(before)
    episodes = 2 * before["runs"] * before["episodes"]
    out["wall_s"] = before["wall_s"] + after["wall_s"]
    out["transitions"] = before["transitions"] + after["transitions"]
    out["steps_per_s"] = out["transitions"] / out["wall_s"]
    out["s_per_episode"] = out["wall_s"] / episodes
    out["mean_episode_length"] = out["transitions"] / episodes
    out["s_per_episode_before_after"] = [before["s_per_episode"], after["s_per_episode"]]
    return out


class _Counter:
    """Core ``callback_step``: counts transitions and sums each episode's undiscounted return."""

    def __init__(self):
        self.steps, self.returns, self._sum = 0, [], 0.0

    def __call__(self, samples):
        for s in samples:
            self.steps += 1
            self._sum += s[2]
            if s[-1]:
                self.returns.append(self._sum)
                self._sum = 0.0


def compare(ours: dict | None, peer: dict | None) -> dict:
    """Whole-work seconds of each side (MushroomRL extrapolated per learner; ours measured, or extrapolated
    linearly in episodes when run on fewer) and the speed-up."""
    full = FULL_RUNS * FULL_EPISODES
    out = {"work": f"{FULL_RUNS} runs x {FULL_EPISODES} episodes per learner, GPOMDP and NAC"}
    if peer is not None:
        out["mushroom_s"] = {k: v["s_per_episode"] * full for k, v in peer.items()}
        out["mushroom_total_s"] = sum(out["mushroom_s"].values())
    if ours is not None:
        measured = ours["runs"] * ours["episodes"] == full
        scale = 1.0 if measured else FULL_EPISODES / ours["episodes"]
        out["ours_measured_on_full_work"] = measured
        out["ours_total_s"] = ours["wall_s"] * scale if ours["runs"] == FULL_RUNS else None
        out["ours_runner_s"] = (
            {k: v["runner_wall_s"] * scale for k, v in ours["learners"].items()} if ours["runs"] == FULL_RUNS else None
        )
    if peer is not None and ours is not None and out["ours_total_s"]:
        out["speedup_total"] = out["mushroom_total_s"] / out["ours_total_s"]
        out["speedup_per_learner"] = {k: out["mushroom_s"][k] / out["ours_runner_s"][k] for k in LEARNERS}
    return out


def table(ours: dict | None, peer: dict | None, cmp: dict) -> str:
    rows = [f"{'':34s} {'GPOMDP':>14s} {'NAC / eNAC':>14s} {'total':>14s}"]
    fmt = lambda v: f"{v:14.1f}" if v is not None else f"{'-':>14s}"
    if ours is not None:
        tag = "measured" if cmp["ours_measured_on_full_work"] else f"extrapolated from {ours['episodes']} episodes"
        L = ours["learners"]
        rows.append(
            f"{'auv-torchrl run-steps/s':34s} " + " ".join(f"{L[k]['run_steps_per_s']:14.0f}" for k in LEARNERS)
        )
        if cmp["ours_runner_s"] is not None:
            rows.append(
                f"{'auv-torchrl s (' + tag[:21] + ')':34s} "
                + " ".join(fmt(cmp["ours_runner_s"][k]) for k in LEARNERS)
                + fmt(cmp["ours_total_s"])
            )
    if peer is not None:
        rows.append(
            f"{'MushroomRL steps/s (one run)':34s} " + " ".join(f"{peer[k]['steps_per_s']:14.0f}" for k in LEARNERS)
        )
        rows.append(
            f"{'MushroomRL s (extrapolated)':34s} "
            + " ".join(fmt(cmp["mushroom_s"][k]) for k in LEARNERS)
            + fmt(cmp["mushroom_total_s"])
        )
        g = peer["gpomdp"]
        rows.append(
            f"  MushroomRL: measured on {g['runs']} run(s) x {g['episodes']} episodes per learner"
            + (" before and after ours" if "s_per_episode_before_after" in g else "")
            + " (mean episode "
            + ", ".join(f"{peer[k]['mean_episode_length']:.0f}" for k in LEARNERS)
            + f" steps), extrapolated linearly to {FULL_RUNS} x {FULL_EPISODES}"
        )
    if ours is not None:
        rows.append(
            f"  auv-torchrl: recipes/cartpole.py, {ours['runs']} runs x {ours['episodes']} episodes, "
            f"{ours['wall_s']:.0f} s wall for the whole recipe (per learner: the runner's stepping time, "
            "compilation included)"
        )
    if "speedup_total" in cmp:
        rows.append(
            f"{'speed-up (MushroomRL / ours)':34s} "
            + " ".join(f"{cmp['speedup_per_learner'][k]:13.0f}x" for k in LEARNERS)
            + f"{cmp['speedup_total']:13.0f}x"
        )
    return "\n".join(rows)


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="ours on 100 x 100 (extrapolated), MushroomRL 1 run x 20")
    ap.add_argument("--preset", default="library", choices=sorted(cartpole.PRESETS), help="the recipe's preset")
    ap.add_argument("--ours-runs", type=int, default=FULL_RUNS, help="runs of our side (the full work: 100)")
    ap.add_argument("--ours-episodes", type=int, default=None, help="episodes of our side (full: 2000, quick: 100)")
    ap.add_argument("--recipe-args", default="", help="extra flags for recipes/cartpole.py, one string")
    ap.add_argument("--ours-out", default=None, help="the recipe's output folder (default: a temporary one)")
    ap.add_argument("--skip-ours", action="store_true", help="time MushroomRL only")
    ap.add_argument("--mushroom-runs", type=int, default=None, help="runs of the MushroomRL sample (default 4)")
    ap.add_argument("--mushroom-episodes", type=int, default=None, help="episodes per sampled run (default 50)")
    ap.add_argument(
        "--fit-episodes",
        type=int,
        nargs=2,
        default=[2, 5],
        metavar=("GPOMDP", "ENAC"),
        help="MushroomRL's episodes per fit (GPOMDP >= 2, eNAC >= 5)",
    )
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "peers.json"))
    args = ap.parse_args(argv)
    m_runs = args.mushroom_runs or (1 if args.quick else 4)
    m_eps = args.mushroom_episodes or (20 if args.quick else 50)
    o_eps = args.ours_episodes or (100 if args.quick else FULL_EPISODES)
    for name, v in (
        ("--ours-runs", args.ours_runs),
        ("--ours-episodes", o_eps),
        ("--mushroom-runs", m_runs),
        ("--mushroom-episodes", m_eps),
    ):
        if v < 1:
            raise ValueError(f"{name}: must be >= 1, got {v}")
    if args.fit_episodes[0] < 2 or args.fit_episodes[1] < 5:
        raise ValueError(f"--fit-episodes: GPOMDP needs >= 2, eNAC >= 5, got {args.fit_episodes}")
    torch.set_num_threads(1)
    rargs = recipe_args(args.preset)
    result = {
        "machine": platform.processor() or platform.machine(),
        "torch": torch.__version__,
        "cpus": os.cpu_count(),
        "load_avg_at_start": os.getloadavg(),
        "preset": args.preset,
    }

    version = mushroom_version()
    peer = None
    if version is None:
        print('MushroomRL is not installed (pip install -e ".[peers]"): timing auv-torchrl only')
    else:
        print(
            f"MushroomRL {version}: {m_runs} run(s) x {m_eps} episodes per learner, extrapolated to "
            f"{FULL_RUNS} x {FULL_EPISODES}",
            flush=True,
        )
        sample = lambda: {
            k: time_mushroom(k, m_runs, m_eps, fit, rargs, args.seed) for k, fit in zip(LEARNERS, args.fit_episodes)
        }
        peer = sample()

    ours = None
    if not args.skip_ours:
        print(
            f"auv-torchrl: recipes/cartpole.py, {args.ours_runs} runs x {o_eps} episodes (preset {args.preset})",
            flush=True,
        )
        with tempfile.TemporaryDirectory() as tmp:
            out = Path(args.ours_out) if args.ours_out else Path(tmp)
            ours = time_ours(args.ours_runs, o_eps, args.preset, shlex.split(args.recipe_args), out)
        if peer is not None:  # the sample again: the machine's load may have changed while ours ran
            print("MushroomRL: the same sample again", flush=True)
            peer = {k: bracket(v, w) for (k, v), w in zip(peer.items(), sample().values())}
    result["mushroom_rl"] = {"version": version, "learners": peer}
    result["auv_torchrl"] = ours
    result["comparison"] = compare(ours, peer)
    result["load_avg_at_end"] = os.getloadavg()
    print(table(ours, peer, result["comparison"]))
    write_json(args.out, result)
    print(f"wrote {args.out}")
    return result


if __name__ == "__main__":
    main()
