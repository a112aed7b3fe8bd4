"""The batched runner driving the TorchRL losses on toy envs with the runner contract (CONTRACT_ENV.md):
a 1-D walk trained by GPOMDP (checked against Algorithm 4 written out by hand), tabular QL with several
envs per run, episode numbering, idle runs, resume, checkpoints and the compiled in-graph SGD step."""

import math

import numpy as np
import pytest
import torch
from tensordict import TensorDict

from auv_torchrl.modules import LinearGaussian, PolicyActor
from auv_torchrl.objectives import GPOMDPLoss
from auv_torchrl.random import BatchedStreams
from auv_torchrl.training.runner import STEPS, BatchedRunner, Learner
from auv_torchrl.value import QLearning, QLearningActor, QLearningLoss


class Walk:
    """x' = x + 0.1 a (continuous a, or a in {0, 1} -> -1, +1); ends when |x| >= 1; reward -1 per step;
    truncated after ``max_steps``."""

    start_uniforms = 1
    state_keys = ("x", "step_count")

    def __init__(self, max_steps=30):
        self.max_steps = max_steps

    def start_states(self, u):
        x = u.double() - 0.5
        return TensorDict(
            {"x": x, "step_count": torch.zeros(*x.shape, dtype=torch.long), "observation": x.clone()}, x.shape[:-1]
        )

    def transition(self, td):
        a = td["action"]
        step = a if a.is_floating_point() else (2 * a - 1).unsqueeze(-1).to(td["x"])
        x = td["x"] + 0.1 * step
        count = td["step_count"] + 1
        terminated = x.abs() >= 1.0
        truncated = (count >= self.max_steps) & ~terminated
        return TensorDict(
            {
                "x": x,
                "step_count": count,
                "observation": x.clone(),
                "reward": -torch.ones_like(x),
                "terminated": terminated,
                "truncated": truncated,
                "done": terminated | truncated,
            },
            td.batch_size,
        )


def gpomdp_learner(runs, lmbda=0.9, alpha=0.05, optimizer=torch.optim.SGD):
    policy = LinearGaussian(1, 1, sigma2=0.5, batch_shape=(runs,), dtype=torch.float64)
    with torch.no_grad():
        policy.mean.K.fill_(0.3)
    actor = PolicyActor(policy)
    return Learner(actor, GPOMDPLoss(actor, lmbda=lmbda), optimizer(actor.parameters(), lr=alpha))


def ql_learner(runs, first_run=0):
    ql = QLearning(
        (20,),
        (-1.0,),
        (1.0,),
        n_actions=2,
        batch_shape=(runs,),
        dtype=torch.float64,
        streams=BatchedStreams((runs,), 9, first=first_run),
    )
    return Learner(QLearningActor(ql), QLearningLoss(ql), torch.optim.SGD([ql.table], lr=ql.alpha))


def _run(runs, first_run=0, episodes=40, envs=1, learner=None, **kw):
    learner = learner or (gpomdp_learner(runs) if envs == 1 else ql_learner(runs, first_run))
    r = BatchedRunner(Walk(), learner, runs=runs, episodes=episodes, seed=5, envs=envs, first_run=first_run, block=16)
    return r, r.run(**kw)


