"""NACLoss's optional KL trust region (``max_kl``) against the linear Gaussian's exact Fisher E[x x^T] / sigma^2."""

import math

import pytest
import torch
from tensordict import TensorDict

from auv_torchrl.modules import LinearGaussian, PolicyActor, QuadraticFeatures
from auv_torchrl.objectives import NACLoss

SIGMA2 = 0.25
COV = torch.tensor([[1.0, 0.3, 0.0, 0.1], [0.3, 0.5, 0.1, 0.0], [0.0, 0.1, 0.8, -0.2], [0.1, 0.0, -0.2, 0.3]]) * 0.01


def actor(n):
    torch.manual_seed(0)
    pol = LinearGaussian(4, 1, sigma2=SIGMA2, batch_shape=(n,), dtype=torch.float64)
    with torch.no_grad():
        pol.mean.K.copy_(torch.randn(n, 1, 4, dtype=torch.float64))
    return PolicyActor(pol)


def stationary(act, n, T, seed):
    """x ~ N(0, COV) i.i.d. (a stationary state law), a ~ the policy, random rewards and episode ends."""
    g = torch.Generator().manual_seed(seed)
    L = torch.linalg.cholesky(COV.double())
    obs = torch.randn(n, T + 1, 4, generator=g, dtype=torch.float64) @ L.T
    done = torch.rand(n, T, 1, generator=g) < 0.05
    td = TensorDict(
        {
            "observation": obs[:, :-1],
            "next": {
                "observation": obs[:, 1:],
                "reward": -torch.rand(n, T, 1, generator=g, dtype=torch.float64) - obs[:, 1:, :1] ** 2 * 50,
                "done": done,
                "terminated": done,
            },
        },
        [n, T],
    )
    torch.manual_seed(seed)
    with torch.no_grad():
        act(td)
    return td


def test_running_fisher_is_the_exact_mean_then_converges_to_the_linear_gaussian_fisher():
    n, rate = 40, 1e-3
    act = actor(n)
    loss = NACLoss(act, QuadraticFeatures(4), max_kl=1e-3, fisher_rate=rate, step_size=0.01)
    td = stationary(act, n, 3000, seed=1)
    x, a = td["observation"], td["action"]
    K = act.policy.mean.K.detach()
    score = (a - x @ K.mT) * x / SIGMA2  # d log N(a | Kx, sigma^2) / dK, [n, T, 4]
    loss(td[:, :500])  # within the first 1 / rate transitions: the exact mean of score score^T
    exact = torch.einsum("nti,ntj->nij", score[:, :500], score[:, :500]) / 500
    torch.testing.assert_close(loss.fisher, exact, rtol=1e-10, atol=1e-12)
    loss(td[:, 500:])
    truth = COV.double() / SIGMA2  # E[score score^T] = E[x x^T] / sigma^2
    scale = truth.abs().max()
    assert (loss.fisher.mean(0) - truth).abs().max() < 0.02 * scale  # 40 runs: ~1% sampling error
    assert ((loss.fisher - truth).abs().amax((-2, -1)) < 0.15 * scale).all()  # each run, ~1500 effective samples
    assert (loss.fisher_count == 3000).all()


@pytest.mark.parametrize("max_kl", [1e-7, 1e-5])
def test_capped_step_kl_never_exceeds_max_kl(max_kl):
    n, T, alpha = 20, 1500, 0.05
    act = actor(n)
    loss = NACLoss(act, QuadraticFeatures(4), epsilon=math.pi / 2, max_kl=max_kl, step_size=alpha)
    opt = torch.optim.SGD(act.parameters(), lr=alpha)
    td = stationary(act, n, T, seed=2)
    kl_true, kl_own, lam, capped = [], [], [], 0
    F_true = COV.double() / SIGMA2
    for t in range(T):
        K = act.policy.mean.K.detach().clone()
        before = loss.kl_capped.clone()
        for p, g in zip(act.parameters(), loss.online_gradient(td[:, t])):
            p.grad = g
        opt.step()
        dK = (act.policy.mean.K.detach() - K)[:, 0]  # [n, 4]
        kl_true.append((dK @ COV.double() * dK).sum(-1) / (2 * SIGMA2))  # E_x[(dK x)^2] / (2 sigma^2)
        kl_own.append(0.5 * (dK.unsqueeze(-2) @ loss.fisher @ dK.unsqueeze(-1))[..., 0, 0])
        capped += int((loss.kl_capped - before).sum())
        # the largest ratio of the exact to the estimated Fisher in any direction: lam_max(F^-1 F_true)
        if t < 10:  # F still singular
            lam.append(torch.full((n,), math.inf, dtype=torch.float64))
            continue
        Linv = torch.linalg.inv(torch.linalg.cholesky(loss.fisher))
        lam.append(torch.linalg.eigvalsh(Linv @ F_true @ Linv.mT)[..., -1])
    kl_true, kl_own, lam = torch.stack(kl_true, 1), torch.stack(kl_own, 1), torch.stack(lam, 1)
    assert capped > T  # the cap binds often here
    assert (kl_own <= max_kl * (1 + 1e-9)).all()  # the step's KL in the learner's own Fisher estimate
    assert kl_own.max() > 0.99 * max_kl  # and a capped step sits on the bound
    # against the exact Fisher: KL_true <= lam_max(F^-1 F_true) max_kl, and lam_max -> 1 as F converges
    assert (kl_true <= lam * max_kl * (1 + 1e-9)).all()
    assert lam[:, 1000:].max() < 1.6  # F within ~40% of the exact Fisher in every direction after 1000 samples
    assert kl_true[:, 1000:].mean() < max_kl


