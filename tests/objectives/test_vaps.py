"""VAPSLoss (Algorithm 9): the policy-search end against GPOMDP and the exact LQR gradient, the value end's
fixed point against the least-squares Bellman-residual minimiser (scipy), eqs. 2.44-2.47 by hand."""

import pytest
import scipy.linalg
import torch

from auv_torchrl.modules import QuadraticFeatures
from auv_torchrl.objectives import GPOMDPLoss
from auv_torchrl.objectives.vaps import VAPSLoss
from tests.objectives import lqr
from tests.objectives import lqr_exact as ex


def with_next_actions(actor, td):
    """SARSA's a_{t+1}: the next transition's action inside the batch, a fresh draw at its end."""
    with torch.no_grad():
        actor(td)
        nxt = actor(td["next"].select("observation").clone())["action"]
    nxt[:, :-1] = td["action"][:, 1:]
    td["next", "action"] = nxt
    return td


def test_beta_one_is_gpomdp_on_gamma_r_minus_b_and_unbiased():
    """e = b - gamma r: theta moves by (gamma r - b) z, GPOMDP's update on that reward; with lmbda = 1 over
    whole episodes its mean is gamma dJ/dK (a constant b adds nothing in expectation). z-test, 20000 runs."""
    n, T, sigma2, gamma, b = 20000, 8, 0.25, 0.9, 2.0
    actor = lqr.actor(n, sigma2)
    td = lqr.rollout(actor, n, T)
    loss = VAPSLoss(actor, QuadraticFeatures(3), beta=1.0, baseline=b, gamma=gamma, lmbda=1.0)
    (g,) = torch.autograd.grad(loss(td)["loss_actor"], [actor.policy.mean.K])
    shifted = td.clone()
    shifted["next", "reward"] = gamma * td["next", "reward"] - b
    (g_gpomdp,) = torch.autograd.grad(GPOMDPLoss(actor, 1.0)(shifted)["loss_actor"], [actor.policy.mean.K])
    torch.testing.assert_close(g, g_gpomdp)
    z = ex.z_scores(-g.reshape(n, 2), gamma * ex.episodic_gradient(T, 1.0, sigma2))
    assert z.abs().max() < 4.5, z


def test_the_value_end_stops_at_the_least_squares_bellman_residual():
    """beta = 0: w moves by -alpha d(1/2 delta^2)/dw; its fixed point on a batch minimises sum_t delta_t^2, the
    least-squares solution of (phi - gamma phi') w = r (scipy.linalg.lstsq)."""
    n, T, gamma = 3, 200, 0.9
    actor = lqr.actor(n)
    td = with_next_actions(actor, lqr.rollout(actor, n, T))
    loss = VAPSLoss(actor, QuadraticFeatures(3), beta=0.0, gamma=gamma)
    feats = QuadraticFeatures(3)
    phi = feats(torch.cat([td["observation"], td["action"]], -1))
    phin = feats(torch.cat([td["next", "observation"], td["next", "action"]], -1))
    design, target = (phi - gamma * phin).numpy(), td["next", "reward"][..., 0].numpy()
    w_opt = torch.stack([torch.as_tensor(scipy.linalg.lstsq(design[r], target[r])[0]) for r in range(n)])
    with torch.no_grad():
        loss.w.copy_(w_opt)
    out = loss(td)
    (g,) = torch.autograd.grad(out["loss_value"], [loss.w])
    assert g.abs().max() < 1e-9 * float((phi - gamma * phin).abs().sum() * td["next", "reward"].abs().max()), g
    with torch.no_grad():
        loss.w.add_(0.01 * torch.randn_like(loss.w))
    assert loss(td)["loss_value"] > out["loss_value"]


def test_online_steps_follow_eq_2_47_by_hand_and_add_up_to_the_batch_form():
    n, T, beta, b, gm, lm = 3, 12, 0.4, 0.5, 0.9, 0.7
    actor = lqr.actor(n)
    td = with_next_actions(actor, ex.random_batch(n, T, seed=7))
    loss = VAPSLoss(actor, QuadraticFeatures(3), beta=beta, baseline=b, gamma=gm, lmbda=lm)
    with torch.no_grad():
        loss.w.normal_()
    params = [actor.policy.mean.K, loss.w]
    out = loss(td)
    batch = torch.autograd.grad(out["loss_actor"] + out["loss_value"], params)
    feats, w = QuadraticFeatures(3), loss.w.detach()
    online = [torch.zeros_like(p) for p in params]
    for t in range(T):
        step = td[:, t]
        phi = feats(torch.cat([step["observation"], step["action"]], -1))
        phin = feats(torch.cat([step["next", "observation"], step["next", "action"]], -1))
        phin = phin * ~step["next", "terminated"]
        r = step["next", "reward"].squeeze(-1)
        delta = r + gm * (phin * w).sum(-1) - (phi * w).sum(-1)  # c)
        o = loss.online_step(step)
        torch.testing.assert_close(o["error"], (1 - beta) * 0.5 * delta**2 + beta * (b - gm * r))  # d)
        g = torch.autograd.grad(o["loss_actor"] + o["loss_value"], params)
        torch.testing.assert_close(g[1], (1 - beta) * delta.unsqueeze(-1) * (gm * phin - phi))  # d e / d w
        for acc, gi in zip(online, g):
            acc += gi
    for bt, on in zip(batch, online):
        torch.testing.assert_close(bt, on)


def test_input_unchanged_gradients_reach_their_own_parameters_and_bad_input_raises():
    n, T = 2, 8
    actor = lqr.actor(n)
    td = ex.random_batch(n, T, seed=8, actor=actor)
    loss = VAPSLoss(actor, QuadraticFeatures(3))
    with torch.no_grad():
        loss.w.fill_(0.1)
    before = td.clone()
    torch.manual_seed(1)
    out = loss(td)  # draws a_{t+1} from the policy: no ("next", "action")
    assert (td == before).all()
    torch.manual_seed(1)
    torch.testing.assert_close(loss(td)["loss_value"], out["loss_value"])  # seeded: reproducible
    K = actor.policy.mean.K
    gK, gw = torch.autograd.grad(out["loss_actor"], [K, loss.w], allow_unused=True)
    assert gK.abs().sum() > 0 and gw is None
    gK, gw = torch.autograd.grad(out["loss_value"], [K, loss.w], allow_unused=True)
    assert gK is None and gw.abs().sum() > 0
    VAPSLoss(actor, QuadraticFeatures(3))(td.select(*loss.in_keys, strict=False))
    with pytest.raises(ValueError, match="beta"):
        VAPSLoss(actor, QuadraticFeatures(3), beta=1.5)
    with pytest.raises(ValueError, match="observation"):
        VAPSLoss(actor, QuadraticFeatures(2))(td)  # features of [s, a] are 3-D here
    with pytest.raises(ValueError, match="tensordict: expected batch"):
        loss.online_step(td)
