"""Hyper-parameter sweeps on Ray: a grid or random search over any recipe's arguments and seeds, each
trial one recipe run (its batch of runs inside), aggregated across seeds with rliable.

    python recipes/sweep.py cartpole --param gpomdp_alpha=0.005,0.01,0.02 --seeds 0,1,2 \\
        --out results/sweep_cartpole -- --quick
    python recipes/sweep.py cartpole --param gpomdp_alpha=loguniform:1e-3:1e-1 --samples 8 --address auto -- --quick

Each trial calls the recipe's own ``main(parse_args(Args, argv))`` inside a Ray worker: the recipe's
CLI parses and checks the values, the summary comes back as a dict (``training/report.py``'s
schema), and a worker process imports torch once for all the trials it runs (a subprocess per trial
would import it again each time). ``argv`` is the arguments after ``--``, then the trial's values,
``--seed S``, ``--out OUT/trials/ID`` and ``--no-progress``; so a trial's values override the
recipe's ``--quick`` preset where the recipe applies it with ``training.cli.apply_preset``.

Ray: without ``--address`` a local instance is started in-process (``num_cpus``, no dashboard,
logs in a temporary folder) and stopped at the end; with ``--address`` (``auto`` or
``ray://host:10001``) the trials go to that cluster, whose nodes must have auv-torchrl installed;
the recipe's folder is shipped to them (Ray's ``working_dir``). Trial folders are then written on
the node that ran them; the tables and figure, written by the driver, hold every trial's numbers.

Aggregates (Agarwal et al. 2021, "Deep RL at the edge of the statistical precipice", rliable): for
each configuration and each of the recipe's algorithms, the scores are the final levels of every
independent run of every seed (each run's mean over its last 10% episodes, ``stats.final_levels``,
the level the recipe's ``final_mean`` averages). One task, so the stratified bootstrap resamples
runs; interquartile mean (IQM, the 25% trimmed mean) and mean with 95% percentile-bootstrap
intervals, and performance profiles (the fraction of runs whose score beats tau).

Outputs in ``--out``: ``trials.csv`` (one row per trial and algorithm), ``aggregates.csv``,
``sweep.md`` (both tables), ``sweep.json``, ``sweep.png`` (IQM with intervals, performance
profiles), ``trials/ID/`` (each recipe run's own outputs).
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import importlib.util
import inspect
import io as _io
import itertools
import json
import logging
import math
import re
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from . import io
from .training.stats import final_levels

try:
    import ray
    from rliable import library as rly
    from rliable import metrics as rly_metrics
except ImportError as e:  # pragma: no cover - the message is the point
    raise ImportError(f"auv_torchrl.sweep needs the 'sweep' extra (pip install 'auv-torchrl[sweep]'): {e}") from e

RECIPES = Path(__file__).resolve().parents[1] / "recipes"
_RANGE = re.compile(r"^(uniform|loguniform|int):([^:]+):([^:]+)$")


@dataclass
class Sweep:
    """One sweep: which recipe, which arguments take which values, which seeds, where it runs.

    Args:
        recipe: a recipe's name (``recipes/<name>.py``) or the path of a recipe script with an
            ``Args`` dataclass (fields ``seed`` and ``out``), ``parse_args`` and ``main(args) -> summary``.
        params: argument (field name) -> a list of values (a grid axis, or the choices of a random
            search) or, with ``samples``, a range ``"uniform:lo:hi"``, ``"loguniform:lo:hi"``,
            ``"int:lo:hi"`` (inclusive).
        seeds: each configuration runs once per seed (the recipe's ``--seed``).
        samples: 0 for the full grid; N for a random search of N configurations.
        recipe_args: the recipe's fixed command-line arguments (``["--quick"]``).
        out: output folder.
        num_cpus: CPUs of the local Ray instance (ignored with ``address``).
        cpus_per_trial: Ray CPUs per trial (torch threads in the trial).
        address: a Ray cluster's address; None starts a local instance.
        higher_is_better: the recipe's metric direction (returns: True; steps to the goal: False).
        search_seed: seeds the random search and the bootstrap.
        reps: bootstrap replications.
        resume: reuse the trials whose folder already holds a summary.json and curves.npz.
    """

    recipe: str
    params: dict[str, Any]
    seeds: list[int] = field(default_factory=lambda: [0])
    samples: int = 0
    recipe_args: list[str] = field(default_factory=list)
    out: str = "results/sweep"
    num_cpus: int = 2
    cpus_per_trial: int = 1
    address: str | None = None
    higher_is_better: bool = True
    search_seed: int = 0
    reps: int = 2000
    resume: bool = False


def resolve_recipe(recipe: str) -> Path:
    """The recipe script: a path, or a name looked up in ``./recipes`` and the source tree's ``recipes/``."""
    p = Path(recipe)
    candidates = [p] if p.suffix == ".py" else [Path.cwd() / "recipes" / f"{recipe}.py", RECIPES / f"{recipe}.py"]
    for c in candidates:
        if c.is_file():
            return c.resolve()
    raise ValueError(f"recipe: no script {recipe!r} (looked for {', '.join(map(str, candidates))})")


_MODULES: dict[str, Any] = {}


def load_recipe(path: str | Path):
    """Import a recipe script as a module (once per process; recipes/ is a folder of scripts)."""
    path = Path(path).resolve()
    if str(path) not in _MODULES:
        name = f"_auv_recipe_{path.stem}_{len(_MODULES)}"
        spec = importlib.util.spec_from_file_location(name, path)
        mod = importlib.util.module_from_spec(spec)
        sys.modules[name] = mod  # dataclasses look their module up while the class is built
        spec.loader.exec_module(mod)
        for attr in ("Args", "main", "parse_args"):
            if not hasattr(mod, attr):
                raise ValueError(f"recipe: {path.name} has no {attr!r} (not a recipe script)")
        _MODULES[str(path)] = mod
    return _MODULES[str(path)]


def _flag(name: str) -> str:
    return "--" + name.replace("_", "-")


def _value_argv(name: str, value, kinds: dict) -> list[str]:
    if kinds[name] is bool:
        return [_flag(name) if value else "--no-" + name.replace("_", "-")]
    return [_flag(name), str(value)]


def configurations(sweep: Sweep, kinds: dict[str, type]) -> list[dict[str, Any]]:
    """The configurations to run: the grid's product, or ``samples`` random draws (seeded)."""
    if not sweep.params:
        raise ValueError("params: give at least one argument to sweep")
    bad = sorted(set(sweep.params) - set(kinds))
    if bad:
        raise ValueError(f"params: the recipe has no arguments {bad} (it has {sorted(kinds)})")
    for reserved in ("seed", "out"):
        if reserved in sweep.params:
            raise ValueError(f"params: {reserved!r} is set by the sweep (use seeds= / out=)")
    if sweep.samples < 0:
        raise ValueError(f"samples: must be >= 0, got {sweep.samples}")
    names = list(sweep.params)
    if sweep.samples == 0:
        axes = []
        for n in names:
            v = sweep.params[n]
            if isinstance(v, str) and _RANGE.match(v):
                raise ValueError(f"params: {n}={v!r} is a range; a grid needs a list of values (or samples > 0)")
            values = list(v) if isinstance(v, (list, tuple)) else [v]
            if not values:
                raise ValueError(f"params: {n} has no values")
            axes.append(values)
        return [dict(zip(names, combo)) for combo in itertools.product(*axes)]
    rng = np.random.default_rng(sweep.search_seed)
    configs = []
    for _ in range(sweep.samples):
        c = {}
        for n in names:
            v = sweep.params[n]
            m = _RANGE.match(v) if isinstance(v, str) else None
            if m is None:
                values = list(v) if isinstance(v, (list, tuple)) else [v]
                c[n] = values[int(rng.integers(len(values)))]
                continue
            kind, lo, hi = m.group(1), float(m.group(2)), float(m.group(3))
            if not lo < hi or (kind == "loguniform" and lo <= 0):
                raise ValueError(f"params: {n}={v!r} needs lo < hi (and lo > 0 for loguniform)")
            c[n] = (
                float(rng.uniform(lo, hi))
                if kind == "uniform"
                else float(math.exp(rng.uniform(math.log(lo), math.log(hi))))
                if kind == "loguniform"
                else int(rng.integers(int(lo), int(hi) + 1))
            )
        configs.append(c)
    return configs


def _label(config: dict) -> str:
    return " ".join(f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}" for k, v in config.items())


def _trial_id(i: int, config: dict, seed: int) -> str:
    safe = re.sub(
        r"[^A-Za-z0-9._=-]+",
        "_",
        "_".join(f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}" for k, v in config.items()),
    )
    return f"{i:03d}_{safe}_seed={seed}"[:120]


def _finals(out: Path, summary: dict) -> dict[str, list[float]]:
    """Each algorithm's per-run final levels, from the trial's curves.npz (``stats.final_levels``)."""
    with np.load(out / "curves.npz") as curves:
        return {a: final_levels(curves[a]).tolist() for a in summary["results"] if a in curves.files}


def run_trial(recipe_path: str, argv: list[str], threads: int) -> dict:
    """One trial, in the calling process: ``main(parse_args(Args, argv))``; its summary, each
    algorithm's per-run final levels and the wall time."""
    import torch

    torch.set_num_threads(threads)
    mod = load_recipe(recipe_path)
    args = mod.parse_args(mod.Args, argv)
    t0 = time.perf_counter()
    summary = mod.main(args)
    return {"summary": summary, "finals": _finals(Path(args.out), summary), "wall_s": time.perf_counter() - t0}


_remote_trial = ray.remote(run_trial)


def _kinds(mod) -> dict[str, type]:
    hints = {f.name: f.type for f in dataclasses.fields(mod.Args)}
    return {k: eval(t, vars(mod)) if isinstance(t, str) else t for k, t in hints.items()}


def plan(sweep: Sweep) -> tuple[Path, list[dict]]:
    """The recipe and the trials (id, config, seed, argv), each argv checked by the recipe's own CLI."""
    path = resolve_recipe(sweep.recipe)
    mod = load_recipe(path)
    kinds = _kinds(mod)
    for need in ("seed", "out"):
        if need not in kinds:
            raise ValueError(f"recipe: {path.name}'s Args has no {need!r} field")
    quick = getattr(mod, "QUICK", {})
    if "--quick" in sweep.recipe_args and "apply_preset(" not in inspect.getsource(mod.main):
        clash = sorted(set(sweep.params) & set(quick))
        if clash:
            raise ValueError(
                f"params: {clash} are set by {path.name}'s --quick preset, which overrides them "
                f"(its main does not use training.cli.apply_preset)"
            )
    if not sweep.seeds:
        raise ValueError("seeds: give at least one seed")
    if "jobs" in kinds and ("jobs" in sweep.params or any(a.split("=")[0] == "--jobs" for a in sweep.recipe_args)):
        # the trials fill the CPUs side by side, and a recipe loaded by path in a Ray worker cannot spawn learner
        # processes that import its builders (training.parallel): each trial steps its learners in turn
        raise ValueError("jobs: a sweep's trials step their learners one after another (--jobs 1); do not set it")
    out = Path(sweep.out)
    trials = []
    for i, config in enumerate(configurations(sweep, kinds)):
        for seed in sweep.seeds:
            tid = _trial_id(i, config, seed)
            values = itertools.chain.from_iterable(_value_argv(k, v, kinds) for k, v in config.items())
            argv = [*sweep.recipe_args, *values, "--seed", str(seed), "--out", str((out / "trials" / tid).resolve())]
            if "progress" in kinds:
                argv.append("--no-progress")
            if "jobs" in kinds:  # (checked above: neither a param nor a recipe argument)
                argv += ["--jobs", "1"]
            try:
                with _quiet_argparse():
                    mod.parse_args(mod.Args, argv)
            except SystemExit:
                raise ValueError(f"params: the recipe's CLI rejects {' '.join(argv)}") from None
            trials.append({"id": tid, "config_index": i, "config": config, "seed": int(seed), "argv": argv})
    return path, trials


class _quiet_argparse:
    def __enter__(self):
        self._err, sys.stderr = sys.stderr, _io.StringIO()

    def __exit__(self, *exc):
        sys.stderr = self._err


def _start_ray(sweep: Sweep, recipe: Path) -> bool:
    """Connect to ``address`` or start a small local instance; True when this call started it."""
    env = {"env_vars": {"OMP_NUM_THREADS": str(sweep.cpus_per_trial), "MKL_NUM_THREADS": str(sweep.cpus_per_trial)}}
    if ray.is_initialized():
        return False
    if sweep.address is not None:
        ray.init(
            address=sweep.address,
            logging_level=logging.WARNING,
            runtime_env={**env, "working_dir": str(recipe.parent), "excludes": ["__pycache__"]},
        )
    else:
        if sweep.num_cpus < sweep.cpus_per_trial:
            raise ValueError(f"num_cpus: {sweep.num_cpus} < cpus_per_trial {sweep.cpus_per_trial}")
        ray.init(
            num_cpus=sweep.num_cpus,
            include_dashboard=False,
            logging_level=logging.WARNING,
            log_to_driver=False,
            object_store_memory=100 * 2**20,
            runtime_env=env,
            _temp_dir=tempfile.mkdtemp(prefix="ray_", dir="/tmp"),
        )
    return True


def _done(path: Path) -> dict | None:
    if (path / "summary.json").is_file() and (path / "curves.npz").is_file():
        summary = json.loads((path / "summary.json").read_text())
        return {"summary": summary, "finals": _finals(path, summary), "wall_s": float("nan")}
    return None


def execute(sweep: Sweep, recipe: Path, trials: list[dict], log=print) -> list[dict]:
    """Run the trials on Ray (each a recipe run); each trial dict gains ``result`` or ``error``."""
    todo = []
    for t in trials:
        found = _done(Path(t["argv"][t["argv"].index("--out") + 1])) if sweep.resume else None
        if found is not None:
            t["result"] = found
        else:
            todo.append(t)
    if not todo:
        return trials
    started = _start_ray(sweep, recipe)
    try:
        where = recipe.name if sweep.address is not None else str(recipe)  # the cluster's copy in working_dir
        task = _remote_trial.options(num_cpus=sweep.cpus_per_trial, max_retries=0)
        pending = {task.remote(where, t["argv"], sweep.cpus_per_trial): t for t in todo}
        n = len(pending)
        while pending:
            ready, _ = ray.wait(list(pending), num_returns=1)
            t = pending.pop(ready[0])
            try:
                t["result"] = ray.get(ready[0])
                log(f"[{n - len(pending)}/{n}] {t['id']}: done in {t['result']['wall_s']:.0f} s")
            except ray.exceptions.RayError as e:
                t["error"] = str(e).strip().splitlines()[-1]
                log(f"[{n - len(pending)}/{n}] {t['id']}: FAILED: {t['error']}")
    finally:
        if started:
            ray.shutdown()
    return trials


def trial_rows(trials: list[dict], names: list[str]) -> list[dict]:
    """One row per trial and algorithm: its values, seed and the recipe's summary numbers."""
    rows = []
    for t in trials:
        base = {"trial": t["id"], **{n: t["config"][n] for n in names}, "seed": t["seed"]}
        if "result" not in t:
            rows.append({**base, "algorithm": "", "status": f"failed: {t.get('error', 'not run')}"})
            continue
        for algo, r in t["result"]["summary"]["results"].items():
            rows.append(
                {
                    **base,
                    "algorithm": algo,
                    "status": "ok",
                    "metric": r["metric"],
                    "runs": len(t["result"]["finals"][algo]),
                    "final_mean": r["final_mean"],
                    "final_ci95": r["final_ci95"],
                    "episodes_to_converge": r["episodes_to_converge"],
                    "wall_s": round(t["result"]["wall_s"], 1),
                }
            )
    return rows


def score_table(trials: list[dict]) -> dict[tuple[int, str], np.ndarray]:
    """``(config index, algorithm) -> scores [runs of all seeds, 1 task]`` (rliable's layout)."""
    scores: dict[tuple[int, str], list[float]] = {}
    for t in trials:
        for algo, finals in t.get("result", {}).get("finals", {}).items():
            scores.setdefault((t["config_index"], algo), []).extend(finals)
    return {k: np.asarray(v, dtype=np.float64)[:, None] for k, v in scores.items()}


def interval_estimates(scores: dict, func, reps: int = 2000, seed: int = 0, size: float = 0.95) -> tuple[dict, dict]:
    """``func(scores)`` and its ``size`` percentile stratified-bootstrap interval ``[2, ...]`` per key:
    rliable's ``get_interval_estimates`` one key at a time, reproducibly. rliable resamples from numpy's
    global generator (its ``random_state`` does not reach the draws), so that generator is seeded with
    ``seed`` before each key (equal scores, equal intervals) and restored afterwards."""
    state = np.random.get_state()  # noqa: NPY002 - rliable draws from the legacy global generator
    points, cis = {}, {}
    try:
        for k, v in scores.items():
            np.random.seed(seed)  # noqa: NPY002
            p, ci = rly.get_interval_estimates({"k": v}, func, reps=reps, confidence_interval_size=size)
            points[k], cis[k] = p["k"], ci["k"]
    finally:
        np.random.set_state(state)  # noqa: NPY002
    return points, cis


def aggregate(
    scores: dict, higher_is_better: bool = True, reps: int = 2000, seed: int = 0, taus: np.ndarray | None = None
) -> dict:
    """rliable's IQM and mean with 95% stratified-bootstrap intervals per key (``scores[key]`` is
    ``[runs, tasks]``), and performance profiles (score distributions: the fraction of runs scoring
    better than tau, above it or below it when lower is better) with their intervals, on
    ``taus`` (default 101 points over the scores' range)."""
    if not scores:
        raise ValueError("scores: no finished trial to aggregate")
    keys = list(scores)
    point, interval = interval_estimates(
        scores, lambda x: np.array([rly_metrics.aggregate_iqm(x), rly_metrics.aggregate_mean(x)]), reps, seed
    )
    allv = np.concatenate([s.ravel() for s in scores.values()])
    taus = np.linspace(allv.min(), allv.max(), 101) if taus is None else np.asarray(taus, dtype=np.float64)
    sign = 1.0 if higher_is_better else -1.0

    def profile(x):  # rliable's score_distributions (fraction of scores > tau), all taus at once
        return (sign * x[..., None] > sign * taus).mean(axis=tuple(range(x.ndim)))

    prof, prof_ci = interval_estimates(scores, profile, reps, seed)
    return {
        "keys": keys,
        "taus": taus,
        "iqm": {k: float(point[k][0]) for k in keys},
        "iqm_ci": {k: (float(interval[k][0, 0]), float(interval[k][1, 0])) for k in keys},
        "mean": {k: float(point[k][1]) for k in keys},
        "mean_ci": {k: (float(interval[k][0, 1]), float(interval[k][1, 1])) for k in keys},
        "median": {k: float(np.median(scores[k])) for k in keys},
        "runs": {k: int(scores[k].shape[0]) for k in keys},
        "profile": prof,
        "profile_ci": prof_ci,
    }


def aggregate_rows(agg: dict, configs: dict[int, dict], trials: list[dict]) -> list[dict]:
    rows = []
    for k in agg["keys"]:
        i, algo = k
        seeds = sorted({t["seed"] for t in trials if t["config_index"] == i and "result" in t})
        rows.append(
            {
                "config": _label(configs[i]),
                **configs[i],
                "algorithm": algo,
                "seeds": len(seeds),
                "runs": agg["runs"][k],
                "iqm": agg["iqm"][k],
                "iqm_ci_low": agg["iqm_ci"][k][0],
                "iqm_ci_high": agg["iqm_ci"][k][1],
                "mean": agg["mean"][k],
                "mean_ci_low": agg["mean_ci"][k][0],
                "mean_ci_high": agg["mean_ci"][k][1],
                "median": agg["median"][k],
            }
        )
    return rows


def _csv(rows: list[dict]) -> str:
    cols = list(dict.fromkeys(c for r in rows for c in r))
    buf = _io.StringIO()
    w = csv.DictWriter(buf, cols, lineterminator="\n")
    w.writeheader()
    w.writerows(rows)
    return buf.getvalue()


def _fmt(v) -> str:
    return f"{v:.4g}" if isinstance(v, float) else str(v)


def _markdown(rows: list[dict]) -> list[str]:
    cols = list(dict.fromkeys(c for r in rows for c in r))
    return ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)] + [
        "| " + " | ".join(_fmt(r.get(c, "")) for c in cols) + " |" for r in rows
    ]


