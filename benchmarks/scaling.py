"""Throughput and memory per run of the batched learners against the number of runs N, and the cost's linearity.

    python benchmarks/scaling.py                 # N = 1, 3, 10, ..., 10000 for the three learners (< 10 min)
    python benchmarks/scaling.py --quick         # N = 1, 10, 100, 1000, 10000, shorter timings
    python benchmarks/scaling.py --runner-option fuse=8   # extra BatchedRunner options (checked against its signature)

The learners are the recipes' (the ones ``benchmarks/training.py`` builds: GPOMDP and NAC on the cart-pole, GPOMDP
on mountain car), compiled, stepped by ``BatchedRunner`` as the recipes step them; N runs are one batch, so
run-steps/s = N x batched steps/s (a run-step: one transition of one run with its learner update and
bookkeeping). Each N is a fresh runner (dynamo's caches reset first, so no N falls back to eager), warmed up
by one step (compilation), then timed over whole uniform blocks (one block, and at small N ``--repeats`` more
timings of about ``--target-s``), the fastest kept.

Memory per run, two measures:
- ``state_bytes_per_run``: bytes of every tensor of the runner's checkpoint state (env state, learners' losses,
  parameters and optimizer state, per-run random streams, episode bookkeeping, the block of uniforms), without
  the per-episode curve table, divided by N; ``curve_bytes_per_run``: that table (8 bytes per episode and metric).
- ``rss_bytes_per_run``: growth of the process's resident set from before the runner is built to after its
  timing, divided by N (includes compiled code and the step's temporaries: meaningful at large N only).

Linearity: the log-log slope of the time per batched step against N over the largest Ns (1: cost linear in
runs), and at fixed N (``--fixed-runs``, the same runner stepped on) the wall time and episodes done after 1, 2,
4, ... blocks of steps (slope 1 in steps: cost linear in episodes of bounded length). Written to
``benchmarks/results/scaling.json`` and ``benchmarks/results/scaling.png``. One thread; the machine may be
shared (compare within one run).
"""

from __future__ import annotations

import argparse
import ast
import gc
import importlib.util
import inspect
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np
import torch

from auv_torchrl.io import write_json
from auv_torchrl.training.runner import BatchedRunner

ROOT = Path(__file__).resolve().parents[1]
CASES = ["gpomdp/cartpole", "nac/cartpole", "gpomdp/mountain_car"]
RUNS = [1, 3, 10, 30, 100, 300, 1000, 3000, 10000]
QUICK_RUNS = [1, 10, 100, 1000, 10000]


def _load_training():
    spec = importlib.util.spec_from_file_location("bench_training", Path(__file__).with_name("training.py"))
    module = importlib.util.module_from_spec(spec)
    sys.modules["bench_training"] = module
    spec.loader.exec_module(module)
    return module


training = _load_training()  # its _runner builds the recipes' learners: one copy of that code


def parse_runner_options(items: list[str]) -> dict:
    """``["fuse=8", ...]`` -> ``{"fuse": 8}``, each name checked against ``BatchedRunner``'s signature."""
    params = inspect.signature(BatchedRunner).parameters
    out = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep:
            raise ValueError(f"--runner-option: expected KEY=VALUE, got {item!r}")
        if key not in params or key in ("env", "learners", "runs", "compile"):
            raise ValueError(f"--runner-option: BatchedRunner has no option {key!r} to set here")
        try:
            out[key] = ast.literal_eval(value)
        except (ValueError, SyntaxError):
            out[key] = value
    return out


def build_runner(case: str, n: int, options: dict) -> BatchedRunner:
    """``training._runner(case, n, compile=True)`` with ``options`` overriding its BatchedRunner arguments."""
    return training._runner(case, n, True, **options)


def tensor_bytes(obj, seen: set | None = None) -> int:
    """Bytes of the distinct tensor storages in a nested dict / list / tuple of tensors."""
    seen = set() if seen is None else seen
    if isinstance(obj, torch.Tensor):
        s = obj.untyped_storage()
        key = (s.data_ptr(), s.nbytes())
        if key in seen:
            return 0
        seen.add(key)
        return s.nbytes()
    if isinstance(obj, dict):
        return sum(tensor_bytes(v, seen) for v in obj.values())
    if isinstance(obj, (list, tuple)):
        return sum(tensor_bytes(v, seen) for v in obj)
    return 0


def rss_bytes() -> int:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")


