"""Thesis 6.4: the "two-step" approach. Step 1 learns the sway and yaw sub-policies in the
simulator; step 2 transfers the NAC learner (actor, critic and LSTD-Q statistics) to the "real"
vehicle, which keeps learning online over long runs; 6.4.6 then changes the world.

    python recipes/two_step.py --out results/two_step      # full: 2 x 100 runs x 2000 episodes, then 5 tests
    python recipes/two_step.py --preset thesis --out results/two_step_thesis   # the thesis's settings exactly
    python recipes/two_step.py --quick --out /tmp/two_step  # the demo: a few minutes

``--preset library`` (the default) is the thesis's algorithms plus the changes in ``LIBRARY``, each with its
evidence in ``EVIDENCE`` (issue 10, ``experiments/issue10/step10_*.py``) and in the report; GPOMDP is the thesis's
in both presets. ``--preset thesis`` is the thesis's settings; explicit flags override either preset's values.

Step 1 (6.4.2 - 6.4.4): NAC (linear Gaussian sub-policies, sigma^2 0.1, critic [x1^2, x1 x2, x2^2, 1],
lambda 0.8, alpha 0.01, gamma 0.95, beta 0.9, epsilon 1 deg) against GPOMDP (barycentric
sub-policies), each sub-policy on its own observation and its own continuous reward (6.4.2);
figures like 45 (sway) and 46 (yaw). Step 2 (6.4.5): the NAC learner of the step-1 run with the
best final return is copied into ``tests`` "real" vehicles (``RealityGap``: perturbed model,
noisy, dropped and delayed vision, a current, one seed per test) doing long runs along the 9 m
cable, learning online; figures like 47 / 48 (Theta and x_g of the first run), 49 / 50 (a few
runs of one test) and 51 (reward per run of every test). 6.4.6: the learned policy (test 0's,
actions at the mean) on the four layouts of fig. 52 (figures like 52 - 54), and the altitude
going 0.8 -> 1.2 m at run ``altitude_up_run`` and back at ``altitude_down_run`` while learning
goes on (fig. 55; the same tests continued, as in the thesis). The altitude sweep: step 1's
transferred policy, fixed, on the same "real" vehicles at 0.6 - 1.6 m (``altitude_sweep``).
"""

from __future__ import annotations

import functools
import time
from dataclasses import dataclass
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
import torch

from auv_torchrl import io
from auv_torchrl.envs.cable_tracking import LAYOUTS, CableTrackingEnv, RealityGap
from auv_torchrl.envs.cable_tracking.references import (
    PROPORTIONAL_GAINS,
    mean_returns,
    proportional_action,
    zero_action,
)
from auv_torchrl.export import export_policy
from auv_torchrl.modules import GaussianHead, LinearGaussian, PolicyActor, QuadraticFeatures
from auv_torchrl.objectives import GPOMDPLoss, NACLoss
from auv_torchrl.training.cable import DOFS, sub_policy_mesh
from auv_torchrl.training.cli import apply_preset, parse_args, runner_options, select_preset
from auv_torchrl.training.long_run import long_runs, select_run
from auv_torchrl.training.parallel import run_learners
from auv_torchrl.training.plots import plot_learning_curves
from auv_torchrl.training.report import AlgoResult, is_full_run, register_algorithms, write_results
from auv_torchrl.training.runner import STEPS, BatchedRunner, Learner, init_streams


@dataclass
class Args:
    """The two-step approach (6.4): NAC vs GPOMDP in simulation, then NAC online on the "real" vehicle."""

    runs: int = 100
    """independent step-1 runs per algorithm (the thesis's 100), one batch"""
    episodes: int = 2000
    """step-1 episodes per run (NAC converges after ~1100 (sway) / ~1400 (yaw), 6.4.4)"""
    seed: int = 0
    """experiment seed"""
    out: str = "results/two_step"
    """output folder: summary.json, curves.npz, step2.json, report.md, PNG figures, checkpoints/"""
    quick: bool = False
    """the demo preset: a few runs and episodes, 2 tests of a few long runs"""
    resume: bool = False
    """continue step 1 and step 2 from the checkpoints in OUT/checkpoints"""
    sigma2: float = 0.1
    """variance of the Gaussian sub-policies (6.4.2)"""
    nac_lmbda: float = 0.8
    """NAC eligibility decay (6.4.2)"""
    nac_alpha: float = 0.01
    """NAC learning rate (6.4.2)"""
    gamma: float = 0.95
    """NAC discount (6.4.2)"""
    beta: float = 0.9
    """NAC forgetting factor of A and b (6.4.2)"""
    epsilon_deg: float = 1.0
    """NAC angle threshold between consecutive natural gradients (pi/180, 6.4.2)"""
    gp_lmbda: float = 0.98
    """GPOMDP eligibility decay (6.4.3 gives none: 6.2's)"""
    gp_alpha: float = 0.001
    """GPOMDP learning rate (6.4.3 gives none: 6.2's)"""
    divisions: int = 10
    """barycentric cells per axis (6.2.3)"""
    init_bound: float = 1.0
    """initial policy parameters U(-b, b) ("randomly initialized", 6.4.2)"""
    tests: int = 5
    """independent step-2 tests (6.4.5), one batch"""
    real_runs: int = 100
    """long runs per test (fig. 51 shows the first 40, fig. 55 all)"""
    altitude_up_run: int = 40
    """run (0-based) from which the altitude is 1.2 m (6.4.6, fig. 55)"""
    altitude_down_run: int = 70
    """run from which the altitude is back at 0.8 m"""
    real_max_steps: int = 1500
    """cap of one long run (150 s)"""
    observation: str = "geometric"
    """step 2's cable sensor: "geometric" (the camera model plus the reality gap's injected vision errors) or
    "vision" (rendered images -> detector -> Kalman filter of 5.4; eager and much slower)"""
    reference_starts: int = 1000
    """episodes per reference level (proportional controller, no action)"""
    compile: bool = True
    """torch.compile the batched step, with inductor's C++ wrapper: step 1's and, with the geometric sensor, step 2's
    long runs, and the mission's turns between long runs (off in --quick; the altitude sweep's steps stay eager)"""
    checkpoint_every: int = 20_000
    """batched steps between step-1 checkpoints"""
    step2_checkpoint_every: int = 1_000
    """batched steps between step-2 checkpoints (a long run with vision is slow: eager rendering and detection)"""
    progress: bool = True
    """tqdm progress bars"""
    jobs: int = 0
    """processes stepping the independent learners side by side, one torch thread each (parallel.run_learners); 0:
    the machine's cores, capped by step 1's two learners (step 2 runs after them); 1: one after another in this
    process"""
    preset: str = "library"
    """"library": the thesis's algorithms with the changes in LIBRARY (NAC's KL trust region, ...);
    "thesis": the thesis's settings (the field defaults). Explicit flags override"""
    nac_max_kl: float = 0.0
    """NAC's KL trust region on the actor step (NACLoss max_kl; not in the thesis); 0: off (the thesis)"""
    nac_fisher_rate: float = 1e-3
    """rate of the running Fisher matrix the KL cap measures the step in (NACLoss fisher_rate)"""
    nac_init: str = "uniform"
    """NAC's initial gains: "uniform" K_i ~ U(-b, b) (b = init_bound; "randomly initialized", 6.4.2) or "positive":
    |K_i| of the same draws, U(0, b), the signs of a controller that steers towards the cable (K_ref's)"""
    sweep_altitudes: str = "0.6,0.8,1.0,1.2,1.4,1.6"
    """altitudes [m] of the altitude sweep (6.4.6): the transferred policy, fixed, on the "real" vehicles"""
    sweep_runs: int = 5
    """long runs per test at each altitude of the sweep"""


