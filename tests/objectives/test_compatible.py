"""CompatibleLoss (Algorithm 5) against the exact LQR value function, compatible weights and policy gradient."""

import pytest
import torch

from auv_torchrl.modules import QuadraticFeatures
from auv_torchrl.objectives.compatible import CompatibleLoss
from tests.objectives import lqr
from tests.objectives import lqr_exact as ex

SIGMA2, GAMMA = 0.25, 0.9


def setup(n, T, lmbda, scale=1.0):
    K = lqr.K0.reshape(2)
    actor, td = ex.stationary_batch(n, T, K, SIGMA2)
    loss = CompatibleLoss(actor, QuadraticFeatures(2), gamma=GAMMA, lmbda=lmbda)
    with torch.no_grad():
        loss.v.copy_(scale * ex.v_features(K, SIGMA2, GAMMA).expand(n, 4))
        loss.w.copy_(scale * ex.compatible_w(K, SIGMA2, GAMMA).expand(n, 2))
    return actor, loss, td


def critic_updates(loss, td):
    return -torch.cat(torch.autograd.grad(loss(td)["loss_value"], [loss.v, loss.w]), -1)


@pytest.mark.parametrize("lmbda", [0.0, 0.6])
def test_exact_value_and_compatible_weights_are_the_critics_fixed_point(lmbda):
    """Q - V = score . w* + (a part orthogonal to every feature: -M (e^2 - sigma^2)), so [V^pi, w*] zeroes
    the expected TD update for any lmbda; w* = (1 - gamma) F^-1 dJ/dK is the natural gradient
    (``test_the_exact_truths_agree_with_each_other``). z-test over 4000 runs; at 1.2 [v*, w*] it fails."""
    n, T = 4000, 20
    _, loss, td = setup(n, T, lmbda)
    z = ex.z_scores(critic_updates(loss, td), torch.zeros(6, dtype=torch.float64))
    assert z.abs().max() < 4.5, z
    _, loss, td = setup(n, T, lmbda, scale=1.2)
    assert ex.z_scores(critic_updates(loss, td), torch.zeros(6, dtype=torch.float64)).abs().max() > 10


def test_expected_actor_update_at_the_compatible_weights_is_the_policy_gradient():
    """E[score score^T] w* = (1 - gamma) dJ/dK per stationary transition (Sutton et al. 2000, Theorem 2)."""
    n, T = 4000, 10
    actor, loss, td = setup(n, T, 0.0)
    (g,) = torch.autograd.grad(loss(td)["loss_actor"], [actor.policy.mean.K])
    truth = (1 - GAMMA) * ex.discounted_gradient(lqr.K0.reshape(2), SIGMA2, GAMMA)
    z = ex.z_scores(-g.reshape(n, 2) / T, truth)
    assert z.abs().max() < 4.5, z
    # the update itself: sum_t score_t (score_t . w)
    e = td["action"] - td["observation"] @ lqr.K0.T
    score = e * td["observation"] / SIGMA2
    torch.testing.assert_close(-g.reshape(n, 2), (score * (score * loss.w.detach()[:, None]).sum(-1, True)).sum(1))


def test_online_steps_add_up_to_the_batch_form():
    n, T = 3, 15
    actor = lqr.actor(n)
    td = ex.random_batch(n, T, seed=5, actor=actor)
    loss = CompatibleLoss(actor, QuadraticFeatures(2), gamma=0.9, lmbda=0.5)
    with torch.no_grad():
        loss.v.normal_()
        loss.w.normal_()
    params = [actor.policy.mean.K, loss.v, loss.w]
    out = loss(td)
    batch = torch.autograd.grad(out["loss_actor"] + out["loss_value"], params)
    online = [torch.zeros_like(p) for p in params]
    for t in range(T):
        o = loss.online_step(td[:, t])
        for acc, g in zip(online, torch.autograd.grad(o["loss_actor"] + o["loss_value"], params)):
            acc += g
    for b, o in zip(batch, online):
        torch.testing.assert_close(b, o)


def test_input_unchanged_gradients_reach_their_own_parameters_and_bad_input_raises():
    n, T = 2, 8
    actor = lqr.actor(n)
    td = ex.random_batch(n, T, seed=6, actor=actor)
    loss = CompatibleLoss(actor, QuadraticFeatures(2))
    with torch.no_grad():
        loss.w.fill_(0.3)
    before = td.clone()
    out = loss(td)
    assert (td == before).all()
    K = actor.policy.mean.K
    gK, gv, gw = torch.autograd.grad(out["loss_actor"], [K, loss.v, loss.w], allow_unused=True)
    assert gK.abs().sum() > 0 and gv is None and gw is None
    gK, gv, gw = torch.autograd.grad(out["loss_value"], [K, loss.v, loss.w], allow_unused=True)
    assert gK is None and gv.abs().sum() > 0 and gw.abs().sum() > 0
    CompatibleLoss(actor, QuadraticFeatures(2))(td.select(*loss.in_keys, strict=False))
    loss.set_keys(action="u")
    with pytest.raises(ValueError, match="u: missing"):
        loss(td)
    with pytest.raises(ValueError, match="critic_features"):
        CompatibleLoss(actor, torch.nn.Identity())
    with pytest.raises(ValueError, match="tensordict: expected batch"):
        CompatibleLoss(actor, QuadraticFeatures(2)).online_step(td)
