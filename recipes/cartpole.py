"""Thesis 6.3: policy gradient (GPOMDP) versus actor-critic (NAC) on the linearised cart-pole.

    python recipes/cartpole.py --out results/cartpole          # full preset: 100 runs, both algorithms
    python recipes/cartpole.py --preset thesis --out results/cartpole_thesis   # the thesis's settings exactly
    python recipes/cartpole.py --quick --out /tmp/cp           # under a minute

``--preset library`` (the default) is the thesis's algorithms plus five changes (``LIBRARY``), each from
an experiment of issue 10 (summarised in the report's "what was run"): NAC discounts by gamma 0.995 (its
fixed point K_0.995 is the best linear policy for the undiscounted return; 0.95's is 3x worse), NAC's
actor step has a KL trust region of 1e-5 (``NACLoss(max_kl=)``: no runaway from stabilising starts), NAC's
critic has the exploration-noise feature e^2 / sigma^2 - 1 beside the compatible ones
(``NACLoss(noise_features=)``: without it the forgetting by beta biases the step and NAC's fixed point is ~20%
off K_gamma even on the unclipped LQR), NAC's lambda is 0.95 (less of the quadratic V's misfit under clipping
leaks into w), and both learners start from K = c K*, c ~ U(0.4, 2.0) per run (every such gain stabilises;
from the thesis preset's law about half the runs start falling and learn to fall sooner). GPOMDP is otherwise
unchanged.
``--preset thesis`` is the thesis's settings; explicit flags override either preset's values.

Both learn the linear Gaussian policy N(a | K x, 0.1) (6.3.2) online, one update per transition;
NAC's critic is the 11 quadratic features (6.3.3), [v, w] = A^-1 b with A^-1 kept by Sherman-Morrison
updates (``--nac-solver``: "lu" solves A afresh each step, same numbers to rounding; the regularised
normal equations of earlier runs are biased at the cart-pole's cond(A) ~1e8). Metric:
return per episode (higher is better).
Figures like 40 (GPOMDP), 41 (NAC) and 42 (both), with the discrete-LQR optimum of the same env
and start law (``auv_torchrl.envs.references``).

Initial K in the thesis preset (the thesis: "randomly initialized", law not given): per run and component a random
fraction of the LQR gain, K_i = K*_i u_i with u_i ~ U(0, k0), k0 = 1 (``--k0``), K* ~ [9.5, 15.5,
-96.2, -25.6]. Signs are right, magnitudes random: under most draws the pole falls within the
episode, a few start near-stabilising. (K_i ~ U(-1, 1) was tried first: near-zero gains from which
neither learner improved much within 1000 episodes at the thesis's settings.)
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import torch

from auv_torchrl.envs import references
from auv_torchrl.envs.cartpole import CartPoleEnv
from auv_torchrl.modules import LinearGaussian, PolicyActor, QuadraticFeatures
from auv_torchrl.objectives import GPOMDPLoss, NACLoss
from auv_torchrl.training.cli import apply_preset, parse_args, runner_options, select_preset
from auv_torchrl.training.parallel import run_learners
from auv_torchrl.training.plots import plot_learning_curves
from auv_torchrl.training.report import AlgoResult, is_full_run, write_results
from auv_torchrl.training.runner import BatchedRunner, Learner, init_streams


@dataclass
class Args:
    """Cart-pole (6.3): GPOMDP vs NAC with the linear Gaussian policy."""

    runs: int = 100
    """independent runs per algorithm (the thesis's 100), one batch"""
    episodes: int = 2000
    """episodes per run (the thesis converges after ~1e3 GPOMDP, ~8e2 NAC)"""
    seed: int = 0
    """experiment seed: run r's streams come from (seed, r)"""
    out: str = "results/cartpole"
    """output folder: summary.json, curves.npz, report.md, PNG figures, checkpoints/"""
    quick: bool = False
    """tiny preset that ends in under a minute"""
    resume: bool = False
    """continue from the checkpoints in OUT/checkpoints (bit-identical to an uninterrupted run)"""
    preset: str = "library"
    """"library": the thesis's algorithms with the changes in LIBRARY (NAC gamma 0.995, NAC KL trust region,
    stabilising start law); "thesis": the thesis's settings (the field defaults). Explicit flags override"""
    sigma2: float = 0.1
    """policy variance (6.3.2)"""
    start: str = "fraction"
    """initial K law: "fraction" K*_i U(0, k0) per component, "scaled" c K* with c ~ U(c_lo, c_hi) per run"""
    k0: float = 1.0
    """initial K ("fraction"): each component K*_i u_i, u_i ~ U(0, k0) per run (K* the LQR gain)"""
    c_lo: float = 0.4
    """initial K ("scaled"): lower end of the per-run scale c of K*"""
    c_hi: float = 2.0
    """initial K ("scaled"): upper end of the per-run scale c of K*"""
    gpomdp_lmbda: float = 0.9
    """GPOMDP eligibility decay (6.3.2)"""
    gpomdp_alpha: float = 0.01
    """GPOMDP learning rate (6.3.2)"""
    nac_lmbda: float = 0.8
    """NAC critic eligibility decay (6.3.3)"""
    nac_alpha: float = 0.01
    """NAC actor learning rate (6.3.3)"""
    nac_gamma: float = 0.95
    """NAC discount (6.3.3)"""
    nac_beta: float = 0.9
    """NAC forgetting factor of z, A, b (6.3.3)"""
    nac_epsilon: float = math.pi / 180
    """NAC angle threshold between w and the solution nac_lag transitions earlier, radians (6.3.3)"""
    nac_lag: int = 1
    """NAC angle test against w_{t-lag} (Algorithm 10's tau; 1: consecutive, as 6.3.3 and 3.5 write)"""
    nac_max_kl: float = 0.0
    """NAC KL trust region: the actor step's KL 0.5 alpha^2 w^T F w capped at this (NACLoss(max_kl=)); 0: off
    (the thesis)"""
    nac_fisher_rate: float = 1e-3
    """NAC KL trust region: rate of the running Fisher estimate F (exact mean of the first 1 / rate transitions)"""
    nac_noise_features: bool = False
    """NAC critic: add the exploration-noise feature e^2 / sigma^2 - 1 (e = a - Kx) beside the compatible ones
    (NACLoss(noise_features=)): with it Q of the linear Gaussian on the unclipped LQR is exactly representable and
    A^-1 b the exact natural gradient; without it (the thesis) the forgetting by beta biases the step"""
    nac_solver: str = "sherman_morrison"
    """NAC critic solve of [v, w] = A^-1 b (eq. 2.51): "sherman_morrison" keeps A^-1 by rank-one updates
    (O(D^2) per step), "lu" refactorises A every step (O(D^3)); "ridge" the regularised normal equations of
    the earlier runs, which the cart-pole's cond(A) ~1e8 biases (v ~10x small, w wrong in direction)"""
    reference_starts: int = 100_000
    """Monte-Carlo starts for the LQR reference return"""
    compile: bool = True
    """torch.compile each learner's whole batched step (one graph), with inductor's C++ wrapper"""
    checkpoint_every: int = 50_000
    """batched steps between checkpoints"""
    progress: bool = True
    """tqdm progress bars"""
    jobs: int = 0
    """processes stepping the independent learners side by side, one torch thread each (parallel.run_learners); 0:
    the machine's cores, capped by the learners; 1: one after another in this process"""


# jobs=1: a quick learner steps for seconds, less than a worker's start-up (a fresh interpreter's imports)
QUICK = dict(runs=4, episodes=60, reference_starts=4000, compile=False, jobs=1)
# --preset library: issue 10's changes
LIBRARY = dict(nac_gamma=0.995, nac_max_kl=1e-5, start="scaled", nac_noise_features=True, nac_lmbda=0.95)
PRESETS = {"thesis": {}, "library": LIBRARY}
RECORDS = Path(__file__).resolve().parent / "records"  # each preset's last full run (report.record_path)
# the one-line evidence for each LIBRARY change (issue 10's experiments, seed 0), named in the report
EVIDENCE = {
    "nac_gamma": "NAC's fixed point K_gamma scored on the undiscounted return with the same noise: K_0.95 -6.24, "
    "K_0.99 -1.905, K_0.995 -1.881 against the best linear policy's -1.875 (0.3%; 40 000 starts)",
    "nac_max_kl": "100 runs x 600 episodes from stabilising starts, NAC gamma 0.995: without it 3 runs end falling "
    "(-51, -39, -8), 7 end > 5% below their start, 1 has |K| > 10 |K*|; with 1e-5 none ends > 5% below its start, "
    "final mean -2.95 -> -1.98, the cap shortening ~0.06% of the actor steps",
    "nac_noise_features": "without it NAC's fixed point is not K_gamma even on the same LQR without clipping or "
    "failure (20 runs, alpha x4, 600 episodes: K offset -27%, -22%, +14%, +16% from K_0.995; at K_0.995 itself the "
    "mean step is 10-60 s.e. from 0); with it every run ends at K_0.995 (offset 0.0%, 400 episodes). On the env "
    "(20 runs x 400 episodes, alpha x4, J of the end gains): -2.10 without, -1.967 with it",
    "nac_lmbda": "with the noise feature, the rest of the bias on the env is V's misfit (V is not quadratic once "
    "actions clip) leaking into w through the bootstrap: 20 runs x 400 episodes, alpha x4, J of the end gains "
    "-1.967 at lambda 0.8, -1.937 at 0.95, -1.931 at 1 (beta 0.99 or gamma 0.999 instead: -2.05, -1.99)",
    "start": "20 runs x 600 episodes: from K*_i U(0, 1) 11 of 20 runs start falling and NAC (gamma 0.995, KL cap) "
    "ends at a mean -16.95 (median -2.12), GPOMDP -19.70; from c K*, c ~ U(0.4, 2.0), every start stabilises "
    "(100 runs: NAC -1.98, GPOMDP -4.89)",
}


def initial_gain(args: Args, k_lqr: torch.Tensor) -> torch.Tensor:
    """``[runs, 1, 4]`` initial K per run from ``args.start``'s law, drawn from ``init_streams`` (the same for
    both learners)."""
    streams = init_streams(args.runs, args.seed)
    if args.start == "fraction":
        return k_lqr * args.k0 * streams.uniform(1, 4)
    if args.start == "scaled":
        if not 0 < args.c_lo <= args.c_hi:
            raise ValueError(f"c_lo, c_hi: need 0 < c_lo <= c_hi, got {args.c_lo}, {args.c_hi}")
        return k_lqr * (args.c_lo + (args.c_hi - args.c_lo) * streams.uniform(1, 1))
    raise ValueError(f"start: must be 'fraction' or 'scaled', got {args.start!r}")


THESIS = {"gpomdp": (-3.0, 1e3), "nac": (-1.0, 8e2)}  # SPEC 6: final return, episodes to reach it


FUSE = 256
"""Batched steps per compiled call for both learners (``BatchedRunner(fuse=)``, a while_loop; NAC refactorises its
inverse inside the graph, at any fuse)."""


LEARNERS = ("gpomdp", "nac")


def make_env(args: Args, name: str | None = None) -> CartPoleEnv:
    """The recipe's env: the linearised cart-pole of eq. 6.4 with the 200-step cap (SPEC 2.2), the same for both
    learners (``args`` and ``name``: taken for the recipes' common builder shape)."""
    return CartPoleEnv(max_steps=200)


def learner(args: Args, name: str, env: CartPoleEnv | None = None) -> Learner:
    """Learner ``name`` on the linear Gaussian of 6.3.2 at ``args``' settings (a preset already applied), a TorchRL
    loss stepped by SGD(alpha): "gpomdp" (Algorithm 4) or "nac" with LSTD-Q(lambda) (Algorithm 10); both start from
    the same initial K per run (``initial_gain`` of ``env``'s LQR gain; ``env``: default ``make_env``)."""
    if name not in LEARNERS:
        raise ValueError(f"name: must be one of {LEARNERS}, got {name!r}")
    if args.nac_max_kl < 0:
        raise ValueError(f"nac_max_kl: must be >= 0 (0: off), got {args.nac_max_kl}")
    env = make_env(args) if env is None else env
    k_lqr = torch.as_tensor(references.cartpole_lqr(env)[0], dtype=torch.float32)
    policy = LinearGaussian(4, 1, sigma2=args.sigma2, batch_shape=(args.runs,))
    with torch.no_grad():
        policy.mean.K.copy_(initial_gain(args, k_lqr))
    actor = PolicyActor(policy)
    if name == "gpomdp":
        loss, alpha = GPOMDPLoss(actor, lmbda=args.gpomdp_lmbda), args.gpomdp_alpha
    else:
        trust_region = (  # the KL cap needs the optimizer's alpha: it bounds the KL of the step alpha w
            dict(max_kl=args.nac_max_kl, fisher_rate=args.nac_fisher_rate, step_size=args.nac_alpha)
            if args.nac_max_kl > 0
            else {}
        )
        loss = NACLoss(
            actor,
            QuadraticFeatures(4),
            lmbda=args.nac_lmbda,
            gamma=args.nac_gamma,
            beta=args.nac_beta,
            epsilon=args.nac_epsilon,
            lag=args.nac_lag,
            solver=args.nac_solver,
            noise_features=args.nac_noise_features,
            **trust_region,
        )
        alpha = args.nac_alpha
    return Learner(actor, loss, torch.optim.SGD(actor.parameters(), lr=alpha))


def make_runner(args: Args, name: str, env: CartPoleEnv, **options) -> BatchedRunner:
    """The batched runner of learner ``name`` on ``env`` as the recipe steps it (``FUSE`` steps per compiled call,
    a while_loop); ``options`` override the runner's arguments (``fuse=None``: ``FUSE``)."""
    kw = dict(runs=args.runs, episodes=args.episodes, seed=args.seed, metrics="return", compile=args.compile)
    return BatchedRunner(env, learner(args, name, env), **runner_options({**kw, "loop": True}, options, FUSE))


def main(args: Args) -> dict:
    args = select_preset(apply_preset(args, QUICK), PRESETS)
    out = Path(args.out)
    env = make_env(args)
    lqr = references.cartpole_lqr_return(args.reference_starts, args.seed).mean
    # NAC discounts by gamma (6.3.3): the optimum of that discounted cost, scored on this metric
    discounted = references.cartpole_lqr_return(args.reference_starts, args.seed, gamma=args.nac_gamma).mean
    refs = {"LQR optimum": lqr, f"LQR for gamma {args.nac_gamma} (NAC's target)": discounted}

    k_lqr = torch.as_tensor(references.cartpole_lqr(env)[0], dtype=torch.float32)
    results, walls = {}, {}
    done = run_learners(args, LEARNERS, make_runner, make_env, jobs=args.jobs, local="nac")  # NAC: the longer
    for name in LEARNERS:
        runner, res = done[name]
        loss = runner.learners[0].loss
        walls[name] = (runner.wall_s, res.steps)
        K = loss.actor_network.policy.K.detach()[:, 0]
        notes = (
            f"final K, median over runs: {[round(v, 1) for v in K.median(0).values.tolist()]} "
            f"(LQR K* {[round(v, 1) for v in k_lqr.tolist()]})"
        )
        if name == "nac":  # how often the angle test let the actor move (Algorithm 10)
            frac = (loss.actor_steps.double() / runner.step_count).median().item()
            notes += (
                f"; the actor stepped on {frac:.0%} of transitions (median over runs): forgetting by beta "
                f"scales A and b alike, so w = A^-1 b survives it and the next angle test tends to pass "
                f"again"
            )
            if args.nac_max_kl > 0:
                capped = (loss.kl_capped.double() / loss.actor_steps.clamp_min(1)).median().item()
                notes += f"; the KL cap shortened {capped:.2%} of the actor steps (median over runs)"
        # every reward -(x'Qx + aRa) <= 0 (eq. 6.4): returns are <= 0
        results[name] = AlgoResult(
            res.curves.numpy(), "return per episode", False, *THESIS[name], notes=notes, bounds=(None, 0)
        )

    sums = {k: r.summary for k, r in results.items()}
    figs = [
        plot_learning_curves(
            out / "fig40_gpomdp.png",
            {"gpomdp": sums["gpomdp"]},
            references=refs,
            ylabel="return per episode",
            title="GPOMDP, cart-pole (cf. fig. 40)",
        ),
        plot_learning_curves(
            out / "fig41_nac.png",
            {"nac": sums["nac"]},
            references=refs,
            ylabel="return per episode",
            title="NAC, cart-pole (cf. fig. 41)",
        ),
        plot_learning_curves(
            out / "fig42_compare.png",
            sums,
            references=refs,
            ylabel="return per episode",
            title="NAC vs GPOMDP, cart-pole (cf. fig. 42)",
        ),
    ]
    law = (
        f"K_i = K*_i U(0, {args.k0}) per component"
        if args.start == "fraction"
        else f"K = c K*, c ~ U({args.c_lo}, {args.c_hi}) per run"
    )
    noise = " + the noise feature e^2 / sigma^2 - 1" if args.nac_noise_features else ""
    kl = f", KL trust region {args.nac_max_kl:g} (Fisher rate {args.nac_fisher_rate:g})" if args.nac_max_kl > 0 else ""
    changes = [f"{k} = {v} ({EVIDENCE[k]})" for k, v in LIBRARY.items() if getattr(args, k) == v]
    preset = f"Preset: {args.preset}" + (
        "; changes from the thesis's settings, each with its evidence (issue 10): " + "; ".join(changes) + ". "
        if changes
        else " (the thesis's settings). "
    )
    what = preset + (
        f"Ran: {args.runs} runs x {args.episodes} episodes per algorithm, one batch each, seed {args.seed}; "
        f"linear Gaussian N(a | Kx, {args.sigma2}) with {law} (the same initial "
        f"K for both algorithms); GPOMDP online (lambda {args.gpomdp_lmbda}, "
        f"alpha {args.gpomdp_alpha}) in {walls['gpomdp'][0]:.0f} s ({walls['gpomdp'][1]} batched steps); NAC with "
        f"LSTD-Q(lambda) (lambda {args.nac_lmbda}, alpha {args.nac_alpha}, gamma {args.nac_gamma}, beta "
        f"{args.nac_beta}, epsilon {args.nac_epsilon:.5f} rad against w {args.nac_lag} transition(s) earlier, "
        f"11 quadratic critic features{noise}, {args.nac_solver} solve{kl}) in "
        f"{walls['nac'][0]:.0f} s ({walls['nac'][1]} batched steps). Env: eq. 6.4, Q = diag(1.25, 1, 12, 0.25), "
        f"R = 0.01, actions clipped to [-1, 1], starts U(-0.05, 0.05)^4, 200-step cap (SPEC 2.2)."
    )
    summary = write_results(
        out,
        recipe="cartpole",
        seed=args.seed,
        results=results,
        references=refs,
        title="Cart-pole (thesis 6.3): GPOMDP vs NAC",
        what_was_run=what,
        optimum=("LQR optimum", lqr),
        figures=[str(f) for f in figs],
        preset=args.preset,
        presets=tuple(PRESETS),
        records=RECORDS,  # the side-by-side rows of the presets' recorded full runs
        record=is_full_run(args),
    )
    return summary


if __name__ == "__main__":
    main(parse_args(Args))
