"""Every recipe preset's compiled learner compiles and steps: built by the recipe's own code (its preset applied)
at a tiny N, a few compiled fused calls at the recipe's ``fuse`` give finite numbers equal to the eager one-step
run's within rounding.

The library's tests compile the library's learners, not each preset's: a compiler patch once passed them all and
broke the compile of 6.2's thesis preset. Presets whose compiled graphs are the same (only initial values or
constants baked into the graph differ) are run once (``CASES``' comments say which were dropped and why)."""

import pytest
import torch
from torch._dynamo.utils import counters

from auv_torchrl.envs.cable_tracking import CableTrackingEnv
from auv_torchrl.envs.cartpole import CartPoleEnv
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


BUILD = {"cartpole": _cartpole, "cable_tracking_sim": _cable_tracking_sim, "two_step": _two_step}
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
    # 6.4 step 1: GPOMDP is the thesis's in both presets (one graph); NAC's thesis preset is dropped (it differs by
    # the KL trust region, whose absence cart-pole's thesis NAC compiles, and the initial gains' signs, values only)
    ("two_step", "library", "nac"),
    ("two_step", "library", "gpomdp"),
]


def _state(runner) -> list[torch.Tensor]:
    return [
        t.detach().clone()
        for L in runner.learners
        for t in [*L.loss.parameters(), *L.loss.buffers()]
        if t.is_floating_point() and t.numel()
    ]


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
    assert len(got) == len(want) > 0
    for g, w in zip(got, want):
        assert torch.isfinite(g).all()
        # (cart-pole NAC's ill-conditioned critic, cond(A) ~1e8, grows the rounding to ~1e-4 in a few hundred steps)
        torch.testing.assert_close(g, w, rtol=1e-3, atol=1e-5)
    assert torch.equal(compiled.ep_count, eager.ep_count)
    for k, m in res_e.metrics.items():  # the episodes ended so far, recorded alike
        torch.testing.assert_close(res_c.metrics[k], m, rtol=1e-3, atol=1e-4, equal_nan=True)