def test_forward_and_online_gradient_take_the_same_capped_step():
    n, alpha = 6, 0.05
    a1, a2 = actor(n), actor(n)
    kw = dict(epsilon=math.pi / 2, max_kl=1e-6, step_size=alpha)
    l1, l2 = NACLoss(a1, QuadraticFeatures(4), **kw), NACLoss(a2, QuadraticFeatures(4), **kw)
    o1, o2 = torch.optim.SGD(a1.parameters(), lr=alpha), torch.optim.SGD(a2.parameters(), lr=alpha)
    td = stationary(a1, n, 80, seed=3)
    for t in range(80):
        l1(td[:, t])["loss_actor"].backward()
        o1.step()
        o1.zero_grad()
        for p, g in zip(a2.parameters(), l2.online_gradient(td[:, t])):
            p.grad = g
        o2.step()
    torch.testing.assert_close(a1.policy.mean.K, a2.policy.mean.K, rtol=1e-12, atol=1e-14)
    assert int(l1.kl_capped.sum()) > 0 and torch.equal(l1.kl_capped, l2.kl_capped)


def test_without_max_kl_the_step_is_exactly_alpha_w_and_a_slack_cap_changes_nothing():
    n, T, alpha = 5, 60, 0.01
    td = stationary(actor(n), n, T, seed=4)
    thetas = {}
    for max_kl in (None, 1e30):
        act = actor(n)
        kw = {} if max_kl is None else dict(max_kl=max_kl, step_size=alpha)
        loss = NACLoss(act, QuadraticFeatures(4), epsilon=math.pi / 2, **kw)
        opt = torch.optim.SGD(act.parameters(), lr=alpha)
        for t in range(T):
            for p, g in zip(act.parameters(), loss.online_gradient(td[:, t])):
                p.grad = g
            opt.step()
        thetas[max_kl] = act.policy.mean.K.detach().clone()
        if max_kl is None:
            assert not {"fisher", "fisher_count", "kl_capped"} & set(loss.state_dict())
    assert torch.equal(thetas[None], thetas[1e30])  # a cap that never binds multiplies by exactly 1


def test_online_gradient_without_max_kl_is_minus_stepped_w():
    n = 4
    act = actor(n)
    loss = NACLoss(act, QuadraticFeatures(4), epsilon=math.pi / 2)
    td = stationary(act, n, 40, seed=5)
    prev = loss.actor_steps.clone()
    for t in range(40):
        g = loss.online_gradient(td[:, t])[0]
        w, stepped = loss.lstdq.w_prev[:, -1], loss.actor_steps - prev  # this transition's w and angle test
        assert torch.equal(g, -(w * stepped.unsqueeze(-1).to(w)).reshape(g.shape).to(g.dtype))
        prev = loss.actor_steps.clone()
    assert int(loss.actor_steps.sum()) > 0


def test_state_dict_carries_the_fisher_and_resumes_identically():
    n, alpha = 3, 0.05
    td = stationary(actor(n), n, 40, seed=6)
    kw = dict(epsilon=math.pi / 2, max_kl=1e-6, step_size=alpha)
    a1 = actor(n)
    l1 = NACLoss(a1, QuadraticFeatures(4), **kw)
    l1(td[:, :20])
    assert {"fisher", "fisher_count", "kl_capped"} <= set(l1.state_dict())
    a2 = actor(n)
    l2 = NACLoss(a2, QuadraticFeatures(4), **kw)
    l2.load_state_dict(l1.state_dict())
    torch.testing.assert_close(l2.fisher, l1.fisher, rtol=0, atol=0)
    o1, o2 = l1(td[:, 20:]), l2(td[:, 20:])
    assert torch.equal(o1["loss_actor"], o2["loss_actor"]) and torch.equal(l1.fisher, l2.fisher)
    l1.reset()
    assert not l1.fisher.any() and not l1.fisher_count.any() and not l1.kl_capped.any()


@pytest.mark.parametrize(
    "kw, name",
    [
        (dict(max_kl=0.0, step_size=0.01), "max_kl"),
        (dict(max_kl=-1e-5, step_size=0.01), "max_kl"),
        (dict(max_kl=float("nan"), step_size=0.01), "max_kl"),
        (dict(max_kl=1e-5), "step_size"),
        (dict(max_kl=1e-5, step_size=0.0), "step_size"),
        (dict(step_size=0.01), "step_size"),
        (dict(max_kl=1e-5, step_size=0.01, fisher_rate=0.0), "fisher_rate"),
        (dict(max_kl=1e-5, step_size=0.01, fisher_rate=1.5), "fisher_rate"),
    ],
)
def test_bad_values_raise(kw, name):
    with pytest.raises(ValueError, match=name):
        NACLoss(actor(2), QuadraticFeatures(4), **kw)


@pytest.mark.parametrize("rate", [1e-3, 0.3, 1 / 7, 1.0])
def test_the_tabulated_fisher_weight_is_the_division_bit_for_bit(rate):
    """The running Fisher's weight max(1 / count, fisher_rate), looked up per count, is Python's correctly rounded
    division for every count, past 1 / fisher_rate too."""
    act = PolicyActor(LinearGaussian(4, 1, sigma2=0.1, batch_shape=(2,)))
    loss = NACLoss(act, QuadraticFeatures(4), max_kl=1e-3, fisher_rate=rate, step_size=0.01)
    table = loss._fisher_weights
    counts = range(1, 5 * table.shape[0] + 10)
    looked_up = table[torch.tensor(counts).clamp(max=table.shape[0] - 1)]
    assert looked_up.tolist() == [max(1.0 / n, rate) for n in counts]
