"""``parallel.run_learners``: a recipe's independent learners in worker processes give the numbers of one process,
a worker's failure names its learner, and an interrupted parallel run resumes to the uninterrupted numbers."""

import dataclasses
import os
import sys
from pathlib import Path

import pytest
import torch
import torch._dynamo.utils

from auv_torchrl.training.parallel import WorkerError, cores, load_finished, resolve_jobs, run_learners
from auv_torchrl.training.runner import BatchedRunner

RECIPES = Path(__file__).resolve().parents[2] / "recipes"
if str(RECIPES) not in sys.path:
    sys.path.insert(0, str(RECIPES))  # a spawned worker gets this sys.path too, so it imports the recipe

import cartpole as cp  # noqa: E402 - recipes/ is a folder of scripts

NAMES = ("gpomdp", "nac")


@dataclasses.dataclass
class Args(cp.Args):
    """The cart-pole recipe's arguments, tiny, with a way to kill a learner's process."""

    die: str = ""
    """learner whose process exits right after its first checkpoint (an interrupted run)"""
    fail: str = ""
    """learner whose build raises"""


def tiny(out, **kw) -> Args:
    """Two learners of the 6.3 recipe (library preset), eager, 2 runs x 3 episodes, a checkpoint every chunk."""
    base = Args(runs=2, episodes=3, compile=False, progress=False, checkpoint_every=cp.FUSE, out=str(out))
    return dataclasses.replace(cp.select_preset(base, cp.PRESETS), **kw)


def make_runner(args: Args, name: str, env) -> BatchedRunner:
    """``cp.make_runner``, except for ``args.fail`` (raises) and ``args.die`` (its process exits after the first
    checkpoint it writes)."""
    if name == args.fail:
        raise ValueError(f"{name}: a build that fails")
    runner = cp.make_runner(args, name, env)
    if name == args.die:

        def save_then_die(path):
            BatchedRunner.save(runner, path)
            os._exit(3)

        runner.save = save_then_die
    return runner


def state(done) -> dict:
    """Everything a recipe reads from each finished learner: curves, steps, and the learners' full states."""
    return {
        n: (f.result.metrics, f.result.steps, f.result.finished, f.runner.step_count, f.runner.learners[0].state_dict())
        for n, f in done.items()
    }


def assert_same(a, b):
    assert a.keys() == b.keys()
    for n in a:
        (ma, sa, fa, ca, la), (mb, sb, fb, cb, lb) = a[n], b[n]
        assert (sa, fa, ca) == (sb, fb, cb) and fa
        assert ma.keys() == mb.keys() and all(torch.equal(ma[k], mb[k]) for k in ma), n
        flat_a, flat_b = _flat(la), _flat(lb)
        assert flat_a.keys() == flat_b.keys()
        for k in flat_a:
            x, y = flat_a[k], flat_b[k]
            same = torch.equal(x, y) if isinstance(x, torch.Tensor) else x == y
            assert same, (n, k)


def _flat(d, prefix=""):
    out = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out |= _flat(v, f"{prefix}{k}.")
        elif isinstance(v, (list, tuple)):
            out |= _flat(dict(enumerate(v)), f"{prefix}{k}.")
        else:
            out[f"{prefix}{k}"] = v
    return out


def test_two_jobs_give_the_numbers_of_one_and_checkpoint_every_learner(tmp_path):
    one = run_learners(tiny(tmp_path / "one"), NAMES, make_runner, cp.make_env, jobs=1)
    two = run_learners(tiny(tmp_path / "two"), NAMES, make_runner, cp.make_env, jobs=2, local="nac")
    assert list(two) == list(NAMES)  # the names' order, whichever process stepped them
    assert_same(state(one), state(two))
    assert two["gpomdp"].runner.wall_s > 0  # the worker's stepping time, read from its checkpoint
    for n in NAMES:
        assert (tmp_path / "two" / "checkpoints" / f"{n}.pt").exists()


def test_a_finished_checkpoint_loads_without_a_step_or_a_compile(tmp_path, monkeypatch):
    args = tiny(tmp_path)
    ran = run_learners(args, ("gpomdp",), make_runner, cp.make_env, jobs=1)
    calls = []
    monkeypatch.setattr(BatchedRunner, "_step", lambda self: calls.append(self))
    frames = torch._dynamo.utils.counters["frames"]["total"]
    got = load_finished(make_runner, cp.make_env, dataclasses.replace(args, compile=True), "gpomdp")
    assert calls == [] and torch._dynamo.utils.counters["frames"]["total"] == frames
    assert got.runner.compiled  # built as a compiled recipe would be, yet nothing compiled
    assert_same(state(ran), state({"gpomdp": got}))


@pytest.mark.parametrize("how", ["fail", "die"])
def test_a_worker_failure_raises_naming_the_learner(tmp_path, how):
    args = tiny(tmp_path, **{how: "gpomdp"})
    with pytest.raises(WorkerError, match="learner 'gpomdp'") as err:
        run_learners(args, NAMES, make_runner, cp.make_env, jobs=2, local="nac")
    if how == "fail":  # the worker's traceback, down to the line that raised
        assert "Traceback" in str(err.value) and "ValueError: gpomdp: a build that fails" in str(err.value)
    else:
        assert "died (exit code 3)" in str(err.value)


def test_an_interrupted_parallel_run_resumes_to_the_uninterrupted_numbers(tmp_path):
    whole = run_learners(tiny(tmp_path / "whole"), NAMES, make_runner, cp.make_env, jobs=1)
    args = tiny(tmp_path / "cut", die="nac")
    with pytest.raises(WorkerError, match="learner 'nac'"):
        run_learners(args, NAMES, make_runner, cp.make_env, jobs=2, local="gpomdp")
    cut = torch.load(tmp_path / "cut" / "checkpoints" / "nac.pt", weights_only=True)
    assert cut["step_count"] == cp.FUSE < whole["nac"].result.steps  # stopped after its first chunk
    resumed = run_learners(
        dataclasses.replace(args, die="", resume=True), NAMES, make_runner, cp.make_env, jobs=2, local="gpomdp"
    )
    assert_same(state(whole), state(resumed))


def test_jobs_is_checked_and_capped_by_the_learners():
    assert resolve_jobs(5, 2) == 2 and resolve_jobs(1, 2) == 1
    assert resolve_jobs(0, 64) == min(cores(), 64) >= 1
    with pytest.raises(ValueError, match="jobs: must be >= 0"):
        resolve_jobs(-1, 2)
    for bad in (True, 2.0, "2"):
        with pytest.raises(TypeError, match="jobs: expected an int"):
            resolve_jobs(bad, 2)


def test_bad_names_and_local_raise(tmp_path):
    args = tiny(tmp_path)
    with pytest.raises(ValueError, match="names: expected distinct"):
        run_learners(args, ("nac", "nac"), make_runner, cp.make_env)
    with pytest.raises(ValueError, match="local: must be one of"):
        run_learners(args, NAMES, make_runner, cp.make_env, local="ql")
