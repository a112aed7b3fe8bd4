"""Thesis 6.1: value function (tabular Q-learning) versus policy gradient (GPOMDP) on mountain car.

    python recipes/mountain_car.py --out results/mountain_car            # full presets
    python recipes/mountain_car.py --preset thesis --out results/mountain_car_thesis   # the thesis's settings
    python recipes/mountain_car.py --quick --out /tmp/mc                 # under a minute

``--preset library`` (the default) runs GPOMDP as the variant below (``LIBRARY``: ``--baseline -1
--scaled-inputs --alpha 0.01``); QL is the thesis's in both presets. ``--preset thesis`` is the thesis's
settings; explicit flags override either preset's values.

Metric: steps to the goal per episode (200 when the cap is hit; lower is better). Figures like
28 (QL), 30 (GPOMDP) and both on one log-episode axis, with the random, forward and near-optimal
(value-iteration) levels of ``auv_torchrl.envs.references``.

QL needs ~1e7 episodes in the thesis, out of reach for 100 runs here: its full preset runs fewer
runs, each with many envs feeding its one table (a run's episodes are numbered in the order they
start), for the thesis's 1e7 episodes per run (``--ql-episodes 5000000`` runs half of it; README gives both
levels). ``report.md`` states exactly what ran.

GPOMDP at the thesis's settings does not learn here: with r = -1 on almost every step and no baseline,
alpha r z is a zero-mean random walk of ~alpha / (1 - lambda) = 5 logit units per action, which
saturates the softmax within ~100 episodes and freezes each run at a random deterministic policy
(106-178 steps per run after 5e4 episodes, seed 0). A variant learns (the library preset):

    python recipes/mountain_car.py --algos gpomdp --baseline -1 --scaled-inputs --alpha 0.01 \\
        --out results/mountain_car_variant

54.6 +- 0.7 steps after 5e4 episodes (56.5 +- 1.0 after 1e4; 100 runs, seed 0; the thesis: ~53 after
~6e4); either option alone stays above 110 after 3000 episodes.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import torch

from auv_torchrl.envs import references
from auv_torchrl.envs.mountain_car import P_MAX, P_MIN, V_MAX, V_MIN, MountainCarEnv
from auv_torchrl.modules import ANN, PolicyActor, SoftmaxHead
from auv_torchrl.objectives import GPOMDPLoss
from auv_torchrl.training.cli import apply_preset, parse_args, runner_options, select_preset
from auv_torchrl.training.parallel import run_learners
from auv_torchrl.training.plots import plot_learning_curves
from auv_torchrl.training.report import AlgoResult, is_full_run, write_results
from auv_torchrl.training.runner import BatchedRunner, Learner, init_streams
from auv_torchrl.training.stats import summarize
from auv_torchrl.value import QLearning, QLearningActor, QLearningLoss


@dataclass
class Args:
    """Mountain car (6.1): tabular QL vs GPOMDP with the 2-10-3 softmax ANN."""

    runs: int = 100
    """independent GPOMDP runs (the thesis's 100), one batch"""
    episodes: int = 50_000
    """GPOMDP episodes per run (the thesis converges after ~6e4)"""
    seed: int = 0
    """experiment seed: run r's streams come from (seed, r)"""
    out: str = "results/mountain_car"
    """output folder: summary.json, curves.npz, report.md, PNG figures, checkpoints/"""
    quick: bool = False
    """tiny preset (a few runs, a few hundred episodes) that ends in under a minute"""
    resume: bool = False
    """continue from the checkpoints in OUT/checkpoints (bit-identical to an uninterrupted run)"""
    preset: str = "library"
    """"library": GPOMDP with the changes in LIBRARY (baseline -1, scaled inputs, alpha 0.01; QL unchanged);
    "thesis": the thesis's settings (the field defaults). Explicit flags override"""
    lmbda: float = 0.98
    """GPOMDP eligibility decay (6.1.3)"""
    alpha: float = 0.1
    """GPOMDP learning rate (6.1.3)"""
    baseline: float = 0.0
    """GPOMDP reward baseline b: steps theta += alpha (r_{t+1} - b) z (2.6.2). 0 is the thesis's update,
    whose noise at alpha 0.1 freezes every run at a random deterministic policy within ~100 episodes;
    -1 (the per-step reward: 0 per step, +2 at the goal) removes that noise (with --scaled-inputs and
    alpha 0.01 it learns: see the module docstring)"""
    scaled_inputs: bool = False
    """GPOMDP's ANN sees (p, v) mapped affinely onto [-1, 1]^2 (the thesis feeds the raw state, whose v
    spans only +-0.07, so v's weights get ~20x smaller gradients than p's)"""
    hidden: int = 10
    """ANN hidden tanh units (2-10-3, 50 weights, no biases; fig. 29)"""
    ql_runs: int = 10
    """independent QL runs (fewer than the thesis's 100 to fit ~15 minutes)"""
    ql_envs: int = 1000
    """envs feeding each QL run's table"""
    ql_episodes: int = 10_000_000
    """QL episodes per run, summed over its envs (the thesis's ~1e7; at 5e6 the epsilon-greedy level is already
    1e7's, the greedy one within its interval, README)"""
    ql_epsilon: float = 0.3
    """QL exploration rate (6.1.2)"""
    ql_gamma: float = 0.95
    """QL discount (6.1.2)"""
    ql_alpha: float = 0.5
    """QL learning rate (6.1.2)"""
    reference_starts: int = 100_000
    """Monte-Carlo starts per reference level"""
    vi_grid: int = 301
    """value-iteration grid (nodes per axis) of the near-optimal reference"""
    compile: bool = True
    """torch.compile the batched transition (faster at full scale; off in --quick)"""
    greedy_episodes: int = 1000
    """episodes per QL run of the learned table's greedy policy (no exploration), for the report"""
    checkpoint_every: int = 100_000
    """batched steps between checkpoints"""
    progress: bool = True
    """tqdm progress bars"""
    jobs: int = 0
    """processes stepping the independent learners side by side, one torch thread each (parallel.run_learners); 0:
    the machine's cores, capped by the learners; 1: one after another in this process"""
    algos: str = "gpomdp,qlearning"
    """algorithms to run (comma-separated); run them in separate processes with the same --out,
    then once more with all of them and --resume to write the joint report from the checkpoints"""


QUICK = dict(
    runs=4,
    episodes=100,
    ql_runs=2,
    ql_envs=20,
    ql_episodes=1000,
    greedy_episodes=50,
    reference_starts=4000,
    vi_grid=101,
    compile=False,
    jobs=1,  # jobs=1: a quick learner steps for seconds, less than a worker's start-up (a fresh interpreter's imports)
)
LIBRARY = dict(baseline=-1.0, scaled_inputs=True, alpha=0.01)  # --preset library: the variant that learns
PRESETS = {"thesis": {}, "library": LIBRARY}
RECORDS = Path(__file__).resolve().parent / "records"  # each preset's last full run (report.record_path)
EVIDENCE = (  # the one-line evidence for the LIBRARY changes (100 runs, seed 0; see the module docstring)
    "at the thesis's settings every run freezes at a random deterministic policy (106-178 steps per run after 5e4 "
    "episodes); with all three 54.6 +- 0.7 steps after 5e4 episodes (thesis ~53 after ~6e4); the baseline or the "
    "scaled inputs alone stay above 110 steps after 3000 episodes"
)
THESIS = {"gpomdp": (53.0, 6e4), "qlearning": (50.0, 1e7)}  # SPEC 6: final steps, episodes to reach them


GPOMDP_FUSE = 256
"""GPOMDP's batched steps per compiled call (one while_loop)."""
QL_FUSE = 128
"""QL's batched steps per compiled call (one while_loop): ~1.15x over fuse 1, the same tables."""


LEARNERS = ("gpomdp", "qlearning")


def make_env(args: Args, name: str) -> MountainCarEnv:
    """Learner ``name``'s env: mountain car with the 200-step cap (SPEC 2.1); GPOMDP's ANN sees the state scaled onto
    [-1, 1]^2 with ``args.scaled_inputs``, QL's grid the raw state."""
    if name not in LEARNERS:
        raise ValueError(f"name: must be one of {LEARNERS}, got {name!r}")
    scaled = name == "gpomdp" and args.scaled_inputs
    return MountainCarEnv(max_steps=200, observation="scaled" if scaled else "raw")


def learner(args: Args, name: str, env: MountainCarEnv | None = None) -> Learner:
    """Learner ``name`` at ``args``' settings, stepped by SGD(alpha): "gpomdp", GPOMDP (Algorithm 4, online) with the
    2-10-3 softmax ANN, random initial weights per run, a TorchRL loss (reward baseline b optional, 2.6.1), or
    "qlearning", tabular QL (Algorithm 2), 180 x 150 grid, random initial table per run, SGD(alpha) on its sparse
    gradient (``env``: not needed, taken for the recipes' common builder shape)."""
    if name == "gpomdp":
        actor = PolicyActor(
            SoftmaxHead(ANN(2, args.hidden, 3, batch_shape=(args.runs,), streams=init_streams(args.runs, args.seed)))
        )
        loss = GPOMDPLoss(actor, lmbda=args.lmbda, baseline=args.baseline)
        return Learner(actor, loss, torch.optim.SGD(actor.parameters(), lr=args.alpha))
    if name == "qlearning":
        ql = QLearning(
            (180, 150),
            (P_MIN, V_MIN),
            (P_MAX, V_MAX),
            3,
            args.ql_epsilon,
            args.ql_gamma,
            args.ql_alpha,
            batch_shape=(args.ql_runs,),
            streams=init_streams(args.ql_runs, args.seed),
        )
        return Learner(QLearningActor(ql), QLearningLoss(ql), torch.optim.SGD([ql.table], lr=ql.alpha))
    raise ValueError(f"name: must be one of {LEARNERS}, got {name!r}")


def make_runner(args: Args, name: str, env: MountainCarEnv, **options) -> BatchedRunner:
    """The batched runner of learner ``name`` on ``env`` (``make_env(args, name)``'s observation) as the recipe steps
    it: GPOMDP's ``args.runs`` runs, QL's ``args.ql_runs`` runs with ``args.ql_envs`` envs feeding each run's table;
    ``options`` override the runner's arguments (``fuse=None``: ``GPOMDP_FUSE`` / ``QL_FUSE``)."""
    model = learner(args, name, env)
    want = make_env(args, name).observation_mode
    if env.observation_mode != want:
        raise ValueError(
            f"env: {name} at these args observes the {want} state, got an env observing {env.observation_mode!r}"
        )
    if name == "gpomdp":
        kw, fuse = dict(runs=args.runs, episodes=args.episodes), GPOMDP_FUSE
    else:
        kw, fuse = dict(runs=args.ql_runs, envs=args.ql_envs, episodes=args.ql_episodes, block=128), QL_FUSE
    kw |= dict(seed=args.seed, metrics="steps", compile=args.compile)
    return BatchedRunner(env, model, **runner_options(kw, options, fuse))


def main(args: Args) -> dict:
    args = select_preset(apply_preset(args, QUICK), PRESETS)
    out = Path(args.out)
    env = make_env(args, "qlearning")  # the raw state: the references' and the greedy tables' env

    # reference levels (SPEC 2.1), same env and start law
    vi_grid = args.vi_grid
    refs = {
        "random": references.mountain_car_random_steps(args.reference_starts, args.seed).mean,
        "forward": references.mountain_car_forward_steps(args.reference_starts, args.seed).mean,
        f"near-optimal (value iteration {vi_grid}x{vi_grid})": references.mountain_car_optimal_steps(
            args.reference_starts, args.seed, vi_grid
        ).mean,
    }

    notes = {
        "gpomdp": f"{args.runs} runs (thesis 100) x {args.episodes} episodes",
        "qlearning": f"{args.ql_runs} runs (thesis 100), {args.ql_episodes:g} episodes per run (thesis ~1e7), "
        f"{args.ql_envs} envs per run feeding one table",
    }
    algos = [a.strip() for a in args.algos.split(",")]
    unknown = set(algos) - set(THESIS)
    if unknown:
        raise ValueError(f"algos: unknown {sorted(unknown)}, expected some of {sorted(THESIS)}")
    results, runs = {}, {}
    local = "qlearning" if "qlearning" in algos else algos[0]  # QL: the longer
    done = run_learners(args, algos, make_runner, make_env, jobs=args.jobs, local=local)
    for name in algos:
        runner, res = done[name]
        if not res.finished:
            raise RuntimeError(f"{name}: stopped before every run had its episodes")
        runs[name] = runner
        if name == "qlearning":  # what the tables learned, without the epsilon-greedy exploration
            greedy = BatchedRunner(
                env,
                Learner(QLearningActor(runner.learners[0].actor.ql, greedy=True)),
                runs=args.ql_runs,
                envs=10,
                episodes=args.greedy_episodes,
                seed=args.seed + 1,
                metrics="steps",
            ).run()
            g = summarize(greedy.curves.numpy(), tail=args.greedy_episodes)
            notes[name] += (
                f"; the final tables' greedy policy (no exploration) needs {g.final_mean:.2f} +- "
                f"{g.final_ci95:.2f} steps ({args.greedy_episodes} episodes per run)"
            )
        results[name] = AlgoResult(
            res.curves.numpy(), "steps to goal", True, *THESIS[name], notes=notes[name], bounds=(0, env.max_steps)
        )

    sums = {k: r.summary for k, r in results.items()}
    figs = []
    if "qlearning" in sums:
        figs.append(
            plot_learning_curves(
                out / "fig28_qlearning.png",
                {"qlearning": sums["qlearning"]},
                references=refs,
                ylabel="steps to goal",
                logx=True,
                title="QL, mountain car (cf. fig. 28)",
            )
        )
    if "gpomdp" in sums:
        figs.append(
            plot_learning_curves(
                out / "fig30_gpomdp.png",
                {"gpomdp": sums["gpomdp"]},
                references=refs,
                ylabel="steps to goal",
                title="GPOMDP, mountain car (cf. fig. 30)",
            )
        )
    if len(sums) > 1:
        figs.append(
            plot_learning_curves(
                out / "compare_qlearning_gpomdp.png",
                sums,
                references=refs,
                ylabel="steps to goal",
                title="QL vs GPOMDP, mountain car (6.1.4)",
                logx=True,
            )
        )
    variant = (f", reward baseline b = {args.baseline:g} (thesis: none)" if args.baseline else "") + (
        ", inputs scaled to [-1, 1] (thesis: raw p, v)" if args.scaled_inputs else ""
    )
    ran = {
        "gpomdp": (
            f"GPOMDP (online Algorithm 4, lambda {args.lmbda}, alpha {args.alpha}{variant}, 2-{args.hidden}-3 "
            f"tanh ANN without biases, softmax eq. 6.3) for {args.runs} runs x {args.episodes} episodes"
        ),
        "qlearning": (
            f"QL (Algorithm 2, 180 x 150 grid, epsilon {args.ql_epsilon}, gamma {args.ql_gamma}, alpha "
            f"{args.ql_alpha}, U(0,1) initial table) for {args.ql_runs} runs x {args.ql_episodes} "
            f"episodes, {args.ql_envs} envs per run adding their updates to the run's table, a run's "
            f"episodes numbered in the order they start"
        ),
    }
    changes = [f"{k} = {v}" for k, v in LIBRARY.items() if getattr(args, k) == v]
    preset = f"Preset: {args.preset}" + ("" if changes else " (the thesis's settings)") + ". "
    if changes and "gpomdp" in runs:
        preset += f"GPOMDP's changes from the thesis's settings: {', '.join(changes)} (evidence: {EVIDENCE}). "
    what = (
        preset
        + "Ran: "
        + "; ".join(f"{ran[k]}, {r.wall_s:.0f} s, {r.step_count} batched steps" for k, r in runs.items())
        + f". Seed {args.seed}. Starts uniform over the state box, 200-step cap (SPEC 2.1)."
    )
    summary = write_results(
        out,
        recipe="mountain_car",
        seed=args.seed,
        results=results,
        references=refs,
        title="Mountain car (thesis 6.1): QL vs GPOMDP",
        what_was_run=what,
        optimum=("near-optimal", list(refs.values())[-1]),
        figures=[str(f) for f in figs],
        preset=args.preset,
        presets=tuple(PRESETS),
        records=RECORDS,  # the side-by-side rows of the presets' recorded full runs
        record=is_full_run(args),
    )
    return summary


if __name__ == "__main__":
    main(parse_args(Args))