def test_the_runner_is_algorithm_4_written_out_by_hand():
    """Same streams, same env: K_r <- K_r + alpha r z with z <- lmbda z + (a - K x) x / sigma^2 (eqs. 2.25-2.26),
    z reset after each episode; runs idle after their episodes."""
    runs, episodes, lmbda, alpha = 3, 5, 0.9, 0.05
    r, res = _run(runs, episodes=episodes)
    streams = BatchedStreams((runs, 1), 10)
    x = streams.uniform(1)[:, 0].double() - 0.5
    K, z = torch.full((runs,), 0.3, dtype=torch.float64), torch.zeros(runs, dtype=torch.float64)
    count, length, curves, t = torch.zeros(runs, dtype=torch.long), torch.zeros(runs), [[] for _ in range(runs)], 0
    while (count < episodes).any():
        if t % 16 == 0:
            u = streams.uniform(16, 2)[:, 0]
        a = K * x[:, 0] + math.sqrt(0.5) * torch.special.ndtri(u[:, t % 16, 0].double().clamp(1e-12, 1 - 1e-12))
        nx = x[:, 0] + 0.1 * a
        length += 1
        done = (nx.abs() >= 1) | (length >= 30)
        z = lmbda * z + (a - K * x[:, 0]) / math.sqrt(0.5) ** 2 * x[:, 0]
        K = K + alpha * -1.0 * z * (count < episodes)
        for i in range(runs):
            if done[i] and count[i] < episodes:
                curves[i].append(float(length[i]))
        count += done & (count < episodes)
        z = torch.where(done, 0.0, z)
        x = torch.where(done[:, None], u[:, t % 16, 1:].double() - 0.5, nx[:, None])
        length = torch.where(done, 0.0, length)
        t += 1
    assert np.array_equal(res.curves.numpy(), np.array(curves))
    torch.testing.assert_close(r.learners[0].actor.policy.mean.K.reshape(runs), K)


def test_every_episode_recorded_with_several_metrics():
    r = BatchedRunner(
        Walk(), gpomdp_learner(4), runs=4, episodes=30, seed=5, block=16, metrics={"steps": STEPS, "return": "reward"}
    )
    res = r.run()
    c = res.metrics["steps"].numpy()
    assert res.finished and np.isfinite(c).all() and torch.equal(res.curves, res.metrics["steps"])
    # from |x| < 0.5 the walk needs at least 6 steps of at most ~0.1 x 4 sigma to leave; the env truncates at 30
    assert c.min() >= 1 and c.max() <= 30 and np.all(c == np.round(c))
    np.testing.assert_array_equal(res.metrics["return"].numpy(), -c)  # reward -1 per step


@pytest.mark.parametrize("envs", [1, 3])
def test_run_alone_equals_run_in_batch(envs):
    _, batch = _run(5, envs=envs)
    _, alone = _run(1, first_run=2, envs=envs)
    torch.testing.assert_close(alone.curves[0], batch.curves[2], rtol=0, atol=0)


def test_each_run_stops_at_exactly_its_episodes_and_idle_runs_stop_learning():
    # with 3 envs per run several episodes end together; those beyond the budget are dropped
    r, res = _run(3, episodes=10, envs=3)
    assert r.ep_count.tolist() == [10, 10, 10] and torch.isfinite(res.curves).all()
    table = r.learners[0].actor.ql.table.clone()
    for _ in range(50):  # every run idle: nothing changes
        r._step()
    torch.testing.assert_close(r.learners[0].actor.ql.table, table, rtol=0, atol=0)


@pytest.mark.parametrize("envs", [1, 3])
def test_interrupted_and_resumed_equals_uninterrupted(tmp_path, envs):
    full_runner, full = _run(4, envs=envs)
    ck = tmp_path / "ck.pt"
    _, part = _run(4, envs=envs, checkpoint=ck, until_step=123, checkpoint_every=50)
    assert not part.finished and part.steps == 123
    r2, rest = _run(4, envs=envs, checkpoint=ck, resume=True)
    assert rest.finished and rest.steps == full.steps
    torch.testing.assert_close(rest.curves, full.curves, rtol=0, atol=0)
    for p, q in zip(r2.learners[0].loss.parameters(), full_runner.learners[0].loss.parameters()):
        torch.testing.assert_close(p, q, rtol=0, atol=0)


