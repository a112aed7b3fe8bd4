"""ENACLoss (episodic NAC, Peters and Schaal 2008) against the exact LQR natural gradient and a direct
least-squares solve."""

import numpy as np
import torch

from auv_torchrl.objectives.enac import ENACLoss
from auv_torchrl.objectives.natural_gradient import sample_scores
from tests.objectives import lqr
from tests.objectives import lqr_exact as ex
from tests.objectives.test_gpomdp import make_actor, random_transitions

SIGMA2 = 0.25


def episodes(actor, n, E, T):
    return torch.cat([lqr.rollout(actor, n, T) for _ in range(E)], 1)


def test_enac_w_is_the_natural_gradient_of_the_discounted_return():
    """Least squares of R_i on [Psi_i, 1]: population solution F^-1 dJ_gamma/dK (E[Psi] = 0). Groups of 100
    runs x 20 episodes pool their normal equations; t-test over 20 groups against the exact value."""
    n, E, T, gamma, G = 2000, 20, 6, 0.9, 20
    actor = lqr.actor(n, SIGMA2)
    loss = ENACLoss(actor, gamma=gamma)
    out = loss(episodes(actor, n, E, T))
    assert (out["episodes"] == E).all()
    g_true, F_true = ex.episodic_gradient(T, gamma, SIGMA2), ex.episodic_fisher(T, SIGMA2)
    XtX, XtR = loss.XtX.reshape(G, -1, 3, 3).sum(1), loss.XtR.reshape(G, -1, 3).sum(1)
    w = torch.linalg.solve(XtX, XtR)[:, :2]
    t = ex.group_t(w, torch.linalg.solve(F_true, g_true))
    assert t.abs().max() < 4.5, t


def test_enac_is_least_squares_on_complete_episodes_and_forgets_by_beta():
    n = 3
    actor = make_actor("linear_gaussian", n)
    td = random_transitions(actor, n, 200, 3, seed=3)  # ~40 episodes for 9 unknowns
    td["is_init"][:] = False
    loss = ENACLoss(actor, gamma=0.8, beta=0.5, ridge=1e-12)
    out = loss(td)
    params = list(actor.parameters())
    S = sample_scores(actor, td, "action", params, torch.Size([n]))
    for r in range(n):
        ends = td["next", "done"][r, :, 0].nonzero().flatten().tolist()
        rows, targets, start = [], [], 0
        for end in ends:
            k = torch.arange(end + 1 - start, dtype=torch.float64)
            rows.append(np.r_[S[r, start : end + 1].sum(0).numpy(), 1.0])
            targets.append(float((td["next", "reward"][r, start : end + 1, 0] * 0.8**k).sum()))
            start = end + 1
        assert int(out["episodes"][r]) == len(ends)
        sol = np.linalg.lstsq(np.array(rows), np.array(targets), rcond=None)[0]
        np.testing.assert_allclose(out["w"][r].numpy(), sol[:-1], rtol=1e-5, atol=1e-8)
    first = loss.XtX.clone()
    loss(td)
    torch.testing.assert_close(loss.XtX, 1.5 * first)
    assert {"XtX", "XtR"} <= set(loss.state_dict())