QUICK = dict(
    runs=3,
    episodes=8,
    tests=2,
    real_runs=4,
    altitude_up_run=2,
    altitude_down_run=3,
    reference_starts=64,
    compile=False,
    sweep_altitudes="0.6,1.2",
    sweep_runs=1,
    jobs=1,  # jobs=1: a quick learner steps for seconds, less than a worker's start-up (a fresh interpreter's imports)
)
LIBRARY = dict(nac_max_kl=1e-5, nac_init="positive")  # --preset library: issue 10's changes (EVIDENCE)
PRESETS = {"thesis": {}, "library": LIBRARY}
# the one-line evidence for each LIBRARY change (issue 10's experiments, experiments/issue10/step10_*.py, seed 0)
EVIDENCE = {
    "nac_max_kl": "thesis step, 100 runs x 2000 episodes: three sway runs end near -40 (one with K ~ [2.3e3, 2.7e3]), "
    "a yaw run at -616; 100 x 500 (the previous session's two_step_safeguard.py): 12 runs with |K| > 10 without the "
    "cap, 0 with 1e-5; with the cap at 100 x 2000 (step10_step1.py) no gain leaves 10 x the proportional "
    "controller's (|K_i| <= 20), sway -0.94 +- 0.01, the cap shortening 0.06% (sway) and 2% (yaw) of the actor steps",
    "nac_init": "with the KL cap and K ~ U(-1, 1), 100 x 2000: 2 yaw runs (62, 4) never learn (-400, -231 against "
    "doing nothing's -62; yaw mean -10.85 +- 8.89): both start with both yaw gains negative (steering away from "
    "the cable) and NAC drives the rate gain to -8 .. -12 within a few hundred episodes, where the clipped action "
    "saturates and the return is flat in K (fixed gains, step10_yaw_basin.py: -225 .. -244 for k_Theta -2 .. 2 at "
    "k_dTheta -11.9; -4.6 at the controller's); run 62 fails the same way in a batch of 20; with |K| of the same "
    "draws no run fails and yaw ends at -4.65 +- 0.09 (sway -0.94 +- 0.01 unchanged; the proportional "
    "controller -4.53 / -0.85)",
}
THESIS = {
    "nac_sway": (-15.0, 1100.0),
    "nac_yaw": (-6.0, 1400.0),
    "gpomdp_sway": (-35.0, 2200.0),
    "gpomdp_yaw": (-19.0, 600.0),
}  # SPEC 6 / 6.4.4: final reward, episodes to reach it


def sub_policy_actor(policy, dof: str) -> PolicyActor:
    """A sub-policy reads its own observation and writes its own action (6.4.2); the runner joins the actions."""
    return PolicyActor(policy, in_keys=f"observation_{dof}", out_keys=(f"action_{dof}", f"action_{dof}_log_prob"))


def sub_policy_keys(loss, dof: str):
    """The sub-policy's loss reads its observation, action and continuous reward (6.4.2)."""
    keys = {"action": f"action_{dof}", "reward": f"reward_{dof}"}
    if isinstance(loss, NACLoss):
        keys["observation"] = f"observation_{dof}"
    loss.set_keys(**keys)
    return loss


def nac_trust_region(args: Args) -> dict:
    """NACLoss's KL-cap arguments from ``args`` (none when ``nac_max_kl`` is 0: the thesis's Algorithm 10)."""
    if args.nac_max_kl < 0:
        raise ValueError(f"nac_max_kl: must be >= 0 (0: off), got {args.nac_max_kl}")
    if args.nac_max_kl == 0:
        return {}
    return dict(max_kl=args.nac_max_kl, fisher_rate=args.nac_fisher_rate, step_size=args.nac_alpha)


def nac_learners(args: Args, runs: int, streams) -> list[Learner]:
    """NAC (Algorithm 10) sub-policies: linear Gaussian actors, critic [x1^2, x1 x2, x2^2, 1], SGD(alpha)."""
    if args.nac_init not in ("uniform", "positive"):
        raise ValueError(f"nac_init: must be 'uniform' or 'positive', got {args.nac_init!r}")
    learners = []
    for d in DOFS:
        policy = LinearGaussian(2, 1, args.sigma2, batch_shape=(runs,), init_bound=args.init_bound, streams=streams)
        if args.nac_init == "positive":
            with torch.no_grad():
                policy.mean.K.abs_()
        actor = sub_policy_actor(policy, d)
        loss = sub_policy_keys(
            NACLoss(
                actor,
                QuadraticFeatures(2),
                lmbda=args.nac_lmbda,
                gamma=args.gamma,
                beta=args.beta,
                epsilon=np.radians(args.epsilon_deg),
                **nac_trust_region(args),
            ),
            d,
        )
        learners.append(Learner(actor, loss, torch.optim.SGD(actor.parameters(), lr=args.nac_alpha)))
    return learners


