"""The runner's online learners against the project's losses (same algorithm, other code paths),
autograd, and the batch properties (independence of runs, checkpoint/resume)."""

import math

import pytest
import torch
from tensordict import TensorDict

from auv_torchrl.envs.cartpole import CartPoleEnv
from auv_torchrl.envs.mountain_car import MountainCarEnv
from auv_torchrl.modules import ANN, LinearGaussian, PolicyActor, QuadraticFeatures, SoftmaxHead
from auv_torchrl.objectives.gpomdp import GPOMDPLoss
from auv_torchrl.objectives.nac import NACLoss
from auv_torchrl.training.learners import OnlineGPOMDP, OnlineNAC, OnlineQLearning, softmax_ann_score
from auv_torchrl.training.runner import BatchedRunner, init_streams
from auv_torchrl.value import QLearning

NAC_KW = dict(lmbda=0.8, alpha=0.01, gamma=0.95, beta=0.9, epsilon=math.pi / 180)


def _ann(runs, first_run=0, dtype=torch.float64):
    return SoftmaxHead(ANN(2, 10, 3, batch_shape=(runs,), streams=init_streams(runs, 0, first_run), dtype=dtype))


def _gauss(runs, first_run=0, dtype=torch.float64):
    return LinearGaussian(4, 1, batch_shape=(runs,), init_bound=1.0, streams=init_streams(runs, 0, first_run),
                          dtype=dtype)


def test_softmax_ann_score_equals_autograd():
    head = _ann(5)
    obs, a = torch.randn(5, 1, 2, dtype=torch.float64), torch.randint(0, 3, (5, 1))
    head.log_prob(obs, a).sum().backward()
    for p, s in zip(head.parameters(), softmax_ann_score(head, obs, a)):
        torch.testing.assert_close(s.sum(1), p.grad)


@pytest.mark.parametrize("make, env", [(_ann, MountainCarEnv(dtype=torch.float64)),
                                       (_gauss, CartPoleEnv(dtype=torch.float64))])
def test_online_gpomdp_equals_the_loss_online_step(make, env):
    # same transitions through OnlineGPOMDP and through GPOMDPLoss.online_step + SGD(lr=alpha)
    ours, theirs = make(3), make(3)
    learner = OnlineGPOMDP(ours, lmbda=0.9, alpha=0.05)
    loss = GPOMDPLoss(PolicyActor(theirs), lmbda=0.9)
    opt = torch.optim.SGD(theirs.parameters(), lr=0.05)
    g = torch.Generator().manual_seed(0)
    obs = env.start_states(torch.rand(3, 1, env.obs_dim, generator=g, dtype=torch.float64))
    for t in range(12):
        action = learner.act(obs, torch.rand(3, 1, 1, generator=g, dtype=torch.float64))
        nxt, r, term = env.transition(obs, action)
        done = term[..., 0] | torch.tensor(t == 5)  # an episode boundary in the middle
        td = TensorDict({"observation": obs[:, 0], "action": action[:, 0],
                         ("next", "reward"): r[:, 0], ("next", "done"): done[:, :1]}, batch_size=[3])
        loss.online_step(td)["loss_objective"].backward()
        opt.step()
        opt.zero_grad()
        learner.update(obs, action, r[..., 0], nxt, term[..., 0], done, torch.ones(3, dtype=torch.bool))
        for p, q in zip(ours.parameters(), theirs.parameters()):
            torch.testing.assert_close(p, q)
        obs = nxt


@pytest.mark.parametrize("options", [{}, {"lag": 5, "solver": "lu"}])
def test_online_nac_follows_the_nac_loss(options):
    env = CartPoleEnv(dtype=torch.float64)
    ours, theirs = _gauss(3), _gauss(3)
    learner = OnlineNAC(ours, QuadraticFeatures(4), **NAC_KW, **options)
    loss = NACLoss(PolicyActor(theirs), QuadraticFeatures(4), **{k: v for k, v in NAC_KW.items() if k != "alpha"},
                   **options)
    opt = torch.optim.SGD(theirs.parameters(), lr=NAC_KW["alpha"])
    g = torch.Generator().manual_seed(2)
    obs = env.start_states(torch.rand(3, 1, 4, generator=g, dtype=torch.float64))
    for t in range(40):
        action = learner.act(obs, torch.rand(3, 1, 1, generator=g, dtype=torch.float64))
        nxt, r, term = env.transition(obs, action)
        td = TensorDict({"observation": obs[:, 0], "action": action[:, 0], ("next", "observation"): nxt[:, 0],
                         ("next", "reward"): r[:, 0], ("next", "done"): term[:, 0],
                         ("next", "terminated"): term[:, 0]}, batch_size=[3])
        out = loss(td)
        out["loss_actor"].backward()
        opt.step()
        opt.zero_grad()
        learner.update(obs, action, r[..., 0], nxt, term[..., 0], term[..., 0], torch.ones(3, dtype=torch.bool))
        torch.testing.assert_close(ours.K, theirs.K, rtol=1e-5, atol=1e-7)
        obs = torch.where(term, env.start_states(torch.rand(3, 1, 4, generator=g, dtype=torch.float64)), nxt)
    assert learner.stepped.sum() > 0  # the actor did move


