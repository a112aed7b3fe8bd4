"""Issue 10, 6.4 step 1: one learner of recipes/two_step.py (NAC or GPOMDP sub-policies, built by the recipe's own
``nac_learners`` / ``gpomdp_learners`` from its ``Args``) on the simulator, with the sub-policies' gains recorded
every ``--chunk`` episodes, to compare one factor at a time and to follow single runs.

    OMP_NUM_THREADS=1 .venv/bin/python experiments/issue10/step10_step1.py --algo nac --runs 20 --episodes 1000 \
        --set preset=thesis --set nac_max_kl=1e-5 --tag nac_kl

``--set FIELD=VALUE`` overrides a field of the recipe's ``Args`` (after its ``--preset``, like a flag). One JSON line
per experiment goes to ``experiments/issue10/out/step10_results.jsonl``; the curves and gain histories to
``results/issue10/step10_<tag>.npz`` (git-ignored).

Runaway (the recipe's definitions, ``two_step.gain_runaway`` / ``below_start``): a run whose sub-policy gain leaves
max_i |K_i| <= 10 max_i |K_ref,i| (K_ref the hand-written proportional controller's gains: 20 for both DoFs), or whose
last-100-episode mean return is worse than doing nothing on the same starts (``worse_than``); also listed: the runs
whose last-100-episode mean is below their first 100's (``below_start``).
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib.util
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch

from auv_torchrl.envs.cable_tracking import CableTrackingEnv
from auv_torchrl.training.cable import DOFS
from auv_torchrl.training.cli import select_preset
from auv_torchrl.training.runner import BatchedRunner, init_streams

ROOT = Path(__file__).resolve().parents[2]


def load_recipe():
    spec = importlib.util.spec_from_file_location("two_step", ROOT / "recipes" / "two_step.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules["two_step"] = mod  # dataclasses look their module up
    spec.loader.exec_module(mod)
    return mod


def parse_value(v: str):
    for kind in (int, float):
        try:
            return kind(v)
        except ValueError:
            pass
    return {"true": True, "false": False}.get(v.lower(), v)


def gains(learners) -> dict[str, np.ndarray] | None:
    """``{dof: [runs, 2]}`` linear-Gaussian gains (NAC's actors), None for other policies."""
    out = {}
    for d, L in zip(DOFS, learners):
        K = getattr(L.actor.policy, "K", None)
        if K is None:
            return None
        out[d] = K.detach().reshape(K.shape[0], -1).double().numpy().copy()
    return out


def stats(ts, curve: np.ndarray, K: np.ndarray | None, dof: str, every: int, none: float) -> dict:
    first, last = np.nanmean(curve[:, :100], 1), np.nanmean(curve[:, -100:], 1)
    n = curve.shape[0]
    ci = lambda x: 1.96 * np.nanstd(x, ddof=1) / np.sqrt(n) if n > 1 else float("nan")
    checkpoints = {}
    for e in range(every, curve.shape[1] + 1, every):
        block = np.nanmean(curve[:, e - every : e], 1)
        checkpoints[e] = [round(float(block.mean()), 3), round(float(ci(block)), 3)]
    out = {
        "first100": round(float(first.mean()), 3),
        "last100": round(float(last.mean()), 3),
        "last100_ci95": round(float(ci(last)), 3),
        "last100_median": round(float(np.median(last)), 3),
        "worst3_last100": [round(float(v), 2) for v in np.sort(last)[:3]],
        "worst3_runs": [int(i) for i in np.argsort(last)[:3]],
        "below_start": [int(i) for i in np.flatnonzero(ts.below_start(curve))],
        "worse_than_no_action": [int(i) for i in np.flatnonzero(ts.worse_than(curve, none))],
        "checkpoints": checkpoints,
    }
    if K is not None:
        out["K_gt_bound"] = [int(i) for i in np.flatnonzero(ts.gain_runaway(K, dof))]
        out["K_median"] = [round(float(v), 3) for v in np.median(K, 0)]
    return out


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--algo", choices=["nac", "gpomdp"], default="nac")
    ap.add_argument("--runs", type=int, default=20)
    ap.add_argument("--episodes", type=int, default=1000)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--first-run", type=int, default=0, help="index of the first run (run r of a larger batch)")
    ap.add_argument("--chunk", type=int, default=50, help="episodes (of 150 steps) between gain snapshots")
    ap.add_argument("--every", type=int, default=100, help="episodes per checkpoint block in the summary")
    ap.add_argument("--set", action="append", default=[], help="FIELD=VALUE of two_step.Args")
    ap.add_argument("--tag", required=True)
    ap.add_argument("--no-compile", action="store_true")
    ap.add_argument("--checkpoint", help="save the finished runner here (the recipe's --resume reads it)")
    a = ap.parse_args()
    ts = load_recipe()
    overrides = dict(kv.split("=", 1) for kv in a.set)
    preset = overrides.pop("preset", "library")
    args = ts.Args(runs=a.runs, episodes=a.episodes, seed=a.seed, preset=preset)
    explicit = {k: parse_value(v) for k, v in overrides.items()}
    args = dataclasses.replace(args, **explicit)
    object.__setattr__(args, "_explicit_fields", frozenset(explicit))
    args = select_preset(args, ts.PRESETS)
    make = ts.nac_learners if a.algo == "nac" else ts.gpomdp_learners
    learners = make(args, a.runs, init_streams(a.runs, a.seed, first_run=a.first_run))
    env = CableTrackingEnv(batch_size=(a.runs,), reward="continuous")
    runner = BatchedRunner(
        env,
        learners,
        runs=a.runs,
        episodes=a.episodes,
        seed=a.seed,
        first_run=a.first_run,
        metrics=ts.DOF_METRICS,
        action_keys=ts.ACTION_KEYS,
        compile=not a.no_compile,
    )
    t0 = time.perf_counter()
    history, counts = [], []
    K0 = gains(learners)
    step = 0
    while True:
        step += a.chunk * 150  # an episode is at most 150 steps: every run has >= chunk more episodes
        res = runner.run(until_step=step)
        K = gains(learners)
        if K is not None:
            history.append(np.stack([K[d] for d in DOFS]))  # [dofs, runs, 2]
        counts.append(runner.ep_count.numpy().copy())
        if res.finished:
            break
    wall = time.perf_counter() - t0
    if a.checkpoint:
        runner.save(a.checkpoint)
    curves = {d: c.numpy() for d, c in res.metrics.items()}
    out = {"tag": a.tag, "algo": a.algo, "runs": a.runs, "first_run": a.first_run, "episodes": a.episodes}
    out["seed"] = a.seed
    out |= {"preset": args.preset, "set": explicit, "wall_s": round(wall, 1), "steps": res.steps}
    Kf = gains(learners)
    none = ts.references(args)["no action"]
    for d in DOFS:
        out[d] = stats(ts, curves[d], None if Kf is None else Kf[d], d, a.every, none[d])
    if a.algo == "nac":
        out["kl_capped_fraction"] = {
            d: float(L.loss.kl_capped.sum() / max(1, int(L.loss.actor_steps.sum())))
            for d, L in zip(DOFS, learners)
            if getattr(L.loss, "max_kl", None) is not None
        }
        out["actor_steps_per_run"] = {d: float(L.loss.actor_steps.double().mean()) for d, L in zip(DOFS, learners)}
    print(json.dumps(out))
    log = Path(__file__).parent / "out" / "step10_results.jsonl"
    log.parent.mkdir(exist_ok=True)
    with open(log, "a") as f:
        f.write(json.dumps(out) + "\n")
    npz = ROOT / "results" / "issue10" / f"step10_{a.tag}.npz"
    npz.parent.mkdir(parents=True, exist_ok=True)
    extra = {} if K0 is None else {"K0": np.stack([K0[d] for d in DOFS]), "K_history": np.stack(history)}
    np.savez_compressed(npz, **{f"curve_{d}": c for d, c in curves.items()}, counts=np.stack(counts), **extra)


if __name__ == "__main__":
    torch.set_num_threads(1)
    main()