def plot_sweep(path: Path, agg: dict, configs: dict[int, dict], higher_is_better: bool, metric: str):
    """IQM with its 95% interval per configuration and algorithm, and the performance profiles."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    keys = agg["keys"]
    labels = [f"{algo} | {_label(configs[i])}" for i, algo in keys]
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(12.0, max(3.5, 0.45 * len(keys) + 1.5)))
    try:
        y = np.arange(len(keys))[::-1]
        iqm = np.array([agg["iqm"][k] for k in keys])
        ci = np.array([agg["iqm_ci"][k] for k in keys])
        a1.errorbar(iqm, y, xerr=[iqm - ci[:, 0], ci[:, 1] - iqm], fmt="o", capsize=3)
        a1.set_yticks(y, labels, fontsize=7)
        a1.set_xlabel(f"IQM of final {metric} (95% bootstrap CI)")
        a1.grid(alpha=0.3)
        for k, label in zip(keys, labels):
            (line,) = a2.plot(agg["taus"], agg["profile"][k], lw=1.2, label=label)
            lo, hi = agg["profile_ci"][k]
            a2.fill_between(agg["taus"], lo, hi, color=line.get_color(), alpha=0.15, lw=0)
        a2.set_xlabel(f"final {metric} (tau)")
        a2.set_ylabel(f"fraction of runs with score {'>' if higher_is_better else '<'} tau")
        a2.grid(alpha=0.3)
        a2.legend(fontsize=6)
        fig.tight_layout()
        return io.save_figure(path, fig, dpi=110)
    finally:
        plt.close(fig)


def run_sweep(sweep: Sweep, log=print) -> dict:
    """Plan, run on Ray, aggregate and write the tables and figure; returns the ``sweep.json`` dict."""
    recipe, trials = plan(sweep)
    names = list(sweep.params)
    log(
        f"sweep: {len(trials)} trials of {recipe.name} ({len({t['config_index'] for t in trials})} configurations "
        f"x {len(sweep.seeds)} seeds)"
    )
    execute(sweep, recipe, trials, log)
    out = Path(sweep.out)
    configs = {t["config_index"]: t["config"] for t in trials}
    rows = trial_rows(trials, names)
    scores = score_table(trials)
    agg = aggregate(scores, sweep.higher_is_better, sweep.reps, sweep.search_seed) if scores else None
    agg_rows = aggregate_rows(agg, configs, trials) if agg else []
    metric = next((r["metric"] for r in rows if r["status"] == "ok"), "metric")
    io.write_text(out / "trials.csv", _csv(rows))
    io.write_text(out / "aggregates.csv", _csv(agg_rows) if agg_rows else "")
    figure = plot_sweep(out / "sweep.png", agg, configs, sweep.higher_is_better, metric) if agg else None
    failed = [t["id"] for t in trials if "result" not in t]
    md = [
        f"# Sweep of {recipe.name}",
        "",
        f"{len(trials)} trials: {len(configs)} configurations x seeds {sweep.seeds}; recipe arguments "
        f"`{' '.join(sweep.recipe_args) or '(defaults)'}`; {'random search' if sweep.samples else 'grid'} over "
        f"{', '.join(names)}. Metric: {metric} ({'higher' if sweep.higher_is_better else 'lower'} is better).",
        "",
        "## Aggregates across seeds (rliable)",
        "",
        "Scores: every independent run's final level (its mean over the last 10% of episodes), pooled over the "
        f"seeds. IQM: the 25% trimmed mean; intervals: 95% stratified bootstrap ({sweep.reps} replications).",
        "",
    ]
    md += _markdown(agg_rows) if agg_rows else ["(no finished trial)"]
    md += ["", "## Trials", ""] + _markdown(rows)
    if failed:
        md += ["", f"**{len(failed)} trial(s) failed**: " + ", ".join(failed)]
    md += ["", "![sweep](sweep.png)" if figure else "", ""]
    io.write_text(out / "sweep.md", "\n".join(md))
    result = {
        "recipe": recipe.name,
        "params": {k: list(v) if isinstance(v, tuple) else v for k, v in sweep.params.items()},
        "seeds": list(sweep.seeds),
        "samples": sweep.samples,
        "recipe_args": list(sweep.recipe_args),
        "higher_is_better": sweep.higher_is_better,
        "trials": rows,
        "aggregates": agg_rows,
        "failed": failed,
    }
    io.write_json(out / "sweep.json", result)
    best = (max if sweep.higher_is_better else min)(agg_rows, key=lambda r: r["iqm"]) if agg_rows else None
    log(
        f"sweep: {len(trials) - len(failed)}/{len(trials)} trials done -> {out / 'sweep.md'}"
        + (f"; best IQM {best['iqm']:.4g} ({best['algorithm']}, {best['config']})" if best else "")
    )
    return result


def _parse_value(text: str):
    for cast in (int, float):
        try:
            return cast(text)
        except ValueError:
            pass
    return {"true": True, "false": False}.get(text.lower(), text)


def parse_sweep_args(argv: list[str] | None = None) -> Sweep:
    """The sweep's command line: ``RECIPE --param NAME=SPEC ... [options] -- RECIPE ARGS``."""
    argv = list(sys.argv[1:] if argv is None else argv)
    recipe_args = argv[argv.index("--") + 1 :] if "--" in argv else []
    argv = argv[: argv.index("--")] if "--" in argv else argv
    p = argparse.ArgumentParser(
        description=__doc__.splitlines()[0],
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
        epilog="Arguments after -- go to every trial of the recipe (e.g. -- --quick).",
    )
    p.add_argument("recipe", help="a recipe's name (recipes/NAME.py) or a recipe script's path")
    p.add_argument(
        "--param",
        action="append",
        default=[],
        metavar="NAME=SPEC",
        help="an argument to sweep: NAME=v1,v2,... (grid axis / random choices) or, with --samples, "
        "NAME=uniform:lo:hi | loguniform:lo:hi | int:lo:hi",
    )
    p.add_argument("--seeds", default="0", help="comma-separated seeds, each configuration runs once per seed")
    p.add_argument("--samples", type=int, default=0, help="0: the full grid; N: N random configurations")
    p.add_argument("--out", default="results/sweep", help="output folder")
    p.add_argument("--num-cpus", type=int, default=2, help="CPUs of the local Ray instance")
    p.add_argument("--cpus-per-trial", type=int, default=1, help="Ray CPUs (and torch threads) per trial")
    p.add_argument(
        "--address",
        default=None,
        help="a Ray cluster's address ('auto', 'ray://host:10001'); default: a local instance started here",
    )
    p.add_argument("--lower-is-better", action="store_true", help="the metric is a cost (steps to the goal)")
    p.add_argument("--search-seed", type=int, default=0, help="seed of the random search and of the bootstrap")
    p.add_argument("--reps", type=int, default=2000, help="bootstrap replications")
    p.add_argument("--resume", action="store_true", help="reuse finished trials in OUT/trials")
    a = p.parse_args(argv)
    params = {}
    for spec in a.param:
        name, sep, values = spec.partition("=")
        if not sep or not name or not values:
            p.error(f"--param: expected NAME=SPEC, got {spec!r}")
        is_range = _RANGE.match(values) is not None
        params[name.strip().replace("-", "_")] = values if is_range else [_parse_value(v) for v in values.split(",")]
    return Sweep(
        recipe=a.recipe,
        params=params,
        seeds=[int(s) for s in a.seeds.split(",")],
        samples=a.samples,
        recipe_args=recipe_args,
        out=a.out,
        num_cpus=a.num_cpus,
        cpus_per_trial=a.cpus_per_trial,
        address=a.address,
        higher_is_better=not a.lower_is_better,
        search_seed=a.search_seed,
        reps=a.reps,
        resume=a.resume,
    )


def main(argv: list[str] | None = None) -> dict:
    result = run_sweep(parse_sweep_args(argv))
    if result["failed"]:
        raise SystemExit(1)
    return result


if __name__ == "__main__":
    main()