def gpomdp_learners(args: Args, runs: int, streams) -> list[Learner]:
    """GPOMDP (Algorithm 4) sub-policies: Gaussian policies around barycentric meshes, SGD(alpha)."""
    learners = []
    for d in DOFS:
        actor = sub_policy_actor(
            GaussianHead(sub_policy_mesh(d, runs, args.divisions, args.init_bound, streams), args.sigma2), d
        )
        loss = sub_policy_keys(GPOMDPLoss(actor, lmbda=args.gp_lmbda), d)
        learners.append(Learner(actor, loss, torch.optim.SGD(actor.parameters(), lr=args.gp_alpha)))
    return learners


RECORDS = Path(__file__).resolve().parent / "records"  # each preset's last full run (report.record_path)
STEP2 = "nac_real"
"""Step 2's result in the summary and the record: sway + yaw reward per long run of every test (6.4.5, fig. 55)."""

register_algorithms(STEP2)

ACTION_KEYS = [f"action_{d}" for d in DOFS]
DOF_METRICS = {d: f"reward_{d}" for d in DOFS}
TRUE_METRICS = {f"true_{d}": f"true_reward_{d}" for d in DOFS}
"""Step 2's per-run rewards on the noise-free camera model (the env's ``true_reward_*``): one metric for the
geometric and the vision cable sensor (each DoF's ``reward_*`` is on what the sensor reported)."""

K_REF = {"sway": PROPORTIONAL_GAINS[:2], "yaw": PROPORTIONAL_GAINS[2:]}
"""The hand-written proportional controller's gains per sub-policy, the scale a runaway gain is measured against."""
RUNAWAY_GAIN = 10.0
"""A sub-policy gain K has run away when max_i |K_i| > RUNAWAY_GAIN max_i |K_ref,i| (20 for both DoFs)."""
STEP1_WINDOW = 100
"""Episodes of the first and last block in step 1's "ends below its start" test and checkpoint tables."""


def gain_runaway(K: np.ndarray, dof: str) -> np.ndarray:
    """``[runs]`` True where the gain ``K`` ``[runs, ...]`` left RUNAWAY_GAIN x the reference's scale."""
    K = np.asarray(K).reshape(len(K), -1)
    return np.abs(K).max(-1) > RUNAWAY_GAIN * max(abs(k) for k in K_REF[dof])