@pytest.mark.parametrize("envs", [1, 3])
def test_a_checkpoint_keeps_the_started_slots_and_resumes_bit_for_bit_from_either_layout(tmp_path, envs):
    """An early checkpoint keeps the curve slots episodes have started in and the spare column (no slot past a run's
    n_started is ever written); the whole table (the layout before) resumes the same, bit for bit."""
    full_runner, full = _run(4, envs=envs)
    ck = tmp_path / "ck.pt"
    r1, _ = _run(4, envs=envs, checkpoint=ck, until_step=123)
    saved = torch.load(ck, weights_only=True)
    used = int(r1.n_started.max())
    assert used < r1.episodes and saved["curves"].shape == (1, 4, used + 1)
    assert torch.isnan(r1._curves[..., used:-1]).all()  # what the checkpoint leaves out
    torch.testing.assert_close(saved["curves"][..., :-1], r1._curves[..., :used], rtol=0, atol=0, equal_nan=True)
    torch.testing.assert_close(saved["curves"][..., -1], r1._curves[..., -1], rtol=0, atol=0, equal_nan=True)
    whole = tmp_path / "whole.pt"
    torch.save({**saved, "curves": r1._curves.clone()}, whole)
    for path in (ck, whole):
        r2, rest = _run(4, envs=envs, checkpoint=path, resume=True)
        assert rest.finished and rest.steps == full.steps
        torch.testing.assert_close(rest.curves, full.curves, rtol=0, atol=0)
        torch.testing.assert_close(r2._curves, full_runner._curves, rtol=0, atol=0, equal_nan=True)
    finished = torch.load(ck, weights_only=True)["curves"]  # the final save of a finished run: the whole table
    torch.testing.assert_close(finished, full_runner._curves, rtol=0, atol=0, equal_nan=True)


def test_resume_refuses_curves_of_another_shape(tmp_path):
    ck = tmp_path / "ck.pt"
    _run(2, checkpoint=ck, until_step=10)
    saved = torch.load(ck, weights_only=True)
    torch.save({**saved, "curves": torch.zeros(1, 2, 42)}, ck)  # 41 slots: more than the 40 episodes
    with pytest.raises(ValueError, match=f"{ck}: curves of shape \\[1, 2, 42\\]"):
        _run(2, checkpoint=ck, resume=True)


def test_resume_refuses_another_configuration_and_a_corrupted_checkpoint(tmp_path):
    ck = tmp_path / "ck.pt"
    _run(2, checkpoint=ck, until_step=10)
    r = BatchedRunner(Walk(), gpomdp_learner(2), runs=2, episodes=40, seed=6, block=16)
    with pytest.raises(ValueError, match="configuration.*start over"):
        r.run(checkpoint=ck, resume=True)
    ck.write_bytes(ck.read_bytes()[:100])
    with pytest.raises(ValueError, match=f"{ck}.*unreadable.*start over"):
        _run(2, checkpoint=ck, resume=True)


@pytest.mark.parametrize(
    "kw, msg", [({"runs": 0}, "runs"), ({"metrics": "reward"}, "metrics"), ({"block": 5000}, "block")]
)
def test_bad_arguments_raise(kw, msg):
    args = {"runs": 2, "episodes": 3} | kw
    with pytest.raises(ValueError, match=msg):
        BatchedRunner(Walk(), gpomdp_learner(2), **args)


def test_any_optimizer_in_eager_mode_and_plain_sgd_only_when_compiled():
    """Eager: the runner sets p.grad and calls optimizer.step() (here Adam); compiled: plain SGD or a clear error."""
    _, res = _run(2, learner=gpomdp_learner(2, optimizer=torch.optim.Adam), episodes=5)
    assert res.finished
    with pytest.raises(ValueError, match="optimizer: .*plain SGD"):
        BatchedRunner(Walk(), gpomdp_learner(2, optimizer=torch.optim.Adam), runs=2, episodes=3, compile=True)
    learner = gpomdp_learner(2)
    learner.optimizer.param_groups[0]["momentum"] = 0.9
    with pytest.raises(ValueError, match="momentum"):
        BatchedRunner(Walk(), learner, runs=2, episodes=3, compile=True)


