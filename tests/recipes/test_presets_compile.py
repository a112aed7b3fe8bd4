"""The recipes' compiled preset learners compile and step: each built by its recipe's own code (the preset applied)
at a tiny N, a few compiled calls at the recipe's ``fuse`` are one graph and give finite numbers equal to the eager
one-step run's within rounding (6.1's mountain car, 6.3's cart-pole, 6.2's cable tracking, 6.4's step 1).

The library's tests compile the library's learners, not each preset's: a compiler patch once passed them all and
broke the compile of 6.2's thesis preset. Presets whose compiled graphs are the same (only initial values or
constants baked into the graph differ) are run once (``CASES``' comments say which were dropped and why). Not here:
6.4's step 2 (it starts from step 1's learner)."""

import pytest
import torch
from torch._dynamo.utils import counters

from auv_torchrl.envs.cable_tracking import CableTrackingEnv
from auv_torchrl.envs.cartpole import CartPoleEnv
from auv_torchrl.envs.mountain_car import MountainCarEnv
from auv_torchrl.training.cli import select_preset
from auv_torchrl.training.runner import BatchedRunner

RUNS = 2
CALLS = 2  # compiled calls of the recipe's fuse per case (the first compiles)


def _cartpole(recipe, preset: str, algo: str, compile: bool):
    args = select_preset(recipe.Args(runs=RUNS, preset=preset, compile=compile), recipe.PRESETS)
    env = CartPoleEnv(max_steps=200)
    options = recipe.runner_options(args, fuse=recipe.FUSE if compile else 1)
    return BatchedRunner(env, recipe.learners(args, env)[algo], **options), recipe.FUSE


def _cable_tracking_sim(recipe, preset: str, algo: str, compile: bool):
    args = select_preset(recipe.Args(runs=RUNS, preset=preset, compile=compile), recipe.PRESETS)
    env = CableTrackingEnv(batch_size=(RUNS,), reward="discrete")
    return recipe.make_runner(args, algo, env, fuse=None if compile else 1), recipe.FUSE[algo]


def _two_step(recipe, preset: str, algo: str, compile: bool):
    args = select_preset(recipe.Args(runs=RUNS, preset=preset, compile=compile), recipe.PRESETS)
    env = CableTrackingEnv(batch_size=(RUNS,), reward="continuous")
    return recipe.step1_runner(args, algo, env, fuse=None if compile else 1), recipe.STEP1_FUSE[algo]


def _mountain_car(recipe, preset: str, algo: str, compile: bool):
    args = recipe.Args(runs=RUNS, ql_runs=RUNS, ql_envs=2, ql_episodes=1000, preset=preset, compile=compile)
    args = select_preset(args, recipe.PRESETS)
    fuse = recipe.GPOMDP_FUSE if algo == "gpomdp" else recipe.QL_FUSE
    options = {} if compile else {"fuse": 1}
    if algo == "gpomdp":
        return recipe.gpomdp_runner(args, **options), fuse
    return recipe.qlearning_runner(args, MountainCarEnv(max_steps=200), **options), fuse


BUILD = {
    "cartpole": _cartpole,
    "mountain_car": _mountain_car,
    "cable_tracking_sim": _cable_tracking_sim,
    "two_step": _two_step,
}
CASES = [
    # 6.3: GPOMDP's graph is the same in both presets (only the initial K's law differs) and the learner
    # tests/training/test_runner_fused.py compiles (same policy, lambda, alpha): dropped
    ("cartpole", "library", "nac"),  # the noise feature and the KL trust region
    ("cartpole", "thesis", "nac"),  # neither: another critic and actor step
    # 6.2: the thesis ANN (no baseline) is the preset whose compile a planning patch once broke; the library's ANN is
    # dropped (its running-mean baseline is the library barycentric's graph, its ANN the thesis's), and so is the
    # barycentric thesis preset (no baseline as the thesis ANN; its mesh differs from the library's in size only)
    ("cable_tracking_sim", "thesis", "gpomdp_ann"),
    ("cable_tracking_sim", "library", "gpomdp_barycentric"),
    # 6.4 step 1: NAC's thesis preset is dropped (it differs by the KL trust region, whose absence cart-pole's thesis
    # NAC compiles, and by the initial gains' signs, values only); GPOMDP (the thesis's in both presets) is dropped
    # for the time budget: its barycentric meshes on the cable env are the 6.2 library case's graph but for the
    # reward (continuous) and the two sub-policies' keys
    ("two_step", "library", "nac"),
    # 6.1: the library GPOMDP (scaled inputs, baseline; the thesis's raw inputs are the same graph but for the
    # scaling's constants) and QL (the same in both presets)
    ("mountain_car", "library", "gpomdp"),
    ("mountain_car", "library", "qlearning"),
]
TOL = {"gpomdp": (1e-3, 1e-5), "nac": (1e-2, 1e-4), "qlearning": (1e-9, 1e-12)}
"""Compiled against eager (rtol, atol, normwise per tensor), per learner. NAC's critic solve amplifies the rounding by
cond(A) (cart-pole's ~1e8; 6.4's first solves, from an A of a few transitions): its gains part by up to ~0.5% in 16
steps, and its inverse and solution (``SOLVED``) are checked finite only (A and b, which they solve, are compared)."""
SOLVED = ("lstdq.A_inv", "lstdq.w_prev")


def _state(runner) -> dict[str, torch.Tensor]:
    return {
        f"{i}.{name}": t.detach().clone()
        for i, L in enumerate(runner.learners)
        for name, t in [*L.loss.named_parameters(), *L.loss.named_buffers()]
        if t.is_floating_point() and t.numel()
    }


def _assert_close(got: torch.Tensor, want: torch.Tensor, rtol: float, atol: float, what: str) -> None:
    err, scale = (got.double() - want.double()).abs().max(), want.double().abs().max()
    assert err <= rtol * scale + atol, f"{what}: max |compiled - eager| {err:.3g} against max |eager| {scale:.3g}"


@pytest.mark.parametrize("name, preset, algo", CASES)
def test_preset_learner_compiles_and_steps_as_eager(name, preset, algo, load_recipe):
    recipe = load_recipe(name)
    compiled, fuse = BUILD[name](recipe, preset, algo, compile=True)
    eager, _ = BUILD[name](recipe, preset, algo, compile=False)
    assert compiled.compiled and compiled.fuse == fuse and not eager.compiled and eager.fuse == 1
    steps = CALLS * fuse
    counters.clear()
    res_c = compiled.run(until_step=steps)
    # one graph, no break back to eager (a break runs part of the step uncompiled, silently)
    assert counters["stats"]["unique_graphs"] == 1 and not counters["graph_break"]
    res_e = eager.run(until_step=steps)
    assert res_c.steps == res_e.steps == steps
    got, want = _state(compiled), _state(eager)
    assert got.keys() == want.keys() and got
    rtol, atol = TOL[algo.split("_")[0]]
    for key, g in got.items():
        assert torch.isfinite(g).all(), key
        if not key.endswith(SOLVED):
            _assert_close(g, want[key], rtol, atol, key)
    assert torch.equal(compiled.ep_count, eager.ep_count)
    for k, m in res_e.metrics.items():  # the episodes ended so far, recorded alike
        done = ~m.isnan()
        assert torch.equal(done, ~res_c.metrics[k].isnan()), k
        if done.any():
            _assert_close(res_c.metrics[k][done], m[done], rtol, atol, k)
