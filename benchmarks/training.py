"""Training throughput of the batched online learners on the path the recipes take, compile time apart.

    python benchmarks/training.py                    # eager and compiled run-steps/s at N = 1, 10, 100, 1000
    python benchmarks/training.py --runs 100 --cases gpomdp/cartpole nac/cartpole --fuse 1 8
                                                     # compiled, one step vs 8 fused steps per call, and the
                                                     # expected wall time of the cart-pole full preset
    python benchmarks/training.py --runs 100 --compile --no-eager --unrolled 8 16
                                                     # also K = 8 and 16 steps unrolled (loop=False), the
                                                     # runner's former graph, beside the loop
    python benchmarks/training.py --cold ...         # compile without inductor's caches (a fresh machine)
    python benchmarks/training.py --recipes          # also time each recipe's full preset (long)
    python benchmarks/training.py --from-results     # also read the stepping times of finished full runs
                                                     # from results/*/checkpoints (no rerun)

A run-step is one transition of one run (act, env step, learner update, episode bookkeeping), timed on the
path the recipes take: the learners, envs and runner settings of the recipes' default (library) preset, built
by the recipes' own ``make_env`` and ``make_runner`` (``_runner``), stepped by ``BatchedRunner.run`` (without the
checkpoint file the recipes write every 5e4-1e5 steps: each timing's final save would dominate it, QL's streams
and curves are ~400 MB); compiled means ``torch.compile`` with inductor's C++ wrapper, as ``run`` always does.
``fuse`` is the runner's steps per
compiled call ("recipe": each recipe's own value, ``RECIPE_FUSE``), run by the graph's while_loop (the runner's
default) or, with ``--unrolled K ...``, also as K steps unrolled (``loop=False``, "unrolled K=..." rows). N runs
step together as one batch, so run-steps/s = N x batched steps/s (the fixed cost of one ``run`` call, which a recipe
pays once, is taken out: ``throughput``). Q-learning's table is timed at N runs of one
env (N <= 100: its tables are 81000 cells per run) and, compiled, at its recipe's shape too (10 runs x 1000
envs feeding each run's table; env transitions per second), with the time 10 runs x 1e7 episodes (the thesis's
budget) would take. The compile time (the first call) is measured and reported apart from the rate; the rate is the best
of ``--repeats`` timings (wall clock; the CPU-time rate is recorded too: the machine may be shared).
Printed as a table and written to ``benchmarks/results/training.json``. One thread (``OMP_NUM_THREADS=1``).
"""

from __future__ import annotations

import argparse
import math
import platform
import subprocess
import sys
import time
from pathlib import Path

import torch
from torch._dynamo.utils import counters

from auv_torchrl.io import write_json
from auv_torchrl.training.cli import select_preset
from auv_torchrl.training.runner import BatchedRunner

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "recipes"))
import cartpole  # noqa: E402  (recipes/ is a folder of scripts)
import mountain_car  # noqa: E402

CASES = ["gpomdp/mountain_car", "gpomdp/cartpole", "nac/cartpole", "qlearning/mountain_car"]
CARTPOLE_EPISODES = 2000
# batched steps of the cart-pole recipe's full preset per learner: 2000 episodes of up to 200 steps
# (the last full runs took 400000 (GPOMDP) and 394304 (NAC): some run always balances to the cap)
CARTPOLE_STEPS = CARTPOLE_EPISODES * 200
# fused steps per compiled call that the recipes pass (recipes/cartpole.py, recipes/mountain_car.py)
RECIPE_FUSE = {
    "gpomdp/mountain_car": mountain_car.GPOMDP_FUSE,
    "gpomdp/cartpole": cartpole.FUSE,
    "nac/cartpole": cartpole.FUSE,
    "qlearning/mountain_car": mountain_car.QL_FUSE,
}
QL_RUNS, QL_ENVS = mountain_car.Args.ql_runs, mountain_car.Args.ql_envs  # the recipe QL's runs, envs feeding each table