def test_compiled_step_is_one_graph_and_gives_the_eager_parameters():
    """The compiled step (in-graph p -= lr g) and the eager one (real SGD) end with the same K within rounding."""
    eager_runner, eager = _run(3, episodes=8)
    compiled_runner = BatchedRunner(Walk(), gpomdp_learner(3), runs=3, episodes=8, seed=5, block=16, compile=True)
    compiled = compiled_runner.run()
    assert compiled.steps == eager.steps
    torch.testing.assert_close(
        compiled_runner.learners[0].actor.policy.mean.K,
        eager_runner.learners[0].actor.policy.mean.K,
        rtol=1e-9,
        atol=1e-12,
    )
    probe = BatchedRunner(Walk(), gpomdp_learner(3), runs=3, episodes=8, seed=5, block=16)
    probe.compiled, probe._lrs = True, [[0.05]]
    explained = torch._dynamo.explain(probe._transition)(torch.rand(3, 2))
    assert explained.graph_count == 1 and explained.graph_break_count == 0


class Countdown:
    """A fixed-length episode: the start state is the number of steps it lasts (1..20, from the start
    uniform); actions are ignored, so every env's episode lengths follow from its stream alone."""

    start_uniforms = 1
    state_keys = ("x",)

    def start_states(self, u):
        x = (u * 20).ceil()
        return TensorDict({"x": x, "observation": x.clone()}, x.shape[:-1])

    def transition(self, td):
        x = td["x"] - 1
        done = x <= 0
        return TensorDict(
            {
                "x": x,
                "observation": x.clone(),
                "reward": -torch.ones_like(x),
                "terminated": done,
                "truncated": torch.zeros_like(done),
                "done": done,
            },
            td.batch_size,
        )


class Still(torch.nn.Module):
    n_uniforms = 1

    def sample_from_uniforms(self, td, u):
        return td.set("action", torch.zeros_like(u))


def test_episodes_of_several_envs_are_numbered_in_the_order_they_start():
    envs, episodes = 6, 60
    r = BatchedRunner(Countdown(), Learner(Still()), runs=1, envs=envs, episodes=episodes, seed=3, block=16)
    curve = r.run().curves[0].tolist()
    # env m of that run draws from stream element m, as run m of one-env runs does: its episode lengths
    lengths = BatchedRunner(Countdown(), Learner(Still()), runs=envs, episodes=episodes, seed=3, block=16).run().curves
    starts = [(sum(lengths[m, :k].tolist()), m, lengths[m, k].item()) for m in range(envs) for k in range(episodes)]
    assert curve == [length for *_, length in sorted(starts)[:episodes]]
    # the first slots are every env's first episode: not biased towards short ones
    assert curve[:envs] == lengths[:, 0].tolist()


def test_compiled_tabular_ql_is_one_graph_and_gives_the_eager_table():
    """QL's sparse step is added in the graph as (index, value) pairs (index_add_) when compiled; eager SGD on the
    sparse gradient gives the same table."""
    eager_runner, _ = _run(2, envs=3, episodes=6)
    compiled_runner = BatchedRunner(Walk(), ql_learner(2), runs=2, episodes=6, seed=5, envs=3, block=16, compile=True)
    compiled_runner.run()
    torch.testing.assert_close(
        compiled_runner.learners[0].actor.ql.table, eager_runner.learners[0].actor.ql.table, rtol=1e-12, atol=1e-12
    )
    probe = BatchedRunner(Walk(), ql_learner(2), runs=2, episodes=6, seed=5, envs=3, block=16)
    probe.compiled, probe._lrs = True, [[0.5]]
    explained = torch._dynamo.explain(probe._transition)(torch.rand(2, 3, 3))
    assert explained.graph_count == 1 and explained.graph_break_count == 0


def _read_scalars(folder):
    """``{name: [(step, value), ...]}`` from a CSVLogger experiment folder, read back as plain text."""
    out = {}
    for f in sorted((folder / "scalars").glob("*.csv")):
        rows = [line.split(",") for line in f.read_text().splitlines()]
        out[f.stem] = [(int(s), float(v)) for s, v in rows]
    return out