def measure(case: str, n: int, target_s: float, repeats: int, options: dict) -> tuple[dict, BatchedRunner]:
    """Run-steps/s of a fresh compiled runner at ``n`` runs, its warm-up (the first step: compilation and the first
    block of uniforms) and memory per run; returns the row and the runner. Timings span whole uniform blocks (one
    draw each): one block first, then, when that took under ``target_s / 2``, ``repeats`` timings of about
    ``target_s``; the fastest rate is kept."""
    torch._dynamo.reset()  # no cache entries from earlier runners: every N compiles (no eager fallback)
    gc.collect()
    rss0 = rss_bytes()
    runner = build_runner(case, n, options)
    block = runner.block
    t0 = time.perf_counter()
    runner.run(until_step=1)
    warm = time.perf_counter() - t0
    timings = []  # (batched steps, seconds)
    t0 = time.perf_counter()
    runner.run(until_step=1 + block)
    timings.append((block, time.perf_counter() - t0))
    if timings[0][1] < target_s / 2:
        blocks = max(1, min(16, round(target_s / timings[0][1])))
        for _ in range(repeats):
            start, t0 = runner.step_count, time.perf_counter()
            runner.run(until_step=start + blocks * block)
            timings.append((blocks * block, time.perf_counter() - t0))
    if runner.step_count != 1 + sum(k for k, _ in timings):
        raise RuntimeError(f"{case} at N = {n}: the runs ended before the timing did (raise the episodes)")
    steps, best = max(timings, key=lambda t: t[0] / t[1])
    state = runner._state()
    state.pop("curves")  # (a checkpoint's: the slots started so far)
    curves = tensor_bytes(runner._curves)  # the whole table the runner holds
    state_b = tensor_bytes(state)
    rss = rss_bytes() - rss0
    row = {
        "runs": n,
        "run_steps_per_s": n * steps / best,
        "batched_step_s": best / steps,
        "timed_steps": steps,
        "warm_up_s": warm,
        "state_bytes_per_run": state_b / n,
        "curve_bytes_per_run": curves / n,
        "rss_bytes_per_run": rss / n,
    }
    return row, runner


def linearity_in_steps(runner: BatchedRunner, doublings: int) -> dict:
    """Wall time, batched steps and mean episodes done of a compiled, warmed-up ``runner`` after 1, 2, 4, ...
    uniform blocks more, with the log-log slope of time against steps (1: linear)."""
    start, t0 = runner.step_count, time.perf_counter()
    steps, times, episodes = [], [], []
    for i in range(doublings + 1):
        runner.run(until_step=start + runner.block * 2**i)
        times.append(time.perf_counter() - t0)
        steps.append(runner.step_count - start)
        episodes.append(float(runner.ep_count.double().mean()))
    if steps[-1] != runner.block * 2**doublings:
        raise RuntimeError(f"N = {runner.runs}: the runs ended before the linearity check did (raise the episodes)")
    return {
        "runs": runner.runs,
        "steps": steps,
        "wall_s": times,
        "mean_episodes_done": episodes,
        "slope_time_vs_steps": float(np.polyfit(np.log(steps), np.log(times), 1)[0]),
    }


def slope_in_runs(rows: list[dict], top: int = 3) -> float | None:
    """Log-log slope of the time per batched step against N over the ``top`` largest N (1: linear in runs)."""
    rows = sorted(rows, key=lambda r: r["runs"])[-top:]
    if len(rows) < 2:
        return None
    x = np.log([r["runs"] for r in rows])
    return float(np.polyfit(x, np.log([r["batched_step_s"] for r in rows]), 1)[0])