def _runner(kind, runs, first_run=0, episodes=8):
    if kind == "gpomdp":
        learner, env, metric = OnlineGPOMDP(_ann(runs, first_run, torch.float32), 0.98, 0.1), MountainCarEnv(), "steps"
    elif kind == "nac":
        learner = OnlineNAC(_gauss(runs, first_run, torch.float32), QuadraticFeatures(4), **NAC_KW)
        env, metric = CartPoleEnv(), "return"
    else:
        ql = QLearning(batch_shape=(runs,), streams=init_streams(runs, 0, first_run, block=81000))
        learner, env, metric = OnlineQLearning(ql), MountainCarEnv(), "steps"
    return BatchedRunner(env, learner, runs=runs, episodes=episodes,
                         seed=3, first_run=first_run, metric=metric,
                         envs=3 if kind == "qlearning" else 1, block=32)


@pytest.mark.parametrize("kind", ["gpomdp", "nac", "qlearning"])
def test_run_alone_equals_the_same_run_among_others(kind):
    batch = _runner(kind, 5).run()
    alone = _runner(kind, 1, first_run=3).run()
    torch.testing.assert_close(alone.curves[0], batch.curves[3], rtol=0, atol=0)


@pytest.mark.parametrize("kind", ["gpomdp", "nac", "qlearning"])
def test_interrupted_and_resumed_equals_uninterrupted(kind, tmp_path):
    full = _runner(kind, 2).run()
    ck = tmp_path / "ck.pt"
    _runner(kind, 2).run(checkpoint=ck, until_step=full.steps // 2)
    resumed = _runner(kind, 2).run(checkpoint=ck, resume=True)
    torch.testing.assert_close(resumed.curves, full.curves, rtol=0, atol=0)


def test_finished_qlearning_runs_stop_learning():
    ql = QLearning(batch_shape=(2,), streams=init_streams(2, 0, block=81000))
    learner = OnlineQLearning(ql)
    before = ql.table.clone()
    obs = torch.tensor([[[-0.5, 0.0]], [[-0.5, 0.0]]])
    a = torch.zeros(2, 1, dtype=torch.long)
    learner.update(obs, a, -torch.ones(2, 1), obs, torch.zeros(2, 1, dtype=torch.bool), None,
                   torch.tensor([True, False]))
    assert not torch.equal(ql.table[0], before[0]) and torch.equal(ql.table[1], before[1])


def test_policy_gradient_learners_take_one_env_per_run():
    learner = OnlineGPOMDP(_ann(2, dtype=torch.float32), 0.9, 0.1)
    with pytest.raises(ValueError, match="one env per run"):
        learner.act(torch.zeros(2, 3, 2), torch.rand(2, 3, 1))


def test_gaussian_actions_stay_finite_when_a_float32_uniform_rounds_to_one():
    learner = OnlineGPOMDP(_gauss(2, dtype=torch.float32), 0.9, 0.01)
    a = learner.act(torch.zeros(2, 1, 4), torch.tensor([[[1.0]], [[0.0]]]))
    assert torch.isfinite(a).all() and a[0, 0, 0] > 0 > a[1, 0, 0]


def test_gaussian_learners_draw_one_uniform_per_action_dim():
    """A 2-D Gaussian policy explores each action dim with its own noise (no shared draw)."""
    policy = LinearGaussian(4, 2, sigma2=0.1, batch_shape=(3,))
    for learner in (OnlineGPOMDP(policy, 0.9, 0.01),
                    OnlineNAC(policy, QuadraticFeatures(4), lmbda=0.8, alpha=0.01, gamma=0.95, beta=0.9, epsilon=0.01)):
        assert learner.n_uniforms == 2
        u = torch.tensor([0.1, 0.9]).expand(3, 1, 2)
        noise = learner.act(torch.zeros(3, 1, 4), u)  # mean 0: the action is the noise
        assert torch.all(noise[..., 0] < 0) and torch.all(noise[..., 1] > 0)
    assert OnlineGPOMDP(SoftmaxHead(ANN(2, 10, 3, batch_shape=(3,))), 0.98, 0.1).n_uniforms == 1