def below_start(curves: np.ndarray, window: int = STEP1_WINDOW) -> np.ndarray:
    """``[runs]`` True where a run's mean over its last ``window`` episodes is below its first ``window``'s."""
    w = max(1, min(window, curves.shape[1] // 2))
    return np.nanmean(curves[:, -w:], 1) < np.nanmean(curves[:, :w], 1)


def worse_than(curves: np.ndarray, level: float, window: int = STEP1_WINDOW) -> np.ndarray:
    """``[runs]`` True where a run's mean over its last ``window`` episodes is below ``level`` (e.g. doing nothing's
    return on the same starts: a run that ends there has not learned the behaviour, or has unlearned it)."""
    w = max(1, min(window, curves.shape[1]))
    return np.nanmean(curves[:, -w:], 1) < level


def nac_gains(state: dict) -> np.ndarray:
    """``[runs, 2]`` the linear Gaussian gains K in a NAC sub-policy loss's state dict."""
    return state["actor_network.policy.mean.K"].detach().reshape(-1, 2).double().numpy()


STEP1_FUSE = {"nac": 8, "gpomdp": 16}
"""Step 1's batched steps per compiled call (``BatchedRunner(fuse=)``, a while_loop over one step's graph): the compiled
fuse=1 run's numbers (the barycentric GPOMDP's bit for bit, checked over several episode ends; NAC's within rounding,
and 8 divides ``maintain_every``)."""


STEP1_LEARNERS = {"nac": nac_learners, "gpomdp": gpomdp_learners}


def make_env(args: Args, name: str) -> CableTrackingEnv:
    """Step 1's simulator for learner ``name`` (``"nac"``, ``"gpomdp"``): ``args.runs`` vehicles, continuous rewards
    (6.4.2). Step 2's "real" vehicles: ``real_env``."""
    if name not in STEP1_LEARNERS:
        raise ValueError(f"name: must be one of {tuple(STEP1_LEARNERS)} (step 2: real_env), got {name!r}")
    return CableTrackingEnv(batch_size=(args.runs,), reward="continuous")


def real_env(args: Args, **env_options) -> CableTrackingEnv:
    """The ``tests`` "real" vehicles (``RealityGap``) in long runs (6.4.5), one per test; ``env_options`` go to
    ``CableTrackingEnv``."""
    return CableTrackingEnv(
        reward="continuous",
        long_run=True,
        long_run_max_steps=args.real_max_steps,
        reality_gap=RealityGap(seed=args.seed),
        batch_size=(args.tests,),
        seed=args.seed,
        **env_options,
    )


def learner(args: Args, name: str, env: CableTrackingEnv | None = None, nac_state: dict | None = None) -> list[Learner]:
    """Learner ``name``'s two sub-policy learners (sway, yaw; 6.4.2): step 1's ``"nac"`` or ``"gpomdp"`` for
    ``args.runs`` runs from ``init_streams``, or step 2's (``STEP2``): step 1's NAC learner ``nac_state["best"]`` of
    ``nac_state`` (the NAC losses' state dicts per DoF, ``step1``'s) copied onto each of the ``args.tests`` "real"
    vehicles, actor, critic and LSTD-Q statistics (6.4.1, 6.4.5) (``env``: not needed, taken for the recipes'
    common builder shape)."""
    if name in STEP1_LEARNERS:
        return STEP1_LEARNERS[name](args, args.runs, init_streams(args.runs, args.seed))
    if name != STEP2:
        raise ValueError(f"name: must be one of {(*STEP1_LEARNERS, STEP2)}, got {name!r}")
    if nac_state is None:
        raise ValueError(f"nac_state: {STEP2} starts from step 1's NAC learner, got None")
    learners = nac_learners(args, args.tests, None)
    for d, L in zip(DOFS, learners):
        L.loss.load_state_dict(select_run(nac_state[d], nac_state["best"], args.tests))
    return learners


def make_runner(args: Args, name: str, env: CableTrackingEnv, **options) -> BatchedRunner:
    """Step 1's batched runner of ``name``'s two sub-policy learners (``"nac"``, ``"gpomdp"``) on ``env`` as the
    recipe steps them; ``options`` override the runner's arguments (``fuse=None``: the recipe's ``STEP1_FUSE``).
    Step 2 runs through ``step2_long_runs`` (the mission's turns between the long runs)."""
    if name not in STEP1_LEARNERS:
        raise ValueError(f"name: must be one of {tuple(STEP1_LEARNERS)} (step 2: step2_long_runs), got {name!r}")
    kw = dict(runs=args.runs, episodes=args.episodes, seed=args.seed, metrics=DOF_METRICS, action_keys=ACTION_KEYS)
    kw["compile"] = args.compile
    return BatchedRunner(env, learner(args, name, env), **runner_options(kw, options, STEP1_FUSE[name]))


def step1(args: Args, out: Path):
    """NAC and GPOMDP sub-policies in the simulator; returns the per-DoF curves and the NAC losses' states."""
    curves, learners, walls = {}, {}, {}
    done = run_learners(
        args,
        STEP1_LEARNERS,
        make_runner,
        make_env,
        jobs=args.jobs,
        local="nac",  # the longer
        checkpoints={a: f"step1_{a}" for a in STEP1_LEARNERS},
        labels={a: f"step 1 {a}" for a in STEP1_LEARNERS},
    )
    for algo in STEP1_LEARNERS:
        runner, res = done[algo]
        learners[algo] = runner.learners
        walls[algo] = runner.wall_s  # stepping time, summed over resumed sessions
        curves |= {f"{algo}_{d}": c.numpy() for d, c in res.metrics.items()}
    return curves, {d: L.loss.state_dict() for d, L in zip(DOFS, learners["nac"])}, walls


def real_vehicles(args: Args, nac_state: dict, **env_options) -> tuple[CableTrackingEnv, list[Learner]]:
    """Step 2's env (``real_env``, ``env_options`` to ``CableTrackingEnv``) and learners (``learner(args, STEP2)``:
    step 1's best NAC learner on each vehicle)."""
    env = real_env(args, **env_options)
    return env, learner(args, STEP2, env, nac_state=nac_state)


def step2_long_runs(args: Args, env: CableTrackingEnv, learners: list[Learner], **options):
    """Step 2's long runs (6.4.5) of ``learners`` on the real vehicles ``env`` as the recipe runs them
    (``long_runs``: the mission's turn between runs, learning online); ``options`` override ``long_runs``'
    arguments. Returns its ``(runner, traces)``."""
    vision = env.observation_mode == "vision"
    metrics = DOF_METRICS | TRUE_METRICS | {"steps": STEPS} | ({"detected": "cable_detected"} if vision else {})
    kw = dict(runs=args.real_runs, seed=args.seed + 7, metrics=metrics, action_keys=ACTION_KEYS)
    kw["compile"] = args.compile and not vision  # the vision system (OpenCV) runs eagerly
    return long_runs(env, learners, **{**kw, **options})


def real_learning(args: Args, nac_state: dict, out: Path) -> dict:
    """Step 2 and the altitude changes of 6.4.6: online NAC on ``tests`` "real" vehicles in long runs. Per run
    ``[tests, real_runs]``: the rewards on what the cable sensor reported (``per_dof``, ``total``), the same on the
    noise-free camera model (``true``: one metric for both sensors), ``steps`` and, with vision, the share of the
    run's images with a detection (``detection_rate``)."""
    n = args.tests
    env, learners = real_vehicles(args, nac_state, observation=args.observation)
    vision = args.observation == "vision"

    def altitude(runs_done):  # 1.2 m during runs altitude_up_run .. altitude_down_run - 1 (fig. 55)
        return torch.where((runs_done >= args.altitude_up_run) & (runs_done < args.altitude_down_run), 1.2, 0.8)

    runner, traces = step2_long_runs(
        args,
        env,
        learners,
        altitude=altitude,
        record={"theta": ("observation", 0), "x_g": ("observation", 2)},
        checkpoint=Path(args.out) / "checkpoints" / f"step2_{args.observation}.pt",
        checkpoint_every=args.step2_checkpoint_every,
        resume=args.resume,
    )
    metrics = {k: c.numpy() for k, c in runner.metrics.items()}
    per_dof = {d: metrics[d] for d in DOFS}
    io.save_torch(out / "nac_step2.pt", {d: L.loss.state_dict() for d, L in zip(DOFS, learners)} | {"best": 0})
    return {
        "per_dof": per_dof,
        "total": per_dof["sway"] + per_dof["yaw"],
        "true": {d: metrics[f"true_{d}"] for d in DOFS} | {"total": metrics["true_sway"] + metrics["true_yaw"]},
        "steps": metrics["steps"],
        "detection_rate": metrics["detected"] / metrics["steps"] if vision else None,
        "traces": {k: v.numpy() for k, v in traces.items()},
        "actor": {d: L.actor.policy for d, L in zip(DOFS, learners)},
        "gains": {d: L.actor.policy.K.detach().reshape(n, -1).double().numpy() for d, L in zip(DOFS, learners)},
    }


def layouts_test(args: Args, actors: dict) -> dict:
    """Test 0's learned policy (mean actions) for one long run on each layout of fig. 52 (6.4.6)."""
    results = {}
    for name in LAYOUTS[1:]:
        env = CableTrackingEnv(
            name,
            long_run=True,
            long_run_max_steps=args.real_max_steps,
            batch_size=(1,),
            seed=args.seed,
            start_heading_deg=0.0,
            start_fraction=0.0,
        )
        td = env.reset()
        path, theta, x_g = [], [], []
        with torch.no_grad():
            for _ in range(args.real_max_steps):
                # each sub-policy's mean action on its own observation (the actors are batched over tests)
                action = torch.cat(
                    [actors[d].mode(td[f"observation_{d}"].expand(args.tests, -1))[:1] for d in DOFS], -1
                )
                td = env.transition(td.set("action", action))
                path.append(td["pose"][0, :2].tolist())
                theta.append(float(td["observation"][0, 0]))
                x_g.append(float(td["observation"][0, 2]))
                lost, ended = bool(td["terminated"].any()), bool(td["truncated"].any())
                if lost or ended:
                    break
        end = "lost the cable" if lost else "reached the end" if len(theta) < args.real_max_steps else "step cap"
        results[name] = {
            "path": path,
            "theta": theta,
            "x_g": x_g,
            "lost": lost,
            "end": end,
            "cable": env.layout.vertices_m.tolist(),
        }
    return results


@functools.lru_cache(maxsize=4)
def _references(starts: int, seed: int) -> dict[str, dict[str, float]]:
    return {
        name: mean_returns(policy, starts, seed, reward="continuous")
        for name, policy in (("proportional controller", proportional_action), ("no action", zero_action))
    }


def references(args: Args) -> dict[str, dict[str, float]]:
    """Per-DoF continuous returns (6.4.2) of the proportional controller and of doing nothing, step 1's start law
    (computed once per ``reference_starts`` and seed: the figures and the runaway test read them)."""
    return _references(args.reference_starts, args.seed)


def figures(out: Path, step1_results: dict, real: dict, layouts: dict, args: Args) -> list[Path]:
    """The figures of 6.4, one group per function: step 1's learning curves (figs. 45, 46), the first
    run on the real vehicle (47, 48), runs of test 0 (49, 50), reward per run (51, 55) and the learned
    policy on the layouts (52 - 54)."""
    traces = real["traces"]
    return [
        *step1_figures(out, step1_results, args),
        *first_run_figures(out, traces, args),
        *learning_run_figures(out, traces, args),
        *real_reward_figures(out, real["total"], args),
        layouts_figure(out, layouts),
    ]


def _save(fig, path: Path) -> Path:
    fig.tight_layout()
    path = io.save_figure(path, fig, dpi=110)
    plt.close(fig)
    return path


def _trace_figure(path: Path, traces: dict[str, np.ndarray], ylabel: str, title: str, dt_s: float = 0.1) -> Path:
    """One labelled line per trace against time (``dt_s``: the cable-tracking env's sampling time)."""
    fig, ax = plt.subplots(figsize=(7, 3.5))
    for label, y in traces.items():
        ax.plot(np.arange(len(y)) * dt_s, y, lw=1, label=label)
    ax.set(xlabel="time [s]", ylabel=ylabel, title=title)
    ax.legend(fontsize=7)
    return _save(fig, path)


_TRACES = (("theta", "Theta [rad]"), ("x_g", "x_g"))


def step1_figures(out: Path, step1_results: dict, args: Args) -> list[Path]:
    """Figs. 45 (sway) and 46 (yaw): NAC against GPOMDP in simulation, with the reference controllers."""
    sums = {k: r.summary for k, r in step1_results.items()}
    refs = references(args)
    return [
        plot_learning_curves(
            out / f"fig{45 + i}_{d}.png",
            {f"nac_{d}": sums[f"nac_{d}"], f"gpomdp_{d}": sums[f"gpomdp_{d}"]},
            references={name: r[d] for name, r in refs.items()},
            ylabel="reward per episode",
            title=f"{d} policy, NAC vs GPOMDP (cf. fig. {45 + i})",
        )
        for i, d in enumerate(DOFS)
    ]


def first_run_figures(out: Path, traces: dict, args: Args) -> list[Path]:
    """Figs. 47 (Theta) and 48 (x_g): the first run of every test on the real vehicle."""
    return [
        _trace_figure(
            out / f"fig{num}_first_run_{key}.png",
            {f"test {i}": np.array(traces[key][i])[np.array(traces["run"][i]) == 0] for i in range(args.tests)},
            label,
            f"first run on the real vehicle (cf. fig. {num})",
        )
        for num, (key, label) in zip((47, 48), _TRACES)
    ]


def learning_run_figures(out: Path, traces: dict, args: Args) -> list[Path]:
    """Figs. 49 (Theta) and 50 (x_g): the first, a middle and the last run of test 0 before the altitude change."""
    runs = np.array(traces["run"][0])
    first = min(args.real_runs, args.altitude_up_run)  # the runs before the altitude change
    shown = sorted({0, first // 2, first - 1})
    return [
        _trace_figure(
            out / f"fig{num}_runs_{key}.png",
            {f"run {r + 1}": np.array(traces[key][0])[runs == r] for r in shown},
            label,
            f"test 0 over learning runs (cf. fig. {num})",
        )
        for num, (key, label) in zip((49, 50), _TRACES)
    ]


def real_reward_figures(out: Path, total: np.ndarray, args: Args) -> list[Path]:
    """Fig. 51: sway + yaw reward per run of every test before the altitude change; fig. 55: all runs,
    with the altitude going 0.8 -> 1.2 -> 0.8 m (6.4.6)."""
    figs = []
    for num, last in ((51, min(args.real_runs, args.altitude_up_run)), (55, args.real_runs)):
        fig, ax = plt.subplots(figsize=(7, 3.5))
        for i in range(args.tests):
            ax.plot(np.arange(1, last + 1), total[i, :last], lw=1, label=f"test {i}")
        if num == 55:
            for r in (args.altitude_up_run, args.altitude_down_run):
                ax.axvline(r + 0.5, color="0.4", ls="--", lw=1)
        ax.set(
            xlabel="run",
            ylabel="sway + yaw reward per run",
            title="online learning on the real vehicle"
            + (" (altitude 0.8 -> 1.2 -> 0.8 m)" if num == 55 else "")
            + f" (cf. fig. {num})",
        )
        ax.legend(fontsize=7)
        figs.append(_save(fig, out / f"fig{num}_real_rewards.png"))
    return figs


def layouts_figure(out: Path, layouts: dict) -> Path:
    """Figs. 52 - 54: the learned policy's paths over the cable layouts, with Theta and x_g."""
    fig, axes = plt.subplots(1, 3, figsize=(12, 3.8))
    for name, res in layouts.items():
        cable, path = np.array(res["cable"]), np.array(res["path"])
        (line,) = axes[0].plot(cable[:, 1], cable[:, 0], lw=2, alpha=0.4)
        label = name + (" (lost)" if res["lost"] else "")
        axes[0].plot(path[:, 1], path[:, 0], lw=1, color=line.get_color(), label=label)
        time_s = np.arange(len(res["theta"])) * 0.1
        axes[1].plot(time_s, res["theta"], lw=1, label=name)
        axes[2].plot(time_s, res["x_g"], lw=1, label=name)
    axes[0].set(xlabel="east [m]", ylabel="north [m]", title="layouts and paths (cf. fig. 52)", aspect="equal")
    axes[1].set(xlabel="time [s]", ylabel="Theta [rad]", title="cf. fig. 53")
    axes[2].set(xlabel="time [s]", ylabel="x_g", title="cf. fig. 54")
    axes[0].legend(fontsize=7)
    return _save(fig, out / "fig52_54_layouts.png")


def main(args: Args) -> dict:
    args = select_preset(apply_preset(args, QUICK), PRESETS)
    nac_trust_region(args)  # a bad --nac-max-kl fails before step 1
    altitudes(args)  # and a bad --sweep-altitudes
    out = Path(args.out)
    results, real, layouts, what = run(args, out)
    figs = figures(out, results, real, layouts, args) + [altitude_figure(out, real["altitude_sweep"])]
    summary = write_results(
        out,
        recipe="two_step",
        seed=args.seed,
        results=results,
        references={},
        title="Two-step learning (thesis 6.4): simulation, then the real vehicle",
        what_was_run=preset_text(args) + what,
        figures=[str(f) for f in figs],
        preset=args.preset,
        presets=tuple(PRESETS),
        records=RECORDS,  # the side-by-side rows of the presets' recorded full runs
        record=is_full_run(args),
    )
    nac = torch.load(out / "nac_step1.pt", weights_only=True)
    io.write_text(
        out / "report.md",
        (out / "report.md").read_text()
        + step1_report(results, nac, args)
        + step2_report(real, layouts, args)
        + altitude_report(real["altitude_sweep"], args),
    )
    return summary


def preset_text(args: Args) -> str:
    """The preset and, for each LIBRARY change in force, its value and evidence (issue 10), for the report."""
    changes = [f"{k} = {v} ({EVIDENCE[k]})" for k, v in LIBRARY.items() if getattr(args, k) == v]
    return f"Preset: {args.preset}" + (
        "; changes from the thesis's settings, each with its evidence (issue 10): " + "; ".join(changes) + ". "
        if changes
        else " (the thesis's settings). "
    )


def step1_report(results: dict, nac: dict, args: Args) -> str:
    """The markdown section on step 1: per sub-policy NAC vs GPOMDP at checkpoints (mean of the block of
    episodes ending there, +- 95% over runs) and the runaway runs (``gain_runaway``, ``below_start``)."""
    w = max(1, min(STEP1_WINDOW, args.episodes))
    marks = sorted({e for e in (w, 2 * w, 5 * w, 10 * w, 15 * w, 20 * w, args.episodes) if w <= e <= args.episodes})
    lines = ["", "## Step 1: NAC vs GPOMDP at checkpoints, runaway runs (6.4.4)", ""]
    lines += [
        f"Mean reward per episode over the {w} episodes ending at each checkpoint, +- 95% over the {args.runs} runs.",
        "",
        "| sub-policy | algorithm | " + " | ".join(f"ep {e}" for e in marks) + " |",
        "|---|---|" + "---|" * len(marks),
    ]
    ahead = {}
    for d in DOFS:
        blocks = {}
        for algo in ("nac", "gpomdp"):
            c = results[f"{algo}_{d}"].curves
            blocks[algo] = [np.nanmean(c[:, e - w : e], 1) for e in marks]
            ci = [1.96 * b.std(ddof=1) / np.sqrt(len(b)) if len(b) > 1 else float("nan") for b in blocks[algo]]
            cells = " | ".join(f"{b.mean():.2f} +- {h:.2f}" for b, h in zip(blocks[algo], ci))
            lines.append(f"| {d} | {algo} | {cells} |")
        ahead[d] = [bool(n.mean() > g.mean()) for n, g in zip(blocks["nac"], blocks["gpomdp"])]
    lines.append("")
    for d in DOFS:
        lines.append(f"- {d}: NAC ahead of GPOMDP at {sum(ahead[d])} of {len(marks)} checkpoints.")
    none = references(args)["no action"]
    lines += [
        "",
        f"Runaway runs (the goal's count): a NAC gain with max |K_i| > {RUNAWAY_GAIN:g} x the proportional "
        f"controller's max |K_ref,i| (K_ref sway {K_REF['sway']}, yaw {K_REF['yaw']}), or a run whose last {w} "
        f"episodes' mean is worse than doing nothing on the same starts (sway {none['sway']:.2f}, yaw "
        f"{none['yaw']:.2f}). Also listed: runs whose last {w} episodes' mean is below their first {w}'s (for runs "
        "that converge within the first block this is within the per-episode noise).",
        "",
        "| sub-policy | algorithm | gain runaway | worse than no action | runaway runs | ends below its start | "
        "worst 3 runs (last block) |",
        "|---|---|---|---|---|---|---|",
    ]
    for d in DOFS:
        for algo in ("nac", "gpomdp"):
            c = results[f"{algo}_{d}"].curves
            gain = gain_runaway(nac_gains(nac[d]), d) if algo == "nac" else np.zeros(len(c), bool)
            worse = worse_than(c, none[d], w)
            below = np.flatnonzero(below_start(c, w)).tolist()
            last = np.nanmean(c[:, -w:], 1)
            worst = ", ".join(f"run {i}: {last[i]:.2f}" for i in np.argsort(last)[:3])
            lines.append(
                f"| {d} | {algo} | {np.flatnonzero(gain).tolist() if algo == 'nac' else 'n/a'} | "
                f"{np.flatnonzero(worse).tolist()} | {int((gain | worse).sum())} of {len(c)} | {below} | {worst} |"
            )
    return "\n".join(lines) + "\n"


def altitudes(args: Args) -> list[float]:
    """The altitude sweep's altitudes [m] from ``args.sweep_altitudes`` (comma separated, each > 0)."""
    try:
        values = [float(a) for a in args.sweep_altitudes.split(",") if a.strip()]
    except ValueError:
        raise ValueError(f"sweep_altitudes: expected comma-separated numbers, got {args.sweep_altitudes!r}") from None
    if not values or not all(np.isfinite(a) and a > 0 for a in values):
        raise ValueError(f"sweep_altitudes: expected positive altitudes, got {args.sweep_altitudes!r}")
    return values


def altitude_sweep(args: Args, nac_state: dict) -> dict:
    """6.4.6's question for a fixed policy: step 1's transferred NAC sub-policies (not learning; actions
    sampled from N(Kx, sigma^2) as in step 2) for ``sweep_runs`` long runs on each of the ``tests`` reality-gap
    vehicles at every altitude of ``sweep_altitudes``; the same vehicles and streams at each altitude.
    Returns ``{altitude: {sway, yaw, total, steps: (mean, 95% half-width) over tests x runs}}``."""
    out = {}
    for alt in altitudes(args):
        env, learners = real_vehicles(args, nac_state, altitude_m=alt)
        actors = [Learner(L.actor) for L in learners]  # acts only: the policy stays the transferred one
        # the mission's long runs (the 180 deg turn between runs), as in step 2: a plain runner would start each
        # run where the last ended, facing off the cable's end
        runner, _ = long_runs(
            env,
            actors,
            runs=args.sweep_runs,
            seed=args.seed + 11,
            metrics=DOF_METRICS | {"steps": STEPS},
            action_keys=ACTION_KEYS,
            compile_turns=args.compile,  # (the runner stays eager: a compile per altitude's env would cost more)
        )
        m = {k: v.numpy() for k, v in runner.metrics.items()}
        m["total"] = m["sway"] + m["yaw"]
        out[alt] = {
            k: (float(v.mean()), float(1.96 * v.std(ddof=1) / np.sqrt(v.size)) if v.size > 1 else float("nan"))
            for k, v in m.items()
        }
    return out


def altitude_figure(out: Path, sweep: dict) -> Path:
    """Reward per long run against altitude for the fixed transferred policy (6.4.6), sway, yaw and total."""
    alts = sorted(sweep)
    fig, ax = plt.subplots(figsize=(6, 3.5))
    for key in ("total", "yaw", "sway"):
        ax.errorbar(alts, [sweep[a][key][0] for a in alts], [sweep[a][key][1] for a in alts], capsize=3, label=key)
    ax.axvline(0.8, color="0.4", ls="--", lw=1)
    ax.set(
        xlabel="altitude [m]",
        ylabel="reward per long run",
        title="fixed transferred policy on the real vehicles vs altitude (6.4.6)",
    )
    ax.legend(fontsize=7)
    return _save(fig, out / "fig_altitude_sweep.png")


def altitude_report(sweep: dict, args: Args) -> str:
    """The markdown table of the altitude sweep."""
    lines = [
        "",
        "## Reward vs altitude for the fixed transferred policy (6.4.6)",
        "",
        f"Step 1's transferred NAC policy, not learning (actions sampled as in step 2), {args.sweep_runs} long runs "
        f"on each of the {args.tests} reality-gap vehicles per altitude (same vehicles and streams at every altitude); "
        "mean per long run +- 95% over tests x runs. The camera is a pinhole (x_g = lateral offset / altitude), so a "
        "higher altitude shrinks x_g and the sway cost; Theta, and so the yaw cost, does not depend on altitude.",
        "",
        "| altitude [m] | sway | yaw | sway + yaw | steps per run |",
        "|---|---|---|---|---|",
    ]
    ref = sweep.get(0.8, next(iter(sweep.values())))["total"][0]
    for a in sorted(sweep):
        r = sweep[a]
        cells = " | ".join(f"{r[k][0]:.2f} +- {r[k][1]:.2f}" for k in ("sway", "yaw", "total"))
        change = f" ({(r['total'][0] - ref) / abs(ref):+.1%} vs 0.8 m)" if a != 0.8 and 0.8 in sweep else ""
        lines.append(f"| {a:g} | {cells}{change} | {r['steps'][0]:.0f} |")
    return "\n".join(lines) + "\n"


def step2_report(real: dict, layouts: dict, args: Args) -> str:
    """The markdown section on step 2 and 6.4.6, beside the thesis's (qualitative) results."""
    total = real["total"]
    k = max(1, min(5, args.altitude_up_run // 4))

    def levels(a, b):  # over tests and runs a..b-1, then the median test (one runaway test moves the mean)
        if b <= a:
            return "nan | nan"
        return f"{np.mean(total[:, a:b]):.2f} | {np.median(np.mean(total[:, a:b], 1)):.2f}"

    up, down = args.altitude_up_run, args.altitude_down_run
    lines = [
        "",
        "## Step 2 and adaptation (6.4.5, 6.4.6)",
        "",
        f"Sway + yaw reward per long run over {args.tests} tests (per test and run: step2.json).",
        "",
        "| runs | ours (mean) | ours (median test) | thesis |",
        "|---|---|---|---|",
        f"| first {k} (transferred policy) | {levels(0, k)} | improves over runs (fig. 51) |",
        f"| {up - k + 1}-{up} (before the altitude change) | {levels(up - k, up)} | |",
        f"| {up + 1}-{up + k} (1.2 m) | {levels(up, up + k)} | better, re-adapts within ~10 runs (fig. 55) |",
        f"| {down - k + 1}-{down} (1.2 m, end) | {levels(down - k, down)} | |",
        f"| {down + 1}-{down + k} (0.8 m again) | {levels(down, down + k)} | back to the 0.8 m level within ~15 runs |",
        f"| last {k} | {levels(args.real_runs - k, args.real_runs)} | |",
        "",
    ]
    start = np.mean(total[:, :k], 1, keepdims=True)
    runaway = [(i, int(np.argmax(row))) for i, row in enumerate(total < 10 * start) if row.any()]
    gains = {d: np.asarray(real["gains"][d]) for d in DOFS}
    lines += [
        (
            "Runaway tests (a run's reward below 10x the test's first runs): "
            + ", ".join(f"test {i} from run {r + 1}" for i, r in runaway)
        )
        if runaway
        else "No test ran away (every run's reward within 10x of the test's first runs).",
        "",
        f"Per test: the first {k} runs against the {k} before the altitude change (runs {up - k + 1}-{up}), the "
        f"least-squares slope of the reward over runs 1-{up}, and the final gains (runaway: max |K_i| > "
        f"{RUNAWAY_GAIN:g} x the proportional controller's).",
        "",
        f"| test | first {k} | runs {up - k + 1}-{up} | improved | slope per run (1-{up}) | final K sway | "
        "final K yaw | gain runaway |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for i in range(args.tests):
        first, before = np.mean(total[i, :k]), np.mean(total[i, max(0, up - k) : up])
        slope = np.polyfit(np.arange(up), total[i, :up], 1)[0] if up >= 2 else float("nan")
        ran = [d for d in DOFS if gain_runaway(gains[d][i : i + 1], d)[0]]
        lines.append(
            f"| {i} | {first:.2f} | {before:.2f} | {'yes' if before > first else 'no'} | {slope:+.3f} | "
            f"{np.round(gains['sway'][i].ravel(), 3).tolist()} | {np.round(gains['yaw'][i].ravel(), 3).tolist()} | "
            f"{', '.join(ran) if ran else 'no'} |"
        )
    lines += [
        "",
        "Learned policy (test 0, mean actions) on the layouts of fig. 52 (thesis: tracks all four):",
        "",
    ]
    for name, res in layouts.items():
        lines.append(
            f"- {name}: {res['end']} after {len(res['theta'])} steps, "
            f"mean |Theta| {np.mean(np.abs(res['theta'])):.3f} rad, mean |x_g| {np.mean(np.abs(res['x_g'])):.3f}"
        )
    return "\n".join(lines) + "\n"


def transfer_run(sway: np.ndarray, yaw: np.ndarray) -> int:
    """The step-1 NAC run whose learner goes to the robot (6.4.1): the best sway + yaw return over the last
    10% of the episodes (curves ``[runs, episodes]``)."""
    tail = max(1, sway.shape[1] // 10)
    return int(np.nanargmax(sway[:, -tail:].sum(1) + yaw[:, -tail:].sum(1)))


def run(args: Args, out: Path):
    """Step 1, step 2 with the altitude changes, and the layouts test; writes ``step2.json``."""
    curves, nac, walls = step1(args, out)
    results = {
        k: AlgoResult(
            c,
            "reward per episode",
            False,
            *THESIS[k],
            notes=f"{args.runs} runs x {args.episodes} episodes (thesis 100 x ~2000)",
            bounds=(None, 0),  # the continuous rewards are minus quadratic costs (6.4.2)
        )
        for k, c in curves.items()
    }
    best = transfer_run(results["nac_sway"].curves, results["nac_yaw"].curves)
    nac_state = nac | {"best": best}
    io.save_torch(out / "nac_step1.pt", nac_state)  # the learner that goes to the robot (6.4.1)
    t0 = time.perf_counter()
    real = real_learning(args, torch.load(out / "nac_step1.pt", weights_only=True), out)
    layouts = layouts_test(args, real["actor"])
    wall2 = time.perf_counter() - t0
    results[STEP2] = AlgoResult(
        real["total"],
        "sway + yaw reward per long run",
        False,
        notes=f"{args.tests} tests x {args.real_runs} long runs, altitude 1.2 m during runs "
        f"{args.altitude_up_run + 1}-{args.altitude_down_run}, {args.observation} cable sensor (thesis: 5 tests)",
        bounds=(None, 0),
    )
    real["altitude_sweep"] = altitude_sweep(args, torch.load(out / "nac_step1.pt", weights_only=True))
    # test 0's adapted policy, the one the layouts test drives, for the robot (mean actions)
    exported = export_policy(real["actor"], out / "policy", run=0)
    io.write_json(
        out / "step2.json",
        {
            "tests": args.tests,
            "runs": args.real_runs,
            "altitude_1_2_m_runs": [args.altitude_up_run, args.altitude_down_run],
            "transferred_run": best,
            "observation": args.observation,
            "exported_policy": {k: str(v) for k, v in exported.items()},
            "altitude_sweep": {f"{a:g}": v for a, v in real["altitude_sweep"].items()},
            "reward_per_run": {"total": real["total"].tolist(), **{d: v.tolist() for d, v in real["per_dof"].items()}},
            "true_reward_per_run": {k: v.tolist() for k, v in real["true"].items()},  # noise-free camera model
            "steps_per_run": real["steps"].tolist(),
            "detection_rate_per_run": None if real["detection_rate"] is None else real["detection_rate"].tolist(),
            "layouts": {
                k: {
                    "steps": len(v["theta"]),
                    "end": v["end"],
                    "mean_abs_theta": float(np.mean(np.abs(v["theta"]))),
                    "mean_abs_x_g": float(np.mean(np.abs(v["x_g"]))),
                }
                for k, v in layouts.items()
            },
        },
    )
    what = (
        f"Step 1: {args.runs} runs x {args.episodes} episodes per algorithm in the simulator (continuous "
        f"rewards of 6.4.2, straight 9 m cable, 0.8 m, dt 0.1 s): NAC {walls['nac']:.0f} s, GPOMDP "
        f"{walls['gpomdp']:.0f} s. Step 2: run {best}'s NAC learner (best final sway + yaw return) copied into "
        f"{args.tests} reality-gap vehicles, {args.real_runs} long runs each (altitude 1.2 m during runs "
        f"{args.altitude_up_run + 1}-{args.altitude_down_run}), then test 0's policy on the four layouts of fig. "
        f"52: {wall2:.0f} s; step 2's cable sensor: {args.observation}. Per-run rewards of every test: step2.json; "
        f"the adapted learners: nac_step2.pt; test 0's policy as TorchScript and ONNX: policy.pt, policy.onnx. "
        f"Seed {args.seed}."
    )
    return results, real, layouts, what


if __name__ == "__main__":
    main(parse_args(Args))