def plot(path: Path, result: dict) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(1, 3, figsize=(15, 4.5))
    for i, (case, rows) in enumerate(result["scaling"].items()):
        c = f"C{i}"
        n = [r["runs"] for r in rows]
        ax[0].loglog(n, [r["run_steps_per_s"] for r in rows], "o-", color=c, label=case)
        ax[1].loglog(n, [r["state_bytes_per_run"] for r in rows], "o-", color=c, label=f"{case}: state")
        rss = [(r["runs"], r["rss_bytes_per_run"]) for r in rows if r["rss_bytes_per_run"] > 0]
        if rss:
            ax[1].loglog(*zip(*rss), "x--", color=c, alpha=0.6, label=f"{case}: RSS growth")
        lin = result["linearity_in_steps"][case]
        ax[2].loglog(
            lin["steps"], lin["wall_s"], "o-", color=c, label=f"{case} (slope {lin['slope_time_vs_steps']:.2f})"
        )
        for a, (x, y) in ((ax[0], (n, [r["run_steps_per_s"] for r in rows])), (ax[2], (lin["steps"], lin["wall_s"]))):
            a.loglog(x, y[0] * np.asarray(x, dtype=float) / x[0], ":", color=c, lw=0.8)  # linear from the first point
        curve = rows[0]["curve_bytes_per_run"]
        ax[1].axhline(curve, color=c, ls=":", lw=0.8, label=f"{case}: curve table ({curve / 1024:.0f} KiB)")
    ax[0].set(
        xlabel="runs N (one batch)", ylabel="run-steps / s", title="throughput (compiled, one thread; dotted: linear)"
    )
    ax[1].set(xlabel="runs N", ylabel="bytes per run", title="memory per run")
    n_fixed = next(iter(result["linearity_in_steps"].values()))["runs"]
    ax[2].set(xlabel="batched steps", ylabel="wall s", title=f"cost vs steps at N = {n_fixed} (dotted: linear)")
    ax[2].xaxis.set_minor_formatter(plt.NullFormatter())
    for a in ax:
        a.grid(True, which="both", alpha=0.3)
        a.legend(fontsize=7)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="N = 1, 10, 100, 1000, 10000 and shorter timings")
    ap.add_argument("--runs", type=int, nargs="+", default=None, help="the Ns (default 1, 3, 10, ..., 10000)")
    ap.add_argument("--cases", nargs="+", default=CASES, choices=CASES)
    ap.add_argument("--target-s", type=float, default=None, help="seconds per timing (default 1, quick 0.3)")
    ap.add_argument("--repeats", type=int, default=None, help="timings per N, the best kept (default 2, quick 1)")
    ap.add_argument("--fixed-runs", type=int, default=100, help="N of the time-vs-steps check")
    ap.add_argument("--doublings", type=int, default=None, help="time-vs-steps check: 1, 2, ..., 2^D blocks")
    ap.add_argument(
        "--runner-option",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="an extra BatchedRunner option, e.g. fuse=8 (repeatable)",
    )
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results"), help="folder for scaling.json/png")
    args = ap.parse_args(argv)
    runs = args.runs or (QUICK_RUNS if args.quick else RUNS)
    target = args.target_s if args.target_s is not None else (0.3 if args.quick else 1.0)
    repeats = args.repeats if args.repeats is not None else (1 if args.quick else 2)
    doublings = args.doublings if args.doublings is not None else (3 if args.quick else 4)
    if min(runs) < 1 or args.fixed_runs < 1 or repeats < 1 or doublings < 1 or target <= 0:
        raise ValueError("--runs, --fixed-runs, --repeats, --doublings: must be >= 1; --target-s: > 0")
    options = parse_runner_options(args.runner_option)
    torch.set_num_threads(1)
    t_start = time.perf_counter()
    result = {
        "machine": platform.processor() or platform.machine(),
        "torch": torch.__version__,
        "threads": torch.get_num_threads(),
        "load_avg_at_start": os.getloadavg(),
        "runner_options": options,
        "scaling": {},
        "linearity_in_steps": {},
        "slope_time_per_step_vs_runs": {},
    }
    print(
        f"{'learner/env':22s} {'N':>6s} {'run-steps/s':>12s} {'warm-up s':>10s} {'state B/run':>12s} "
        f"{'curves B/run':>12s} {'RSS B/run':>10s}"
    )
    for case in args.cases:
        rows, lin = [], None
        for n in sorted(set(runs) | {args.fixed_runs}):
            r, runner = measure(case, n, target, repeats, options)
            if n == args.fixed_runs:  # the same compiled runner, stepped on
                lin = linearity_in_steps(runner, doublings)
            del runner
            if n not in runs:
                continue
            rows.append(r)
            print(
                f"{case:22s} {n:6d} {r['run_steps_per_s']:12.0f} {r['warm_up_s']:10.1f} "
                f"{r['state_bytes_per_run']:12.0f} {r['curve_bytes_per_run']:12.0f} "
                f"{r['rss_bytes_per_run']:10.0f}",
                flush=True,
            )
        result["scaling"][case] = rows
        result["slope_time_per_step_vs_runs"][case] = slope_in_runs(rows)
        result["linearity_in_steps"][case] = lin
        print(
            f"{case:22s} time per batched step vs N (largest 3 N): log-log slope "
            f"{result['slope_time_per_step_vs_runs'][case]}; at N = {args.fixed_runs}: wall vs steps "
            f"{lin['steps']} slope {lin['slope_time_vs_steps']:.3f}, mean episodes done "
            f"{[round(e, 1) for e in lin['mean_episodes_done']]}",
            flush=True,
        )
    result["wall_s"] = time.perf_counter() - t_start
    result["load_avg_at_end"] = os.getloadavg()
    out = Path(args.out)
    write_json(out / "scaling.json", result)
    plot(out / "scaling.png", result)
    print(f"wrote {out / 'scaling.json'} and {out / 'scaling.png'} ({result['wall_s']:.0f} s)")
    return result


if __name__ == "__main__":
    main()
