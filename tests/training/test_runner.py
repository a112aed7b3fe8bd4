"""The batched runner on a toy task with a toy online learner (a logistic policy on a 1-D walk
trained by the online GPOMDP rule, eqs. 2.25-2.26, analytic score)."""

import numpy as np
import pytest
import torch

from auv_torchrl.training.runner import BatchedRunner


class Walk:
    """x' = x + 0.1 a, a in {-1, +1}; ends when |x| >= 1; reward -1 per step."""

    max_steps = 30
    start_uniforms = 1

    def start_states(self, u):
        return u - 0.5  # [k, 1] uniform in (-0.5, 0.5)

    def transition(self, x, a):
        nx = x + 0.1 * a[..., None]
        return nx, -torch.ones_like(x), nx.abs() >= 1.0


class Logistic:
    """pi(+1 | x) = sigmoid(theta x); one theta per run, shared by its envs."""

    n_uniforms = 1

    def __init__(self, runs, lmbda=0.9, alpha=0.05):
        self.theta = torch.zeros(runs, 1, dtype=torch.float64)
        self.z = torch.zeros(runs, 1, dtype=torch.float64)
        self.lmbda, self.alpha = lmbda, alpha

    def act(self, x, u):
        p = torch.sigmoid(self.theta * x[..., 0])
        return torch.where(u[..., 0] < p, 1.0, -1.0)

    def update(self, x, a, r, nx, term, done, active):
        p = torch.sigmoid(self.theta * x[..., 0])
        score = ((a + 1) / 2 - p) * x[..., 0]  # d log pi / d theta
        self.z = self.lmbda * self.z + score.sum(1, keepdim=True)
        self.theta = self.theta + active[:, None] * self.alpha * r.sum(1, keepdim=True) * self.z
        self.z = torch.where(done.any(1, keepdim=True), 0.0, self.z)

    def state_dict(self):
        return {"theta": self.theta.clone(), "z": self.z.clone()}

    def load_state_dict(self, s):
        self.theta, self.z = s["theta"].clone(), s["z"].clone()


def _run(runs, first_run=0, episodes=40, envs=1, **kw):
    r = BatchedRunner(Walk(), Logistic(runs), runs=runs, episodes=episodes, seed=5, envs=envs,
                      first_run=first_run, block=16)
    return r, r.run(**kw)


def test_every_episode_recorded_and_lengths_are_valid():
    _, res = _run(4)
    c = res.curves.numpy()
    assert res.finished and np.isfinite(c).all()
    # from |x| < 0.5 in steps of 0.1 the walk needs at least 6 steps to reach |x| >= 1
    assert c.min() >= 6 and c.max() <= Walk.max_steps and np.all(c == np.round(c))


def test_run_alone_equals_run_in_batch():
    _, batch = _run(8)
    _, alone = _run(1, first_run=3)
    torch.testing.assert_close(alone.curves[0], batch.curves[3], rtol=0, atol=0)


def test_run_alone_equals_run_in_batch_with_several_envs_per_run():
    _, batch = _run(5, envs=3)
    _, alone = _run(1, first_run=2, envs=3)
    torch.testing.assert_close(alone.curves[0], batch.curves[2], rtol=0, atol=0)


def test_each_run_stops_at_exactly_its_episodes():
    # with 3 envs per run several episodes end together; those beyond the budget are dropped
    r, res = _run(3, episodes=10, envs=3)
    assert r.ep_count.tolist() == [10, 10, 10] and torch.isfinite(res.curves).all()


@pytest.mark.parametrize("envs", [1, 3])
def test_interrupted_and_resumed_equals_uninterrupted(tmp_path, envs):
    _, full = _run(4, envs=envs)
    ck = tmp_path / "ck.pt"
    _, part = _run(4, envs=envs, checkpoint=ck, until_step=123, checkpoint_every=50)
    assert not part.finished and part.steps == 123
    r2 = BatchedRunner(Walk(), Logistic(4), runs=4, episodes=40, seed=5, envs=envs, block=16)
    rest = r2.run(checkpoint=ck, resume=True)
    assert rest.finished and rest.steps == full.steps
    torch.testing.assert_close(rest.curves, full.curves, rtol=0, atol=0)
    torch.testing.assert_close(r2.learner.theta, _run(4, envs=envs)[0].learner.theta, rtol=0, atol=0)


@pytest.mark.parametrize("envs", [1, 3])
def test_checkpoint_from_before_start_order_numbering(tmp_path, envs):
    # such checkpoints lack the start-order state: with one env per run it follows from the episode count
    ck = tmp_path / "ck.pt"
    _run(4, envs=envs, checkpoint=ck, until_step=123)
    state = torch.load(ck, weights_only=False)
    del state["ep_slot"], state["n_started"]
    torch.save(state, ck)
    r2 = BatchedRunner(Walk(), Logistic(4), runs=4, episodes=40, seed=5, envs=envs, block=16)
    if envs > 1:
        with pytest.raises(ValueError, match="completion"):
            r2.run(checkpoint=ck, resume=True)
    else:
        torch.testing.assert_close(r2.run(checkpoint=ck, resume=True).curves, _run(4)[1].curves, rtol=0, atol=0)


def test_resume_refuses_another_configuration(tmp_path):
    ck = tmp_path / "ck.pt"
    _run(2, checkpoint=ck, until_step=10)
    r = BatchedRunner(Walk(), Logistic(2), runs=2, episodes=40, seed=6, block=16)
    with pytest.raises(ValueError, match="configuration"):
        r.run(checkpoint=ck, resume=True)


@pytest.mark.parametrize("kw, msg", [({"runs": 0}, "runs"), ({"metric": "reward"}, "metric"),
                                     ({"block": 5000}, "block")])
def test_bad_arguments_raise(kw, msg):
    args = {"runs": 2, "episodes": 3} | kw
    with pytest.raises(ValueError, match=msg):
        BatchedRunner(Walk(), Logistic(2), **args)


class Countdown:
    """A fixed-length episode: the start state is the number of steps it lasts (1..20, from the start
    uniform); actions are ignored, so every env's episode lengths follow from its stream alone."""

    max_steps = 50
    start_uniforms = 1

    def start_states(self, u):
        return (u * 20).ceil()

    def transition(self, x, a):
        return x - 1, -torch.ones_like(x), x <= 1


class Idle:
    n_uniforms = 1

    def act(self, x, u):
        return torch.zeros(x.shape[:-1])

    def update(self, *transition):
        pass

    def state_dict(self):
        return {}

    def load_state_dict(self, s):
        pass


def test_episodes_of_several_envs_are_numbered_in_the_order_they_start():
    envs, episodes = 6, 60
    r = BatchedRunner(Countdown(), Idle(), runs=1, envs=envs, episodes=episodes, seed=3, block=16)
    curve = r.run().curves[0].tolist()
    # env m of that run draws from stream element m, as run m of one-env runs does: its episode lengths
    lengths = BatchedRunner(Countdown(), Idle(), runs=envs, episodes=episodes, seed=3, block=16).run().curves
    starts = [(sum(lengths[m, :k].tolist()), m, lengths[m, k].item()) for m in range(envs) for k in range(episodes)]
    assert curve == [length for *_, length in sorted(starts)[:episodes]]
    # the first slots are every env's first episode: not biased towards short ones
    assert curve[:envs] == lengths[:, 0].tolist()
