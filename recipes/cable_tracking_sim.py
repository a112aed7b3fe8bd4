"""Thesis 6.2: GPOMDP on the simulated Ictineu cable-tracking task, the 4-3-2 ANN against two
10 x 10-cell barycentric sub-policies.

    python recipes/cable_tracking_sim.py --out results/cable_tracking_sim   # full: 2 x 100 runs x 2000 episodes
    python recipes/cable_tracking_sim.py --preset thesis --out results/cable_tracking_sim_thesis
    python recipes/cable_tracking_sim.py --quick --out /tmp/cts             # about a minute

``--preset library`` (the default) is the thesis's GPOMDP with the changes in ``LIBRARY``, each from issue 10's
experiments (20 runs x 1000 episodes, one factor at a time, in the report's "what was run"): for both
approximators a per-run running-mean reward baseline (b0 = -1, rate 1e-3; eq. 2.24's r - b: with r = -1 on most
early steps alpha r z is otherwise a random walk) and exploration sigma^2 0.3; for the barycentric sub-policies
node values starting at 0 instead of U(-1, 1) (``init_bound``: a random field of saturating actions leaves some
runs stuck far from the cable) and 5 x 5 cells instead of 10 x 10 (``divisions``: the visited states crowd into
+-20% of each axis's bounds, and the transient from a start to the reward-0 zone, where the return is lost, is
crossed once per episode, so each of the 121 nodes of a 10-cell mesh learns from few visits; a coarser mesh
shares each visit among fewer, wider cells, 3.4.2). The ANN's settings are otherwise unchanged.
``--preset thesis`` is the thesis's settings; explicit flags override either preset's values.

Metric: the discrete reward per episode (6.2.1: 0 in the zone, -1 elsewhere in the image, -10 when
the cable is lost; 150-step episodes; higher is better). Figures like 34 (ANN), 37 (barycentric)
and 38 (both), with the levels of a hand-written proportional controller and of doing nothing on
the same start law. Both policies are Gaussian around their outputs: N(a | mu(s), sigma^2 I) with
the fixed sigma^2 of 6.4 (6.2 gives none); actions are clipped to [-1, 1] by the env.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import torch

from auv_torchrl.envs.cable_tracking import CableTrackingEnv
from auv_torchrl.envs.cable_tracking.references import mean_returns, proportional_action, zero_action
from auv_torchrl.modules import ANN, GaussianHead, PolicyActor
from auv_torchrl.objectives import GPOMDPLoss
from auv_torchrl.training.cable import barycentric_sub_policies
from auv_torchrl.training.cli import apply_preset, parse_args, runner_options, select_preset
from auv_torchrl.training.parallel import run_learners
from auv_torchrl.training.plots import plot_learning_curves
from auv_torchrl.training.report import AlgoResult, is_full_run, write_results
from auv_torchrl.training.runner import BatchedRunner, Learner, init_streams


@dataclass
class Args:
    """Cable tracking in simulation (6.2): GPOMDP with the 4-3-2 ANN vs barycentric sub-policies."""

    runs: int = 100
    """independent runs per approximator (the thesis's 100), one batch"""
    episodes: int = 2000
    """episodes per run (6.2.2)"""
    seed: int = 0
    """experiment seed: run r's streams come from (seed, r)"""
    out: str = "results/cable_tracking_sim"
    """output folder: summary.json, curves.npz, report.md, PNG figures, checkpoints/"""
    quick: bool = False
    """tiny preset (3 runs x 20 episodes, no compilation) for CI"""
    resume: bool = False
    """continue from the checkpoints in OUT/checkpoints"""
    lmbda: float = 0.98
    """GPOMDP eligibility decay (6.2.2, 6.2.3)"""
    alpha: float = 0.001
    """GPOMDP learning rate (6.2.2, 6.2.3)"""
    preset: str = "library"
    """"library": the thesis's GPOMDP with the changes in LIBRARY (running-mean baseline, sigma^2 0.3);
    "thesis": the thesis's settings (the field defaults). Explicit flags override"""
    baseline: float = 0.0
    """GPOMDP reward baseline b (theta += alpha (r - b) z, eq. 2.24); 0 with baseline_rate 0: none (the thesis)"""
    baseline_rate: float = 0.0
    """rate of the per-run running mean of r that b follows from its start value baseline; 0: b fixed"""
    sigma2: float = 0.1
    """exploration variance of the Gaussian policies (not given in 6.2; the value of 6.4.2)"""
    hidden: int = 3
    """ANN hidden tanh units (4-3-2, 18 weights, no biases; fig. 33)"""
    divisions: int = 10
    """barycentric cells per axis (10 x 10 cells, 121 nodes per sub-policy; 6.2.3); the library preset: 5 (36 nodes)"""
    init_bound: float = 1.0
    """barycentric node values start U(-b, b) ("randomly initialized", 6.2.3); 0: all zero (the library preset: a
    random field of saturating actions leaves some runs stuck far from the cable)"""
    reference_starts: int = 1000
    """episodes per reference level"""
    compile: bool = True
    """torch.compile the batched transition, with inductor's C++ wrapper (off in --quick)"""
    checkpoint_every: int = 20_000
    """batched steps between checkpoints"""
    progress: bool = True
    """tqdm progress bars"""
    jobs: int = 0
    """processes stepping the independent learners side by side, one torch thread each (parallel.run_learners); 0:
    the machine's cores, capped by the learners; 1: one after another in this process"""


# jobs=1: a quick learner steps for seconds, less than a worker's start-up (a fresh interpreter's imports)
QUICK = dict(runs=3, episodes=20, reference_starts=64, compile=False, jobs=1)
LIBRARY = dict(baseline=-1.0, baseline_rate=1e-3, sigma2=0.3, init_bound=0.0, divisions=5)  # issue 10, EVIDENCE
PRESETS = {"thesis": {}, "library": LIBRARY}
RECORDS = Path(__file__).resolve().parent / "records"  # each preset's last full run (report.record_path)
# the one-line evidence for the LIBRARY changes (issue 10, 20 runs x 1000 episodes, seed 0, last-50 mean)
EVIDENCE = (
    "ANN: thesis settings -42.5, running-mean baseline alone -22.4 (4 of 20 runs stuck at -49 .. -65), sigma^2 0.3 "
    "alone -31.3, both -10.6 (all 20 runs in -8.9 .. -12.5; the proportional controller -11.84); barycentric: "
    "-61.8, -32.7, both -17.8 (still rising at 1000 episodes); barycentric with both, 20 runs x 1000 episodes, mean "
    "of episodes 951-1000: node values U(-1, 1) -22.3 +- 14.6 (3 of 20 runs >= -13.6), U(0, 0) (a zero start, "
    "init_bound = 0) -14.2 +- 1.8 (9 of 20), alpha x2 / x3 / x5 -24.5 / -25.1 / -34.8, sigma^2 0.5 -26.8; with the "
    "zero start: alpha x2 / x3 -15.1 / -14.6, sigma^2 0.2 / 0.5 -17.3 / -16.3, baseline rate 1e-2 / 1e-4 -15.7 / "
    "-13.9 (10 cells -13.7, 11 of 20), 20 cells -18.6 (0 of 20), 10 cells over half the bounds -19.8 (0 of 20), "
    "5 cells over half the bounds -15.3 (8 of 20), 4 cells -11.8 (19 of 20), 5 cells -12.1 +- 0.9 (20 of 20) "
    "(experiments/issue10/cable_barycentric.py, README 6.2)"
)
THESIS = {"gpomdp_ann": (-12.0, 1e3), "gpomdp_barycentric": (-10.0, 1e3)}  # SPEC 6: final reward, episodes
FUSE = {"gpomdp_ann": 16, "gpomdp_barycentric": 16}
"""Batched steps per compiled call (``BatchedRunner(fuse=)``, a while_loop over one step's graph): the compiled
fuse=1 run's numbers (the barycentric learner's bit for bit, checked over several episode ends)."""


APPROXIMATORS = ("gpomdp_ann", "gpomdp_barycentric")


def make_env(args: Args, name: str | None = None) -> CableTrackingEnv:
    """The recipe's env, the same for both approximators: ``args.runs`` simulated Ictineu vehicles over the straight
    cable with the discrete reward of 6.2.1 (``name``: taken for the recipes' common builder shape)."""
    return CableTrackingEnv(batch_size=(args.runs,), reward="discrete")


def learner(args: Args, name: str, env: CableTrackingEnv | None = None) -> Learner:
    """Approximator ``name``'s GPOMDP learner (Algorithm 4 as a TorchRL loss, SGD(alpha)): a Gaussian policy around
    the 4-3-2 ANN or the two barycentric sub-policies (6.2.2, 6.2.3), at ``args``' settings (``env``: not needed,
    taken for the recipes' common builder shape)."""
    streams = init_streams(args.runs, args.seed)
    if name == "gpomdp_ann":
        mean = ANN(4, args.hidden, 2, batch_shape=(args.runs,), streams=streams)
    elif name == "gpomdp_barycentric":
        mean = barycentric_sub_policies(args.runs, args.divisions, args.init_bound, streams)
    else:
        raise ValueError(f"name: must be one of {APPROXIMATORS}, got {name!r}")
    actor = PolicyActor(GaussianHead(mean, args.sigma2))  # reads "observation"
    loss = GPOMDPLoss(actor, lmbda=args.lmbda, baseline=args.baseline, baseline_rate=args.baseline_rate or None)
    return Learner(actor, loss, torch.optim.SGD(actor.parameters(), lr=args.alpha))


def make_runner(args: Args, name: str, env: CableTrackingEnv, **options) -> BatchedRunner:
    """The batched runner of approximator ``name``'s learner on ``env`` as the recipe steps it; ``options``
    override the runner's arguments (``fuse=None``: the recipe's ``FUSE[name]``)."""
    model = learner(args, name, env)
    kw = dict(runs=args.runs, episodes=args.episodes, seed=args.seed, metrics="return", compile=args.compile)
    return BatchedRunner(env, model, **runner_options(kw, options, FUSE[name]))


def train(args: Args) -> tuple[dict[str, AlgoResult], dict[str, float], str]:
    """Both approximators' learning curves, the reference levels and what was run."""
    refs = {
        "proportional controller": mean_returns(proportional_action, args.reference_starts, args.seed)["reward"],
        "no action": mean_returns(zero_action, args.reference_starts, args.seed)["reward"],
    }
    results, walls, steps = {}, {}, {}
    done = run_learners(args, APPROXIMATORS, make_runner, make_env, jobs=args.jobs, local="gpomdp_barycentric")
    for name in APPROXIMATORS:
        runner, res = done[name]
        walls[name], steps[name] = runner.wall_s, res.steps  # stepping time, summed over resumed sessions
        results[name] = AlgoResult(
            res.curves.numpy(),
            "reward per episode",
            False,
            *THESIS[name],
            notes=f"{args.runs} runs x {args.episodes} episodes (thesis 100 x 2000)",
            bounds=(None, 0),  # the discrete reward is 0, -1 or -10 (6.2.1)
        )
    changes = [f"{k} = {v}" for k, v in LIBRARY.items() if getattr(args, k) == v]
    preset = f"Preset: {args.preset}" + (
        f"; changes from the thesis's settings: {', '.join(changes)} (evidence, issue 10: {EVIDENCE}). "
        if changes
        else " (the thesis's settings). "
    )
    if args.baseline_rate:
        b = f", baseline b = per-run running mean of r (b0 = {args.baseline}, rate {args.baseline_rate:g})"
    else:
        b = f", baseline b = {args.baseline}" if args.baseline else ""
    what = preset + (
        f"Ran: online GPOMDP (Algorithm 4, lambda {args.lmbda}, alpha {args.alpha}{b}) with Gaussian policies "
        f"(sigma^2 {args.sigma2}) around a 4-{args.hidden}-2 tanh ANN without biases and around two "
        f"{args.divisions} x {args.divisions}-cell barycentric sub-policies (sway on (x_g, dx_g/dt), yaw on "
        f"(Theta, dTheta/dt), node values U(-{args.init_bound}, {args.init_bound})), {args.runs} runs x "
        f"{args.episodes} episodes each, in "
        + ", ".join(f"{walls[k]:.0f} s ({steps[k]} batched steps) for {k}" for k in results)
        + f". Env: CableTrackingEnv (Ictineu AUV model, 0.8 m altitude, dt 0.1 s, 150-step episodes, discrete "
        f"reward, straight 9 m cable, random starts with the cable anywhere in the image). Seed {args.seed}."
    )
    return results, refs, what


def figures(out: Path, results: dict[str, AlgoResult], refs: dict[str, float]) -> list[Path]:
    """Figures like 34 (ANN), 37 (barycentric) and 38 (both)."""
    sums = {k: r.summary for k, r in results.items()}
    label = "reward per episode"
    return [
        plot_learning_curves(
            out / "fig34_gpomdp_ann.png",
            {"gpomdp_ann": sums["gpomdp_ann"]},
            references=refs,
            ylabel=label,
            title="GPOMDP, 4-3-2 ANN (cf. fig. 34)",
        ),
        plot_learning_curves(
            out / "fig37_gpomdp_barycentric.png",
            {"gpomdp_barycentric": sums["gpomdp_barycentric"]},
            references=refs,
            ylabel=label,
            title="GPOMDP, barycentric sub-policies (cf. fig. 37)",
        ),
        plot_learning_curves(
            out / "fig38_compare.png",
            sums,
            references=refs,
            ylabel=label,
            title="ANN vs barycentric, simulated cable tracking (cf. fig. 38)",
        ),
    ]


def main(args: Args) -> dict:
    args = select_preset(apply_preset(args, QUICK), PRESETS)
    results, refs, what = train(args)
    figs = figures(Path(args.out), results, refs)
    summary = write_results(
        args.out,
        recipe="cable_tracking_sim",
        seed=args.seed,
        results=results,
        references=refs,
        title="Cable tracking in simulation (thesis 6.2): ANN vs barycentric GPOMDP",
        what_was_run=what,
        optimum=("proportional controller", refs["proportional controller"]),
        figures=[str(f) for f in figs],
        preset=args.preset,
        presets=tuple(PRESETS),
        records=RECORDS,  # the side-by-side rows of the presets' recorded full runs
        record=is_full_run(args),
    )
    return summary


if __name__ == "__main__":
    main(parse_args(Args))
