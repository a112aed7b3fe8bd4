"""NaturalGradientLoss (Algorithm 6) against the exact LQR gradient, Fisher matrix and natural gradient; the
natural-gradient family's shared checks (ENACLoss included)."""

import pytest
import torch

from auv_torchrl.objectives.enac import ENACLoss
from auv_torchrl.objectives.natural_gradient import NaturalGradientLoss, sample_scores
from tests.objectives import lqr
from tests.objectives import lqr_exact as ex
from tests.objectives.test_gpomdp import make_actor, random_transitions

SIGMA2 = 0.25


def test_gradient_and_fisher_estimates_are_unbiased_and_w_solves_them():
    n, T, G = 20000, 8, 20
    actor = lqr.actor(n, SIGMA2)
    td = lqr.rollout(actor, n, T)
    out = NaturalGradientLoss(actor, lmbda=1.0)(td)
    g_true, F_true = ex.episodic_gradient(T, 1.0, SIGMA2), ex.episodic_fisher(T, SIGMA2)
    assert ex.z_scores(out["gradient"], g_true).abs().max() < 4.5
    assert ex.z_scores(out["fisher"].reshape(n, 4), F_true.reshape(4)).abs().max() < 4.5
    F, g = out["fisher"], out["gradient"]
    rho = 1e-6 * F.diagonal(dim1=1, dim2=2).mean(-1)[:, None, None]
    torch.testing.assert_close(out["w"], torch.linalg.solve(F + rho * torch.eye(2, dtype=torch.float64), g))
    # pooled over groups of 1000 runs, F^-1 grad is consistent for the exact natural gradient
    ng = torch.linalg.solve(F.reshape(G, -1, 2, 2).mean(1), g.reshape(G, -1, 2).mean(1))
    t = ex.group_t(ng, torch.linalg.solve(F_true, g_true))
    assert t.abs().max() < 4.5, t


def test_sgd_applies_theta_plus_alpha_w():
    n, alpha = 3, 0.1
    actor = make_actor("linear_gaussian", n)
    td = random_transitions(actor, n, 20, 3, seed=1)
    loss = NaturalGradientLoss(actor, lmbda=0.9)
    before = [p.detach().clone() for p in actor.parameters()]
    out = loss(td)
    out["loss_actor"].backward()
    torch.optim.SGD(actor.parameters(), lr=alpha).step()
    after = torch.cat([(p.detach() - b).reshape(n, -1) for p, b in zip(actor.parameters(), before)], -1)
    torch.testing.assert_close(after, alpha * out["w"])


def test_scores_of_any_actor_match_the_analytic_ones():
    """The backward-per-sample fallback (actors without ``log_prob_and_score``) gives the analytic scores."""
    n = 3
    actor = make_actor("softmax_ann", n)
    td = random_transitions(actor, n, 5, 3, seed=2)
    params = list(actor.parameters())
    analytic = sample_scores(actor, td, "action", params, torch.Size([n]))

    class Plain(torch.nn.Module):  # no .policy: the generic path
        def __init__(self, inner):
            super().__init__()
            self.inner = inner

        def get_dist(self, td):
            return self.inner.get_dist(td)

    torch.testing.assert_close(sample_scores(Plain(actor), td, "action", params, torch.Size([n])), analytic)


@pytest.mark.parametrize("Loss", [NaturalGradientLoss, ENACLoss])
def test_input_unchanged_gradient_reaches_only_the_actor_and_bad_input_raises(Loss):
    actor = make_actor("linear_gaussian", 2)
    td = random_transitions(actor, 2, 30, 3, seed=4)
    before = td.clone()
    loss = Loss(actor)
    out = loss(td)
    assert (td == before).all()
    out["loss_actor"].backward()
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in actor.parameters())
    assert all(not b.requires_grad for b in loss.buffers()) and not out["w"].requires_grad
    Loss(actor)(td.select(*loss.in_keys, strict=False))
    loss.set_keys(reward="cost")
    with pytest.raises(ValueError, match="cost"):
        loss(td)
    with pytest.raises(ValueError, match="tensordict: expected batch"):
        Loss(actor)(td[:, 0])
    with pytest.raises(ValueError, match="ridge"):
        Loss(actor, ridge=0.0)
