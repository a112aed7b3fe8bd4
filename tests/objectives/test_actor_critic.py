"""ActorCriticLoss / TracedActorCriticLoss (Algorithms 7, 8) against the exact LQR policy gradient and optimum."""

import pytest
import torch

from auv_torchrl.modules import QuadraticFeatures
from auv_torchrl.objectives.actor_critic import ActorCriticLoss, TracedActorCriticLoss
from auv_torchrl.objectives.td_lambda import TDLambdaLoss
from tests.objectives import lqr
from tests.objectives import lqr_exact as ex

SIGMA2, GAMMA = 0.25, 0.9


def actor_updates(K, lmbda, n=4000, T=20):
    """Per-run, per-transition actor updates [n, 2] with the critic at the exact V of K, stationary starts."""
    actor, td = ex.stationary_batch(n, T, K, SIGMA2)
    loss = TracedActorCriticLoss(actor, QuadraticFeatures(2), lmbda=lmbda, gamma=GAMMA)
    with torch.no_grad():
        loss.td.critic.weight.copy_(ex.v_features(K, SIGMA2, GAMMA).expand(n, 4))
    (g,) = torch.autograd.grad(loss(td)["loss_actor"], [actor.policy.mean.K])
    return -g.reshape(n, 2) / T


@pytest.mark.parametrize("lmbda", [0.0, 0.7])
def test_expected_actor_update_with_the_exact_critic_is_the_policy_gradient(lmbda):
    """E[delta_t z_{t+1}] = E_stat[score A] = (1 - gamma) dJ/dK (later deltas have zero mean given the past), J
    the discounted return from the stationary law: Lyapunov truth differentiated by autograd; z-test over
    4000 runs. lmbda = 0 is Algorithm 7, 0.7 Algorithm 8."""
    K = lqr.K0.reshape(2)
    truth = (1 - GAMMA) * ex.discounted_gradient(K, SIGMA2, GAMMA)
    z = ex.z_scores(actor_updates(K, lmbda), truth)
    assert z.abs().max() < 4.5, z
    assert ex.z_scores(actor_updates(K, lmbda), torch.zeros(2, dtype=torch.float64)).abs().max() > 10


def test_the_actors_fixed_point_is_the_discounted_lqr_optimum():
    """At the DARE gain K*_gamma (exact critic) the expected update vanishes; it is the optimum of the
    discounted return the actor-critic climbs."""
    K = ex.lqr_gain(GAMMA).reshape(2)
    z = ex.z_scores(actor_updates(K, 0.0), torch.zeros(2, dtype=torch.float64))
    assert z.abs().max() < 4.5, z


def test_critic_is_td0_and_online_steps_add_up_to_the_batch_form():
    n, T = 3, 15
    actor = lqr.actor(n)
    td = ex.random_batch(n, T, seed=3, actor=actor)
    loss = ActorCriticLoss(actor, QuadraticFeatures(2), gamma=0.9, lmbda=0.6)
    with torch.no_grad():
        loss.td.critic.weight.copy_(torch.randn(n, 4, dtype=torch.float64))
    td0 = TDLambdaLoss(QuadraticFeatures(2), (n,), 0.0, 0.9, dtype=torch.float64)
    td0.load_state_dict(loss.td.state_dict())
    out = loss(td)
    torch.testing.assert_close(out["loss_value"], td0(td)["loss_value"])
    params = [actor.policy.mean.K, loss.td.critic.weight]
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
    td = ex.random_batch(n, T, seed=4, actor=actor)
    before = td.clone()
    loss = ActorCriticLoss(actor, QuadraticFeatures(2), gamma=0.9)
    out = loss(td)
    assert (td == before).all()
    K, v = actor.policy.mean.K, loss.td.critic.weight
    gK, gv = torch.autograd.grad(out["loss_actor"], [K, v], allow_unused=True)
    assert gK.abs().sum() > 0 and gv is None  # the actor's step does not move the critic
    gK, gv = torch.autograd.grad(out["loss_value"], [K, v], allow_unused=True)
    assert gK is None and gv.abs().sum() > 0
    assert set(map(id, loss.critic_parameters())) == {id(v)}
    ActorCriticLoss(actor, QuadraticFeatures(2))(td.select(*loss.in_keys, strict=False))
    loss.set_keys(reward="cost")
    with pytest.raises(ValueError, match="cost"):
        loss(td)
    with pytest.raises(ValueError, match="reduction"):
        ActorCriticLoss(actor, QuadraticFeatures(2), reduction="max")
    with pytest.raises(ValueError, match="tensordict: expected batch"):
        ActorCriticLoss(actor, QuadraticFeatures(2)).online_step(td)
