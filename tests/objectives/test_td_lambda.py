"""TDLambdaLoss (Algorithm 1) against the exact LQR value function, its online form and eqs. 2.16-2.17 by hand."""

import pytest
import torch

from auv_torchrl.modules import QuadraticFeatures
from auv_torchrl.objectives.td_lambda import TDLambdaLoss
from tests.objectives import lqr
from tests.objectives import lqr_exact as ex

SIGMA2, GAMMA = 0.25, 0.9


def test_the_exact_truths_agree_with_each_other():
    """Sanity of the truths: scipy's Lyapunov V against the differentiable Kronecker one, and the
    compatible weights against (1 - gamma) F^-1 dJ/dK with F = E_stat[score score^T] = S / sigma^2."""
    K = lqr.K0.reshape(2)
    S = ex.stationary_cov(K, SIGMA2)
    v = ex.v_features(K, SIGMA2, GAMMA)
    J = ex.discounted_return(lqr.K0, SIGMA2, GAMMA, S)
    torch.testing.assert_close(J, v[0] * S[0, 0] + v[1] * S[0, 1] + v[2] * S[1, 1] + v[3])
    ng = (1 - GAMMA) * SIGMA2 * torch.linalg.solve(S, ex.discounted_gradient(K, SIGMA2, GAMMA))
    torch.testing.assert_close(ng, ex.compatible_w(K, SIGMA2, GAMMA))
    K_opt = ex.lqr_gain(GAMMA)
    assert ex.discounted_gradient(K_opt, SIGMA2, GAMMA).abs().max() < 1e-8
    assert ex.compatible_w(K_opt, SIGMA2, GAMMA).abs().max() < 1e-8


def per_run_update(loss, td):
    (g,) = torch.autograd.grad(loss(td)["loss_value"], [loss.critic.weight])
    return -g


@pytest.mark.parametrize("lmbda", [0.0, 0.8])
def test_the_exact_value_function_is_the_fixed_point(lmbda):
    """E[sum_t delta_t e_t] = 0 at V = V^pi (E[delta_t | past] = 0), for any lmbda: z-test of the per-run
    updates over 4000 independent runs from the stationary law; at 1.2 V^pi it fails."""
    n, T = 4000, 20
    K = lqr.K0.reshape(2)
    _, td = ex.stationary_batch(n, T, K, SIGMA2)
    loss = TDLambdaLoss(QuadraticFeatures(2), (n,), lmbda=lmbda, gamma=GAMMA, dtype=torch.float64)
    v_true = ex.v_features(K, SIGMA2, GAMMA)
    with torch.no_grad():
        loss.critic.weight.copy_(v_true.expand(n, 4))
    z = ex.z_scores(per_run_update(loss, td), torch.zeros(4, dtype=torch.float64))
    assert z.abs().max() < 4.5, z
    with torch.no_grad():
        loss.critic.weight.copy_((1.2 * v_true).expand(n, 4))
    assert ex.z_scores(per_run_update(loss, td), torch.zeros(4, dtype=torch.float64)).abs().max() > 10


def test_online_steps_follow_algorithm_1_by_hand_and_add_up_to_the_batch_form():
    n, T, lm, gm = 3, 15, 0.7, 0.9
    td = ex.random_batch(n, T, seed=1)
    loss = TDLambdaLoss(QuadraticFeatures(2), (n,), lmbda=lm, gamma=gm, dtype=torch.float64)
    with torch.no_grad():
        loss.critic.weight.copy_(torch.randn(n, 4, dtype=torch.float64))
    v = loss.critic.weight.detach().clone()
    feats = QuadraticFeatures(2)
    batch = per_run_update(loss, td)
    online, e, ended = torch.zeros_like(v), torch.zeros_like(v), torch.zeros(n, dtype=torch.bool)
    for t in range(T):
        step = td[:, t]
        phi, phin = feats(step["observation"]), feats(step["next", "observation"])
        nxt = (phin * v).sum(-1) * ~step["next", "terminated"].squeeze(-1)
        delta = step["next", "reward"].squeeze(-1) + gm * nxt - (phi * v).sum(-1)  # d)
        start = ended | step["is_init"].squeeze(-1)
        e = torch.where(start.unsqueeze(-1), 0.0, gm * lm * e) + phi  # e), g)
        (g,) = torch.autograd.grad(loss.online_step(step)["loss_value"], [loss.critic.weight])
        torch.testing.assert_close(-g, delta.unsqueeze(-1) * e)  # f)
        torch.testing.assert_close(loss.trace, e)
        online += -g
        ended = step["next", "done"].squeeze(-1)
    # the batch form starts its traces at 0 and cuts them at the same episode ends
    fresh = TDLambdaLoss(QuadraticFeatures(2), (n,), lmbda=lm, gamma=gm, dtype=torch.float64)
    fresh.load_state_dict(
        {
            **loss.state_dict(),
            "eligibility.trace_0": torch.zeros_like(v),
            "episode_ended": torch.zeros(n, dtype=torch.bool),
        }
    )
    total = torch.zeros_like(v)
    for t in range(T):
        total += -torch.autograd.grad(fresh.online_step(td[:, t])["loss_value"], [fresh.critic.weight])[0]
    torch.testing.assert_close(batch, total)


def test_input_unchanged_gradient_reaches_the_critic_and_bad_input_raises():
    n, T = 2, 6
    td = ex.random_batch(n, T, seed=2)
    before = td.clone()
    loss = TDLambdaLoss(QuadraticFeatures(2), (n,), lmbda=0.5, gamma=0.9, dtype=torch.float64)
    out = loss(td)
    assert (td == before).all()
    out["loss_value"].backward()
    assert loss.critic.weight.grad.abs().sum() > 0 and [p for p in loss.parameters()] == [loss.critic.weight]
    assert not out["td_error"].requires_grad and out["td_error"].shape == (n, T)
    assert TDLambdaLoss(QuadraticFeatures(2), (n,), 0.5, reduction="none")(td)["loss_value"].shape == (n, T)
    torch.testing.assert_close(loss(td.select(*loss.in_keys, strict=False))["loss_value"], out["loss_value"])
    loss.set_keys(reward="cost")
    with pytest.raises(ValueError, match="cost"):
        loss(td)
    bad = td.clone()
    bad["next", "observation"][0, 0, 0] = float("nan")
    with pytest.raises(ValueError, match="observation"):
        TDLambdaLoss(QuadraticFeatures(2), (n,), 0.5)(bad)
    with pytest.raises(ValueError, match="tensordict: expected batch"):
        loss.online_step(td)
    with pytest.raises(ValueError, match="lmbda"):
        TDLambdaLoss(QuadraticFeatures(2), (n,), lmbda=1.5)
    with pytest.raises(ValueError, match="reduction"):
        TDLambdaLoss(QuadraticFeatures(2), (n,), reduction="max")
    with pytest.raises(ValueError, match="critic_features"):
        TDLambdaLoss(torch.nn.Identity(), (n,))
