"""NACLoss(noise_features=True): the exploration-noise features e^2 / sigma^2 - 1 beside the compatible ones make the
LSTD-Q critic exact on the linear-Gaussian LQR with a fixed sigma (the Lyapunov truth of ``lqr_exact``), where the
thesis's critic (compatible features only) steps with a biased mean under the forgetting of eq. 2.53."""

import math

import pytest
import torch
from tensordict import TensorDict

from auv_torchrl.modules import LinearGaussian, PolicyActor, QuadraticFeatures, SoftmaxHead
from auv_torchrl.objectives import LSTDQ, NACLoss
from tests.objectives import lqr_exact

GAMMA, SIGMA2 = 0.95, 0.25


def steps_at(K, noise_features, n=200, T=400, beta=0.9):
    """(w after every transition [n, T, 2], the actor's step w * stepped [n, T, 2], v at the end [n, 4]) of NACLoss
    (lambda 0.8, the thesis's forgetting and angle test) fed the stationary rollout of the fixed gain K (sigma
    fixed): no actor update, so every transition has the same policy and the truth is K's."""
    torch.manual_seed(0)
    actor, data = lqr_exact.stationary_batch(n, T, K.reshape(2), SIGMA2)
    assert not actor.policy.learn_sigma
    loss = NACLoss(actor, QuadraticFeatures(2), lmbda=0.8, gamma=GAMMA, beta=beta, noise_features=noise_features)
    ws, steps = [], []
    for t in range(T):
        out = loss(data[:, t])
        ws.append(out["w"])
        steps.append(out["w"] * out["stepped"].unsqueeze(-1))
    return torch.stack(ws, 1), torch.stack(steps, 1), out["v"]


@pytest.mark.parametrize("scale", [1.0, 0.7])
def test_noise_features_make_every_solution_the_exact_natural_gradient_and_value(scale):
    """Q(x, Kx + e) = V(x) + score . w - M (e^2 - sigma^2) exactly (``lqr_exact.compatible_w``): with the noise
    feature the critic represents it, every TD error vanishes (deterministic dynamics), so A^-1 b is the truth
    after the first few transitions, through the forgetting by beta, at the optimum (w = 0) and away from it."""
    K = lqr_exact.lqr_gain(GAMMA).reshape(1, 2) * scale
    w, step, v = steps_at(K, True, n=20, T=100)
    truth = lqr_exact.compatible_w(K, SIGMA2, GAMMA)
    torch.testing.assert_close(w[:, 20:], truth.expand_as(w[:, 20:]), rtol=1e-8, atol=1e-9)
    torch.testing.assert_close(v, lqr_exact.v_features(K, SIGMA2, GAMMA).expand_as(v), rtol=1e-8, atol=1e-9)
    if scale != 1.0:  # away from the optimum the angle test passes on every transition with the exact w
        torch.testing.assert_close(step[:, 20:], w[:, 20:])


def test_without_noise_features_the_mean_step_is_biased_towards_smaller_gains():
    """The thesis's critic on the same data: at the optimum K_gamma (true natural gradient 0) the mean actor step
    points away from it (towards smaller |K|), and at 0.7 K_gamma it is well below the true step, so NAC's fixed
    point is not K_gamma. ~6 and ~50 standard errors here (200 runs)."""
    K = lqr_exact.lqr_gain(GAMMA).reshape(1, 2)
    _, step, _ = steps_at(K, False)
    per_run = step[:, 50:].mean(1)
    z = lqr_exact.z_scores(per_run, torch.zeros(2, dtype=torch.float64))
    assert (K[0] < 0).all() and (z > 2).all() and z.norm() > 4.5, z  # K < 0: a positive step shrinks |K|
    _, step, _ = steps_at(0.7 * K, False)
    truth = lqr_exact.compatible_w(0.7 * K, SIGMA2, GAMMA)
    mean = step[:, 50:].mean((0, 1))
    assert (truth < 0).all() and (mean / truth < 0.5).all(), (mean, truth)


def test_noise_features_leave_the_actor_step_and_gate_on_w_and_default_is_the_thesis():
    n = 4
    actor = PolicyActor(LinearGaussian(4, 1, batch_shape=(n,)))
    loss = NACLoss(actor, QuadraticFeatures(4), noise_features=True)
    assert loss.lstdq.A.shape == (n, 11 + 4 + 1, 11 + 4 + 1) and loss.lstdq.w_prev.shape == (n, 1, 4)
    assert NACLoss(actor, QuadraticFeatures(4)).lstdq.A.shape == (n, 15, 15)  # off by default: Algorithm 10
    g = torch.Generator().manual_seed(0)
    td = TensorDict(
        {
            "observation": torch.randn(n, 4, generator=g) * 0.05,
            "next": {
                "observation": torch.randn(n, 4, generator=g) * 0.05,
                "reward": -torch.rand(n, 1, generator=g),
                "done": torch.zeros(n, 1, dtype=torch.bool),
                "terminated": torch.zeros(n, 1, dtype=torch.bool),
            },
        },
        [n],
    )
    actor(td)
    out = loss(td)
    assert out["w"].shape == (n, 4)
    e = td["action"] - td["observation"].unsqueeze(-2).matmul(actor.policy.K.detach().mT).squeeze(-2)
    # the feature enters z (= phi_hat at an episode's first transition) after phi and the score
    torch.testing.assert_close(loss.lstdq.z[:, -1], (e.square() / 0.1 - 1).squeeze(-1).double(), rtol=1e-5, atol=1e-6)


def test_bad_input_raises():
    with pytest.raises(TypeError, match="noise_features"):
        NACLoss(PolicyActor(SoftmaxHead(torch.nn.Linear(2, 3))), QuadraticFeatures(2), noise_features=True)
    with pytest.raises(ValueError, match="learns sigma"):
        NACLoss(
            PolicyActor(LinearGaussian(2, 1, sigma2=0.25, learn_sigma=True)), QuadraticFeatures(2), noise_features=True
        )
    with pytest.raises(ValueError, match="n_noise"):
        LSTDQ(3, 2, n_noise=-1)
    core = LSTDQ(3, 2, (2,), n_noise=1)
    x, flags = torch.zeros(2, 3), torch.zeros(2, dtype=torch.bool)
    with pytest.raises(ValueError, match="noise"):
        core.accumulate(x, x, torch.zeros(2, 2), torch.zeros(2), flags, flags)  # missing
    with pytest.raises(ValueError, match="noise: expected shape"):
        core.accumulate(x, x, torch.zeros(2, 2), torch.zeros(2), flags, flags, torch.zeros(2, 2))
    with pytest.raises(ValueError, match="noise"):
        LSTDQ(3, 2, (2,)).accumulate(x, x, torch.zeros(2, 2), torch.zeros(2), flags, flags, torch.zeros(2, 1))
    with pytest.raises(ValueError, match="noise"):
        core.accumulate(x, x, torch.zeros(2, 2), torch.zeros(2), flags, flags, torch.full((2, 1), math.nan))