RECIPES = {"cartpole": cartpole, "mountain_car": mountain_car}


def _runner(
    case: str, n: int, compile: bool, fuse: int = 1, envs: int = 1, loop: bool = True, **options
) -> BatchedRunner:
    """The recipes' learners at their default (library) preset at ``n`` runs (``envs`` per run), each built by its
    recipe's own ``make_env`` and ``make_runner`` (recipes/cartpole.py, recipes/mountain_car.py; QL: 1e6 episodes
    per run, not the recipe's 1e7: only the curve table's size differs); ``options`` override the runner's."""
    algo, task = case.split("/")
    recipe = RECIPES[task]
    if task == "mountain_car":
        args = mountain_car.Args(runs=n, ql_runs=n, ql_envs=envs, ql_episodes=1_000_000, compile=compile)
    else:
        args = cartpole.Args(runs=n, episodes=CARTPOLE_EPISODES, compile=compile)
    args = select_preset(args, recipe.PRESETS)
    if algo != "qlearning" and envs != 1:  # (QL's envs are the recipe's ql_envs)
        options = {"envs": envs, **options}
    return recipe.make_runner(args, algo, recipe.make_env(args, algo), **{"fuse": fuse, "loop": loop, **options})


def throughput(
    case: str, n: int, steps: int, repeats: int, compile: bool, fuse: int = 1, envs: int = 1, loop: bool = True
) -> dict:
    """Time ``BatchedRunner.run``: the first call (compilation included: ``warm_up_s``), then the best of
    ``repeats`` timings of ``steps`` batched steps (``run_steps_per_s``, wall clock; ``cpu_run_steps_per_s``
    from this process's CPU time), and the graphs compiled (1 unless something recompiles). A recipe steps its
    whole run in one ``run`` call, so the cost of a call that takes no step (``run_call_s``: its setup and the
    result's copy of the curves, 40 MB for mountain car's 100 x 50000 episodes) is timed apart and taken out of
    each timing (where the timing is more than twice it: ``run_call_subtracted``)."""
    runner = _runner(case, n, compile, fuse, envs, loop)
    per_step = runner.runs * runner.envs
    steps = max(runner.block, steps // runner.block * runner.block)
    graphs = counters["stats"]["unique_graphs"]
    t0 = time.perf_counter()
    runner.run(until_step=fuse)
    compile_s = time.perf_counter() - t0
    runner.run(until_step=runner.block)  # the rest of the first uniform block: warm
    call, call_cpu = math.inf, math.inf
    for _ in range(repeats):
        t0, c0 = time.perf_counter(), time.process_time()
        runner.run(until_step=runner.step_count)
        call, call_cpu = min(call, time.perf_counter() - t0), min(call_cpu, time.process_time() - c0)
    best, best_cpu = math.inf, math.inf
    for _ in range(repeats):
        start, t0, c0 = runner.step_count, time.perf_counter(), time.process_time()
        runner.run(until_step=start + steps)
        best, best_cpu = min(best, time.perf_counter() - t0), min(best_cpu, time.process_time() - c0)
    # the no-step call is taken out only where the steps clearly dominate it: under load the two minima come from
    # different calls, and a difference near zero would print an absurd rate (then the whole time, a lower bound)
    subtract = best > 2 * call and best_cpu > 2 * call_cpu
    return {
        "run_steps_per_s": per_step * steps / (best - call if subtract else best),
        "cpu_run_steps_per_s": per_step * steps / (best_cpu - call_cpu if subtract else best_cpu),
        "run_call_s": call,
        "run_call_subtracted": subtract,
        "warm_up_s": compile_s,
        "graphs": counters["stats"]["unique_graphs"] - graphs,
    }


def _label(row: dict) -> str:
    return row["mode"] + (f" K={row['fuse']}" if row["mode"] != "eager" else "")


def cartpole_wall_estimate(rows: list[dict]) -> dict[str, float]:
    """Expected stepping time of the cart-pole recipe's full preset (100 runs, both learners) per mode (and
    compiled ``fuse``), from the N = 100 timings: first call (compile) + CARTPOLE_STEPS / batched steps per
    second, summed over the two learners."""
    out = {}
    groups = {label: [r for r in rows if _label(r) == label] for label in {_label(r) for r in rows}}
    # the recipe's own settings: each learner at its RECIPE_FUSE, looped
    groups["compiled, recipe K"] = [r for r in rows if r["mode"] == "compiled" and r["fuse"] == RECIPE_FUSE[r["case"]]]
    for label, group in groups.items():
        got = {r["case"]: r for r in group if 100 in r["run_steps_per_s"]}
        if {"gpomdp/cartpole", "nac/cartpole"} <= set(got):
            out[label] = sum(
                CARTPOLE_STEPS * 100 / got[c]["run_steps_per_s"][100] + got[c]["warm_up_s"][100]
                for c in ("gpomdp/cartpole", "nac/cartpole")
            )
    return out


def recipe_wall_time(name: str, out: Path) -> float:
    t0 = time.perf_counter()
    subprocess.run(
        [sys.executable, str(ROOT / "recipes" / f"{name}.py"), "--out", str(out), "--no-progress"], check=True
    )
    return time.perf_counter() - t0


def finished_runs(results: Path) -> dict:
    """Configuration, batched steps and stepping wall time of every recipe checkpoint under ``results``."""
    out = {}
    for ck in sorted(results.glob("*/checkpoints/*.pt")):
        state = torch.load(ck, weights_only=True)
        cfg = state["config"]
        out[f"{ck.parent.parent.name}/{ck.stem}"] = {
            "runs": cfg["runs"],
            "episodes": cfg["episodes"],
            "envs": cfg["envs"],
            "batched_steps": state["step_count"],
            "wall_s": state["wall_s"],
            "finished": bool((state["ep_count"] >= cfg["episodes"]).all()),
        }
    return out


def _cell(timed: dict, n: int, mode: str) -> str:
    if n not in timed:
        return "-"
    t = timed[n]
    return (
        f"{t['run_steps_per_s'] / 1e6:.2f}M ({t['cpu_run_steps_per_s'] / 1e6:.2f}M)"
        + (f" {t['warm_up_s']:.0f}s" if mode != "eager" else "")
        + (f" {t['graphs']}g" if t["graphs"] > 1 else "")
    )


def _fuses(values: list[str], case: str) -> list[int]:
    return sorted({RECIPE_FUSE[case] if v == "recipe" else int(v) for v in values})


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, nargs="+", default=[1, 10, 100, 1000])
    ap.add_argument("--steps", type=int, default=512, help="batched steps per timing (whole uniform blocks)")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--compile", action="store_true", help="also time the compiled step (C++ wrapper), as the recipes")
    ap.add_argument("--no-eager", action="store_true", help="skip the eager rows")
    ap.add_argument(
        "--fuse",
        nargs="+",
        default=["recipe"],
        help="compiled: batched steps per call to time ('recipe': each recipe's own, RECIPE_FUSE)",
    )
    ap.add_argument(
        "--unrolled", type=int, nargs="*", default=[], help="compiled: also time these K steps unrolled (loop=False)"
    )
    ap.add_argument("--cold", action="store_true", help="compile without inductor's caches (as on a fresh machine)")
    ap.add_argument("--cases", nargs="+", default=CASES, choices=CASES)
    ap.add_argument("--recipes", action="store_true", help="time each recipe's full preset (tens of minutes)")
    ap.add_argument(
        "--from-results",
        action="store_true",
        help="read wall time and steps of finished runs from results/*/checkpoints/*.pt",
    )
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "training.json"))
    args = ap.parse_args()
    torch.set_num_threads(1)
    if args.cold:
        torch._inductor.config.force_disable_caches = True
    rows = []
    print(f"{'learner/env':24s} {'mode':13s} " + " ".join(f"{'N=' + str(n):>22s}" for n in args.runs))
    for case in args.cases:
        modes = [] if args.no_eager else [("eager", 1)]
        modes += [("compiled", k) for k in _fuses(args.fuse, case)] if args.compile else []
        modes += [("unrolled", k) for k in args.unrolled] if args.compile else []
        # QL tables are 81000 cells per run: N = 1000 runs would need gigabytes, so QL stops at 100
        sizes = [n for n in args.runs if not (case.startswith("qlearning") and n > 100)]
        for mode, fuse in modes:
            timed = {
                n: throughput(
                    case,
                    n,
                    max(32, args.steps // (1 + n // 100)),
                    args.repeats,
                    mode != "eager",
                    fuse,
                    loop=mode != "unrolled",
                )
                for n in sizes
            }
            row = {"case": case, "mode": mode, "fuse": fuse}
            row |= {key: {n: t[key] for n, t in timed.items()} for key in next(iter(timed.values()))}
            rows.append(row)
            print(f"{case:24s} {_label(row):13s} " + " ".join(f"{_cell(timed, n, mode):>22s}" for n in args.runs))
    print("cells: run-steps/s wall (from CPU time), first call (compiled: compile time) s; Ng: N graphs compiled")
    ql_recipe = None
    if args.compile and "qlearning/mountain_car" in args.cases:  # at its recipe's shape
        fuse = RECIPE_FUSE["qlearning/mountain_car"]
        t = throughput("qlearning/mountain_car", QL_RUNS, args.steps, args.repeats, True, fuse, QL_ENVS)
        ql_recipe = {"runs": QL_RUNS, "envs": QL_ENVS, **t}
        ql_recipe["thesis_budget_s_per_episode_step"] = QL_RUNS * 1e7 / t["cpu_run_steps_per_s"]
        print(
            f"qlearning/mountain_car at its recipe's {QL_RUNS} runs x {QL_ENVS} envs, compiled: "
            f"{t['run_steps_per_s'] / 1e6:.2f}M env-steps/s ({t['cpu_run_steps_per_s'] / 1e6:.2f}M from CPU time); "
            f"10 runs x 1e7 episodes of L steps: ~{ql_recipe['thesis_budget_s_per_episode_step']:.0f} L s (CPU rate)"
        )
    result = {
        "machine": platform.processor() or platform.machine(),
        "torch": torch.__version__,
        "threads": torch.get_num_threads(),
        "cold_compile": args.cold,
        "throughput": rows,
    }
    if ql_recipe is not None:
        result["qlearning_recipe_shape"] = ql_recipe
    expected = cartpole_wall_estimate(rows)
    if expected:
        result["cartpole_full_preset_expected_s"] = expected
        for label, wall in expected.items():
            print(
                f"cart-pole recipe, full preset ({label}): ~{wall:.0f} s expected "
                f"({CARTPOLE_STEPS} batched steps per learner at N = 100, plus compile)"
            )
    if args.recipes:
        result["recipes_wall_s"] = {
            name: recipe_wall_time(name, ROOT / "results" / f"bench_{name}") for name in ("cartpole", "mountain_car")
        }
        for name, wall in result["recipes_wall_s"].items():
            print(f"recipe {name} (full preset): {wall:.0f} s")
    if args.from_results:
        result["recipe_runs"] = finished_runs(ROOT / "results")
        for key, r in result["recipe_runs"].items():
            print(
                f"full run {key}: {r['runs']} runs x {r['episodes']} episodes ({r['envs']} envs/run), "
                f"{r['batched_steps']} batched steps, {r['wall_s']:.0f} s stepping"
            )
    write_json(args.out, result)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