def _expected_log(step, metrics):
    """What the logger must hold at ``step``, from a fresh runner stopped there (numpy over its curves):
    per metric the mean over runs of each run's highest-numbered finished episode; episodes per run."""
    r = BatchedRunner(Walk(), gpomdp_learner(4), runs=4, episodes=30, seed=5, block=16, metrics=metrics)
    r.run(until_step=step, check_every=4)
    out = {}
    for name, c in r.metrics.items():
        c = c.numpy()
        last = [row[np.flatnonzero(~np.isnan(row))[-1]] for row in c if (~np.isnan(row)).any()]
        out[f"episode_{name}"] = float(np.mean(last)) if last else math.nan
    out["episodes_done"] = float(np.mean((~np.isnan(next(iter(r.metrics.values())).numpy())).sum(1)))
    return out


def test_csv_logger_holds_the_last_episodes_mean_and_the_curves_are_unchanged(tmp_path):
    from torchrl.record.loggers import CSVLogger

    metrics = {"steps": STEPS, "return": "reward"}

    def make():
        return BatchedRunner(Walk(), gpomdp_learner(4), runs=4, episodes=30, seed=5, block=16, metrics=metrics)

    plain = make().run(check_every=4)
    logger = CSVLogger("walk", log_dir=str(tmp_path))
    logged = make().run(check_every=4, logger=logger, log_every=8)
    for name in metrics:
        torch.testing.assert_close(logged.metrics[name], plain.metrics[name], rtol=0, atol=0)

    scalars = _read_scalars(tmp_path / "walk")
    assert set(scalars) == {"episode_steps", "episode_return", "episodes_done", "steps_per_s"}
    steps = [s for s, _ in scalars["episodes_done"]]
    # at the run checks (every 4 steps) at least 8 steps apart, and once at the end
    want_steps = list(range(8, logged.steps + 1, 8))
    assert steps == want_steps + ([logged.steps] if want_steps[-1] != logged.steps else [])
    assert all(v > 0 for _, v in scalars["steps_per_s"])
    for k, step in enumerate(steps):
        want = _expected_log(step, metrics)
        for name, value in want.items():
            assert scalars[name][k][0] == step
            assert scalars[name][k][1] == pytest.approx(value, nan_ok=True), (name, step)
    assert scalars["episodes_done"][-1][1] == 30  # every run has its episodes at the end
    assert scalars["episode_return"][-1][1] == -scalars["episode_steps"][-1][1]  # reward -1 per step


def test_tensorboard_logger_gets_the_same_scalars(tmp_path):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator
    from torchrl.record.loggers import CSVLogger, TensorboardLogger

    def make():
        return BatchedRunner(Walk(), gpomdp_learner(3), runs=3, episodes=10, seed=5, block=16)

    make().run(check_every=4, logger=CSVLogger("csv", log_dir=str(tmp_path)), log_every=8)
    tb = TensorboardLogger("tb", log_dir=str(tmp_path))
    make().run(check_every=4, logger=tb, log_every=8)
    tb.experiment.flush()
    acc = EventAccumulator(str(tmp_path / "tb"))
    acc.Reload()
    csv = _read_scalars(tmp_path / "csv")
    for name in ("episode_steps", "episodes_done"):
        got = [(e.step, e.value) for e in acc.Scalars(name)]
        assert [s for s, _ in got] == [s for s, _ in csv[name]]
        np.testing.assert_allclose([v for _, v in got], [v for _, v in csv[name]], rtol=1e-6)


def test_logger_arguments_are_checked():
    r = BatchedRunner(Walk(), gpomdp_learner(2), runs=2, episodes=3, seed=5, block=16)
    with pytest.raises(ValueError, match="log_every"):
        r.run(logger=None, log_every=0)
    with pytest.raises(TypeError, match="logger"):
        r.run(logger=object())
