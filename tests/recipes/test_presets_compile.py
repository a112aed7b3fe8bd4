"""The recipes' compiled preset learners compile and step: each built by its recipe's own code (the preset applied,
``make_env`` and ``make_runner``) at a tiny N, a few compiled calls at the recipe's ``fuse`` are one graph and give
finite numbers equal to the eager one-step run's within rounding (6.1's mountain car, 6.3's cart-pole, 6.2's cable
tracking, 6.4's step 1, and 6.4's step 2 from a step-1 learner).

The library's tests compile the library's learners, not each preset's: a compiler patch once passed them all and
broke the compile of 6.2's thesis preset. Presets whose compiled graphs are the same (only initial values or
constants baked into the graph differ) are run once (``CASES``' comments say which were dropped and why)."""

import pytest
import torch
from torch._dynamo.utils import counters

from auv_torchrl.training.cli import select_preset

RUNS = 2
CALLS = 2  # compiled calls of the recipe's fuse per case (the first compiles)
ARGS = {"mountain_car": dict(ql_runs=RUNS, ql_envs=2, ql_episodes=1000), "two_step": dict(tests=RUNS)}
"""Each recipe's ``Args`` beside ``runs=RUNS``: tiny QL tables and envs, one "real" vehicle per run in step 2."""
FUSE = {
    "cartpole": lambda r, algo: r.FUSE,
    "cable_tracking_sim": lambda r, algo: r.FUSE[algo],
    "two_step": lambda r, algo: r.STEP1_FUSE[algo],
    "mountain_car": lambda r, algo: r.GPOMDP_FUSE if algo == "gpomdp" else r.QL_FUSE,
}
"""The fuse each recipe steps learner ``algo`` at."""


def _args(recipe, name: str, preset: str, compile: bool):
    return select_preset(recipe.Args(runs=RUNS, preset=preset, compile=compile, **ARGS.get(name, {})), recipe.PRESETS)


def _build(recipe, name: str, preset: str, algo: str, compile: bool):
    """The recipe's runner of ``algo`` at ``preset``: compiled at its fuse, or eager at fuse 1."""
    args = _args(recipe, name, preset, compile)
    return recipe.make_runner(args, algo, recipe.make_env(args, algo), **({} if compile else {"fuse": 1}))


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


def _assert_as_eager(compiled, eager, metrics_c: dict, metrics_e: dict, algo: str) -> None:
    """The compiled runner's learner state and recorded episodes are finite and the eager run's within ``TOL``."""
    got, want = _state(compiled), _state(eager)
    assert got.keys() == want.keys() and got
    rtol, atol = TOL[algo.split("_")[0]]
    for key, g in got.items():
        assert torch.isfinite(g).all(), key
        if not key.endswith(SOLVED):
            _assert_close(g, want[key], rtol, atol, key)
    assert torch.equal(compiled.ep_count, eager.ep_count)
    for k, m in metrics_e.items():  # the episodes ended so far, recorded alike
        done = ~m.isnan()
        assert torch.equal(done, ~metrics_c[k].isnan()), k
        if done.any():
            _assert_close(metrics_c[k][done], m[done], rtol, atol, k)


@pytest.mark.parametrize("name, preset, algo", CASES)
def test_preset_learner_compiles_and_steps_as_eager(name, preset, algo, load_recipe):
    recipe = load_recipe(name)
    fuse = FUSE[name](recipe, algo)
    compiled = _build(recipe, name, preset, algo, compile=True)
    eager = _build(recipe, name, preset, algo, compile=False)
    assert compiled.compiled and compiled.fuse == fuse and not eager.compiled and eager.fuse == 1
    steps = CALLS * fuse
    counters.clear()
    res_c = compiled.run(until_step=steps)
    # one graph, no break back to eager (a break runs part of the step uncompiled, silently)
    assert counters["stats"]["unique_graphs"] == 1 and not counters["graph_break"]
    res_e = eager.run(until_step=steps)
    assert res_c.steps == res_e.steps == steps
    _assert_as_eager(compiled, eager, res_c.metrics, res_e.metrics, algo)


STEP1_STEPS = 16
"""Eager step-1 NAC steps before the transfer: the LSTD-Q statistics step 2 starts from are a few transitions'."""


def test_two_step_step2_learner_compiles_and_steps_as_eager(load_recipe):
    """6.4's step 2 (library preset): step 1's NAC learner, stepped a little, copied onto the "real" vehicles by the
    recipe's ``real_vehicles`` and run by its ``step2_long_runs`` (the runner's default fuse, 1: the mission's turn
    is a callback after every step), compiled against eager."""
    ts = load_recipe("two_step")
    args = _args(ts, "two_step", "library", compile=False)
    step1 = ts.make_runner(args, "nac", ts.make_env(args, "nac"), fuse=1)
    step1.run(until_step=STEP1_STEPS)
    nac_state = {d: L.loss.state_dict() for d, L in zip(ts.DOFS, step1.learners)} | {"best": RUNS - 1}
    runners = {}
    for compile in (True, False):
        env, learners = ts.real_vehicles(args, nac_state, observation=args.observation)
        for d, L in zip(ts.DOFS, learners):  # every vehicle starts from the chosen step-1 run's gains
            K = nac_state[d]["actor_network.policy.mean.K"][RUNS - 1]
            assert torch.equal(L.actor.policy.mean.K.detach(), K.expand_as(L.actor.policy.mean.K))
        counters.clear()
        runners[compile], _ = ts.step2_long_runs(args, env, learners, compile=compile, until_step=CALLS)
        if compile:  # one graph, no break back to eager
            assert counters["stats"]["unique_graphs"] == 1 and not counters["graph_break"]
    compiled, eager = runners[True], runners[False]
    assert compiled.compiled and not eager.compiled and compiled.fuse == eager.fuse == 1
    assert compiled.step_count == eager.step_count == CALLS
    _assert_as_eager(compiled, eager, compiled.metrics, eager.metrics, "nac")
