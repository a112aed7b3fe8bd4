"""REINFORCELoss (Algorithm 3) against the exact LQR gradient, GPOMDP, and eqs. 2.21-2.24 by hand."""

import pytest
import torch

from auv_torchrl.objectives import GPOMDPLoss
from auv_torchrl.objectives.reinforce import REINFORCELoss
from tests.objectives import lqr
from tests.objectives import lqr_exact as ex
from tests.objectives.test_gpomdp import make_actor, random_transitions


def test_a_fixed_baseline_leaves_the_gradient_exact():
    """gamma = 0 holds b = b_0; with lmbda = 1 over whole episodes E[sum_t (r - b) z] = dJ/dK (E[b score] = 0).
    Truth: the exact covariance recursion of ``lqr.expected_return``, differentiated; z-test over 20000 runs."""
    n, T, sigma2 = 20000, 8, 0.25
    actor = lqr.actor(n, sigma2)
    td = lqr.rollout(actor, n, T)
    loss = REINFORCELoss(actor, lmbda=1.0, gamma=0.0, baseline=-3.0)
    (g,) = torch.autograd.grad(loss(td)["loss_actor"], [actor.policy.mean.K])
    z = ex.z_scores(-g.reshape(n, 2), ex.episodic_gradient(T, 1.0, sigma2))
    assert z.abs().max() < 4.5, z


@pytest.mark.parametrize("kind", ["softmax_ann", "linear_gaussian"])
def test_zero_baseline_is_gpomdp(kind):
    n, T = 3, 12
    actor = make_actor(kind, n)
    td = random_transitions(actor, n, T, 3, seed=1)
    params = list(actor.parameters())
    ours = torch.autograd.grad(REINFORCELoss(actor, 0.9)(td)["loss_actor"], params)
    theirs = torch.autograd.grad(GPOMDPLoss(actor, 0.9)(td)["loss_actor"], params)
    for a, b in zip(ours, theirs):
        torch.testing.assert_close(a, b)


def test_online_steps_follow_eqs_2_21_to_2_24_by_hand_and_add_up_to_the_batch_form():
    n, T, lm, gm, b0 = 3, 10, 0.8, 0.3, 0.5
    actor = make_actor("linear_gaussian", n)
    td = random_transitions(actor, n, T, 3, seed=2)
    params = list(actor.parameters())
    batch_loss = REINFORCELoss(actor, lm, gamma=gm, baseline=b0)
    batch = torch.autograd.grad(batch_loss(td)["loss_actor"], params)
    loss = REINFORCELoss(actor, lm, gamma=gm, baseline=b0)
    b, z = torch.full((n,), b0, dtype=torch.float64), [torch.zeros_like(p) for p in params]
    ended, total = torch.zeros(n, dtype=torch.bool), [torch.zeros_like(p) for p in params]
    for t in range(T):
        step = td[:, t]
        r = step["next", "reward"].squeeze(-1)
        b = gm * r + (1 - gm) * b  # f) eq. 2.21
        e = torch.autograd.grad(actor.policy.log_prob(step["observation"], step["action"]).sum(), params)  # d)
        start = (ended | step["is_init"].squeeze(-1)).double()
        got = torch.autograd.grad(loss.online_step(step)["loss_actor"], params)
        for i, (p, ei) in enumerate(zip(params, e)):
            shape = (n, *[1] * (p.dim() - 1))
            z[i] = lm * (1 - start).reshape(shape) * z[i] + ei  # e) eq. 2.23
            torch.testing.assert_close(-got[i], (r - b).reshape(shape) * z[i])  # g) eq. 2.24
            total[i] += -got[i]
        ended = step["next", "done"].squeeze(-1)
    torch.testing.assert_close(loss.baseline_b, b)
    torch.testing.assert_close(batch_loss.baseline_b, b)  # the batch form runs the same recursion
    for g_b, g_o in zip(batch, total):
        torch.testing.assert_close(-g_b, g_o)


def test_first_batch_equals_gpomdp_with_the_cores_running_baseline_then_b_runs_on():
    """REINFORCE's baseline is GPOMDP's core baseline (eq. 2.21 = EligibilityTraces' baseline_rate): on a first
    batch both give the same update; REINFORCE then carries b into the next batch (Algorithm 3 sets b once),
    GPOMDP's batch form restarts from its initial b."""
    n, T, lm, gm, b0 = 3, 9, 0.7, 0.25, -0.5
    actor = make_actor("linear_gaussian", n)
    td = random_transitions(actor, n, T, 3, seed=5)
    params = list(actor.parameters())
    rf = REINFORCELoss(actor, lm, gamma=gm, baseline=b0)
    gp = GPOMDPLoss(actor, lm, baseline=b0, baseline_rate=gm)
    for a, b in zip(
        torch.autograd.grad(rf(td)["loss_actor"], params), torch.autograd.grad(gp(td)["loss_actor"], params)
    ):
        torch.testing.assert_close(a, b)
    b_end = rf.baseline_b.clone()
    out = rf(td)["baseline"]
    r = td["next", "reward"].squeeze(-1)
    torch.testing.assert_close(out[:, 0], gm * r[:, 0] + (1 - gm) * b_end)  # eq. 2.21 from the carried b


def test_input_unchanged_gradient_reaches_only_the_actor_and_bad_input_raises():
    actor = make_actor("linear_gaussian", 2)
    td = random_transitions(actor, 2, 6, 3, seed=4)
    before = td.clone()
    loss = REINFORCELoss(actor, 0.9, gamma=0.1)
    out = loss(td)
    assert (td == before).all()
    out["loss_actor"].backward()
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in actor.parameters())
    assert all(not b.requires_grad for b in loss.buffers()) and out["baseline"].shape == (2, 6)
    assert REINFORCELoss(actor, 0.9, reduction="none")(td)["loss_actor"].shape == (2, 6)
    REINFORCELoss(actor, 0.9)(td.select(*loss.in_keys, strict=False))
    loss.set_keys(reward="cost")
    with pytest.raises(ValueError, match="cost"):
        loss(td)
    bad = td.clone()
    bad["next", "reward"][0, 0] = float("nan")
    fresh = REINFORCELoss(actor, 0.9, gamma=0.5)
    with pytest.raises(ValueError, match="reward: contains NaN"):
        fresh(bad)
    assert (fresh.baseline_b == 0).all()  # rejected before the baseline moved
    with pytest.raises(ValueError, match="gamma"):
        REINFORCELoss(actor, 0.9, gamma=-0.1)
    with pytest.raises(ValueError, match="tensordict: expected batch"):
        loss.online_step(td)
