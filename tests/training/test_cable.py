"""The cable-tracking runner glue (6.2, 6.4): what each learner sees, the sub-policy scores
against autograd, the per-DoF returns against the runner's return."""

import math

import pytest
import torch

from auv_torchrl.envs.cable_tracking import CableTrackingEnv
from auv_torchrl.envs.cable_tracking.env import OBS_BOUNDS
from auv_torchrl.modules import GaussianHead, LinearGaussian, QuadraticFeatures
from auv_torchrl.training.cable import (Observed, SubPolicyLearners, barycentric_sub_policies,
                                        sub_policy_mesh)
from auv_torchrl.training.learners import OnlineNAC
from auv_torchrl.training.runner import BatchedRunner


class Recorder:
    """A learner that keeps what it was given and acts zero."""

    n_uniforms = 2

    def __init__(self):
        self.seen = []

    def act(self, obs, u):
        self.seen.append(obs)
        return torch.zeros(*obs.shape[:-1], 2)

    def update(self, obs, action, reward, next_obs, terminated, done, active):
        self.seen.append(next_obs)

    def state_dict(self):
        return {}

    def load_state_dict(self, state):
        pass


def test_observed_learner_sees_the_env_observation():
    env = CableTrackingEnv(batch_size=(3, 1), seed=0)
    td = env.reset()
    rec = Recorder()
    learner = Observed(rec)
    learner.act(td["state"], torch.rand(3, 1, 2))
    td["action"] = torch.zeros(3, 1, 2)
    nxt = env.step(td)["next"]
    learner.update(td["state"], td["action"], nxt["reward"], nxt["state"], nxt["terminated"], nxt["done"],
                   torch.ones(3, dtype=torch.bool))
    assert torch.equal(rec.seen[0], td["observation"]) and torch.equal(rec.seen[1], nxt["observation"])


@pytest.mark.parametrize("dof, bounds", [("sway", OBS_BOUNDS[2:]), ("yaw", OBS_BOUNDS[:2])])
def test_sub_policy_mesh_spans_its_observation_bounds(dof, bounds):
    mesh = sub_policy_mesh(dof, 2, 10, 1.0)
    for nodes, b in zip(mesh.nodes(), bounds):
        assert nodes.numel() == 11 and math.isclose(nodes[0], -b, rel_tol=1e-6) and math.isclose(nodes[-1], b, rel_tol=1e-6)
    assert mesh.values.shape == (2, 11, 11, 1) and mesh.values.abs().max() <= 1.0
    with pytest.raises(ValueError, match="dof"):
        sub_policy_mesh("surge", 2, 10, 1.0)


def test_sub_policy_means_route_observations_and_scores():
    # sway must see only (x_g, dx_g/dt) and yaw only (Theta, dTheta/dt); the scores match autograd
    means = barycentric_sub_policies(3, 4, 1.0)
    policy = GaussianHead(means, 0.1).double()
    obs = torch.rand(3, 5, 4, dtype=torch.float64) * 2 - 1
    swapped = obs.clone()
    swapped[..., :2] = torch.rand(3, 5, 2, dtype=torch.float64)
    assert torch.equal(means(obs)[..., 0], means(swapped)[..., 0])
    assert not torch.equal(means(obs)[..., 1], means(swapped)[..., 1])
    action = torch.randn(3, 5, 2, dtype=torch.float64)
    _, scores = policy.log_prob_and_score(obs, action)
    for n in range(3):
        for k in range(5):
            policy.zero_grad()
            policy.log_prob(obs, action)[n, k].backward()
            for p, s in zip(policy.parameters(), scores):
                assert torch.allclose(p.grad[n], s[n, k])


def test_sub_policy_learners_record_each_dof_return():
    # the per-DoF episode returns add up to the runner's return of the summed continuous reward
    def nac():
        actor = LinearGaussian(2, 1, 0.1, batch_shape=(3,), init_bound=1.0)
        return OnlineNAC(actor, QuadraticFeatures(2), lmbda=0.8, alpha=0.01, gamma=0.95, beta=0.9,
                         epsilon=math.pi / 180)

    learner = SubPolicyLearners(nac(), nac(), 3, 2)
    task = CableTrackingEnv(batch_size=(3, 1), reward="continuous")
    res = BatchedRunner(task, learner, runs=3, episodes=2, seed=1, metric="return").run()
    total = learner.curves["sway"] + learner.curves["yaw"]
    assert torch.allclose(total, res.curves, rtol=1e-5, atol=1e-4)
    assert not torch.equal(learner.curves["sway"], learner.curves["yaw"])
