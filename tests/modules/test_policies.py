"""Policies of 3.4-3.5 against independent truths: thesis parameter counts, scipy's linear
interpolator, eq. 6.3, autograd, and the ensemble convention (per-run gradients)."""

import math

import numpy as np
import pytest
import torch
from scipy.interpolate import RegularGridInterpolator
from tensordict import TensorDict
from torchrl.envs.utils import ExplorationType, set_exploration_type

from auv_torchrl.modules import (
    ANN,
    BarycentricInterpolator,
    GaussianHead,
    LinearGaussian,
    PolicyActor,
    QuadraticFeatures,
    SoftmaxHead,
    uniform_mesh,
)
from auv_torchrl.modules._batched import intervals_passed
from auv_torchrl.random import BatchedStreams


def n_params(m):
    return sum(p.numel() for p in m.parameters())


def test_thesis_parameter_counts():
    assert n_params(ANN(2, 10, 3)) == 50  # 6.1.3
    assert n_params(ANN(4, 3, 2)) == 18  # 6.2
    assert n_params(BarycentricInterpolator(uniform_mesh([-1, -2], [1, 2]))) == 121  # 3.4.2, 10 divisions
    assert n_params(ANN(2, 10, 3, bias=True)) == 50 + 13


def random_mesh(rng, n_dims):
    return [np.sort(rng.uniform(-2, 2, size=rng.integers(2, 7))) for _ in range(n_dims)]


@pytest.mark.parametrize("n_dims", [1, 2, 3])
def test_barycentric_matches_scipy_on_random_nonuniform_meshes(n_dims):
    rng = np.random.default_rng(n_dims)
    for _ in range(5):
        grid = random_mesh(rng, n_dims)
        if any(len(np.unique(g)) < len(g) for g in grid):
            continue
        values = rng.normal(size=[len(g) for g in grid] + [2])
        interp = BarycentricInterpolator([torch.tensor(g) for g in grid], out_features=2, dtype=torch.float64)
        with torch.no_grad():
            interp.values.copy_(torch.tensor(values))
        pts = rng.uniform(-3, 3, size=(200, n_dims))  # many fall outside the mesh
        lo, hi = np.array([g[0] for g in grid]), np.array([g[-1] for g in grid])
        truth = RegularGridInterpolator(grid, values, method="linear")(np.clip(pts, lo, hi))
        got = interp(torch.tensor(pts)).detach().numpy()
        np.testing.assert_allclose(got, truth, rtol=1e-10, atol=1e-10)


def test_barycentric_gradient_is_the_barycentric_coordinates():
    grid = [
        torch.tensor([-1.0, -0.2, 0.5, 2.0], dtype=torch.float64),
        torch.tensor([0.0, 1.0, 3.0], dtype=torch.float64),
        torch.tensor([-5.0, 5.0], dtype=torch.float64),
    ]
    interp = BarycentricInterpolator(grid, dtype=torch.float64)
    mesh = torch.stack(torch.meshgrid(*grid, indexing="ij"), -1)  # node coordinates xi_i
    s = torch.tensor([0.1, 2.2, -1.3], dtype=torch.float64)
    (grad,) = torch.autograd.grad(interp(s).sum(), interp.values)
    p = grad[..., 0]
    assert (p >= 0).all() and torch.isclose(p.sum(), torch.tensor(1.0, dtype=torch.float64))
    assert int((p > 0).sum()) == 2**3
    torch.testing.assert_close((p.unsqueeze(-1) * mesh).sum((0, 1, 2)), s)  # s = sum_i p(s|xi_i) xi_i (eq. 3.6)
    flat, weight = interp.coordinates(s)
    torch.testing.assert_close(p.reshape(-1)[flat], weight)


@pytest.mark.parametrize("long_axis", [False, True])
def test_barycentric_cell_is_numpys_searchsorted_on_and_between_nodes(long_axis):
    """The enclosing box (its lowest corner's node) of points exactly on nodes, between them and outside the
    mesh is the cell numpy's searchsorted (side="right") finds, clamped to the last cell, on a non-uniform mesh
    (short axes count node by node, a long one in one comparison)."""
    rng = np.random.default_rng(3)
    first = np.sort(rng.uniform(-1, 2, 30)) if long_axis else np.array([-1.0, -0.3, 0.2, 0.9, 2.0])
    grid = [first, np.array([0.0, 0.5, 3.0])]
    interp = BarycentricInterpolator([torch.tensor(g) for g in grid], dtype=torch.float64)
    axes = [np.concatenate([g, rng.uniform(g[0] - 1, g[-1] + 1, 40)]) for g in grid]
    pts = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 2)
    cells = [
        np.clip(np.searchsorted(g, np.clip(pts[:, d], g[0], g[-1]), side="right") - 1, 0, len(g) - 2)
        for d, g in enumerate(grid)
    ]
    flat, weight = interp.coordinates(torch.tensor(pts))
    np.testing.assert_array_equal(flat[:, 0].numpy(), cells[0] * len(grid[1]) + cells[1])
    assert (weight >= 0).all() and torch.allclose(weight.sum(-1), torch.ones(len(pts), dtype=torch.float64))


@pytest.mark.parametrize("p", [2, 3, 11, 17, 18, 64, 65, 200])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_intervals_passed_is_numpys_searchsorted_on_between_and_outside_nodes(p, dtype):
    """Every form (node by node up to 17 nodes, one reduction up to 64, searchsorted beyond) gives numpy's
    searchsorted(side="right") - 1, clamped to [0, P - 2], on every node, between nodes and outside the range."""
    rng = np.random.default_rng(p)
    nodes = np.sort(rng.choice(np.arange(-500, 500), p, replace=False)).astype(np.float64) / 100
    between = rng.uniform(nodes[0], nodes[-1], 3 * p)
    outside = np.array([nodes[0] - 1.0, nodes[0] - 1e-3, nodes[-1] + 1e-3, nodes[-1] + 7.0])
    x = np.concatenate([nodes, between, outside]).astype(torch.empty(0, dtype=dtype).numpy().dtype)
    g = nodes.astype(x.dtype)
    expect = np.clip(np.searchsorted(g, x, side="right") - 1, 0, p - 2)
    got = intervals_passed(torch.tensor(g), torch.tensor(x).reshape(-1, 1, 1)).reshape(-1)
    assert got.dtype == torch.long and got.shape == (x.size,)
    np.testing.assert_array_equal(got.numpy(), expect)
    # a batch of any shape keeps its shape
    assert intervals_passed(torch.tensor(g), torch.tensor(x[:6]).reshape(2, 3)).shape == (2, 3)


def test_quadratic_features_follow_the_thesis_order():
    x = torch.tensor([2.0, 3.0, 5.0, 7.0])
    x1, x2, x3, x4 = x
    cartpole = torch.stack(
        [x1 * x1, x1 * x2, x1 * x3, x1 * x4, x2 * x2, x2 * x3, x2 * x4, x3 * x3, x3 * x4, x4 * x4, torch.tensor(1.0)]
    )  # 6.3.3
    torch.testing.assert_close(QuadraticFeatures(4)(x), cartpole)
    torch.testing.assert_close(
        QuadraticFeatures(2)(x[:2]), torch.stack([x1 * x1, x1 * x2, x2 * x2, torch.tensor(1.0)])
    )  # 6.4.2
    assert QuadraticFeatures(4).out_features == 11 and QuadraticFeatures(3, constant=False).out_features == 6


def test_softmax_head_is_eq_6_3_over_a_tanh_network():
    net = ANN(2, 10, 3)
    obs = torch.randn(8, 2)
    o = torch.tanh(obs @ net.W1.T) @ net.W2.T  # fig. 9: tanh hidden, linear outputs
    probs = torch.exp(o) / torch.exp(o).sum(-1, keepdim=True)
    torch.testing.assert_close(SoftmaxHead(net).dist(obs).probs, probs)


def policies(batch_shape):
    torch.manual_seed(1)
    mesh = uniform_mesh([-1, -1], [1, 1], divisions=4)
    return {
        "softmax_ann": SoftmaxHead(ANN(2, 5, 3, batch_shape=batch_shape)),
        "gaussian_ann": GaussianHead(ANN(2, 4, 2, bias=True, batch_shape=batch_shape), sigma2=0.2, learn_sigma=True),
        "linear_gaussian": LinearGaussian(2, 2, learn_sigma=True, batch_shape=batch_shape),
        "barycentric": GaussianHead(BarycentricInterpolator(mesh, 2, batch_shape=batch_shape, init_bound=1.0)),
    }


@pytest.mark.parametrize("name", ["softmax_ann", "gaussian_ann", "linear_gaussian", "barycentric"])
def test_ensemble_per_run_gradients_equal_each_run_alone(name):
    n = 3
    batched = policies((n,))[name]
    obs = torch.randn(n, 6, 2)
    action = batched.sample(obs)
    batched.log_prob(obs, action).sum().backward()
    for r in range(n):
        alone = policies(())[name]
        alone.load_state_dict(
            {k: v[r] if k in dict(batched.named_parameters()) else v for k, v in batched.state_dict().items()}
        )
        alone.log_prob(obs[r], action[r]).sum().backward()
        for (k, pb), (_, pa) in zip(batched.named_parameters(), alone.named_parameters()):
            torch.testing.assert_close(pb.grad[r], pa.grad, msg=f"{name}.{k} run {r}")


@pytest.mark.parametrize("name", ["softmax_ann", "gaussian_ann", "linear_gaussian", "barycentric"])
def test_analytic_score_matches_autograd_per_sample(name):
    """log_prob_and_score (eqs. 3.1-3.3 backprop, 3.10 barycentric coordinates, (a - Kx) x / sigma^2)
    against autograd of each sample's log-probability."""
    pol = policies((2,))[name].double()
    obs = torch.rand(2, 3, 2, dtype=torch.float64) * 2.4 - 1.2  # some outside the [-1, 1] mesh
    action = pol.sample(obs)
    lp, scores = pol.log_prob_and_score(obs, action)
    torch.testing.assert_close(lp, pol.log_prob(obs, action).detach())
    params = list(pol.parameters())
    assert len(scores) == len(params)
    for e in range(3):
        grads = torch.autograd.grad(pol.log_prob(obs[:, e], action[:, e]).sum(), params)
        for s, g, p in zip(scores, grads, params):
            assert s.shape == (2, 3, *p.shape[1:])
            torch.testing.assert_close(s[:, e], g)


def test_learned_sigma_is_eq_3_5_and_starts_at_sigma2():
    pol = LinearGaussian(4, 1, sigma2=0.1, learn_sigma=True)
    torch.testing.assert_close(pol.sigma() ** 2, torch.tensor([0.1]))
    with torch.no_grad():
        pol.eta.fill_(0.7)
    torch.testing.assert_close(pol.sigma(), torch.tensor([0.1 + 1 / (1 + math.exp(0.7))]))


def test_stream_sampling_is_per_run_and_matches_the_distribution():
    big = LinearGaussian(2, 1, sigma2=0.1, batch_shape=(5,))
    obs = torch.randn(5, 2)
    a_big = big.sample(obs, BatchedStreams((5,), seed=7))
    alone = LinearGaussian(2, 1, sigma2=0.1, batch_shape=(1,))
    with torch.no_grad():
        alone.mean.K.copy_(big.mean.K[3:4])
    a_alone = alone.sample(obs[3:4], BatchedStreams((1,), seed=7, first=3))
    torch.testing.assert_close(a_alone, a_big[3:4])  # run 3 alone == run 3 among 5
    # sample moments of many draws: mean Kx, variance sigma^2 (z-scores under 5)
    many = LinearGaussian(2, 1, sigma2=0.1, batch_shape=(5000,))
    with torch.no_grad():
        many.mean.K.copy_(big.mean.K[:1].expand(5000, 1, 2))
    x = obs[:1].expand(5000, 2)
    a = many.sample(x, BatchedStreams((5000,), seed=1, block=8)).double()
    mu = float((big.mean.K[0] @ obs[0]).item())
    assert abs(a.mean() - mu) / math.sqrt(0.1 / 5000) < 5
    assert abs(a.var() - 0.1) / (0.1 * math.sqrt(2 / 5000)) < 5
    softmax = SoftmaxHead(ANN(2, 5, 3, batch_shape=(5000,)))
    with torch.no_grad():
        softmax.net.W1.copy_(softmax.net.W1[:1].expand_as(softmax.net.W1))
        softmax.net.W2.copy_(softmax.net.W2[:1].expand_as(softmax.net.W2))
    acts = softmax.sample(x, BatchedStreams((5000,), seed=2, block=8))
    p = softmax.dist(x).probs[0].detach().double()
    freq = torch.bincount(acts, minlength=3).double() / 5000
    assert ((freq - p).abs() / (p * (1 - p) / 5000).sqrt()).max() < 5


def test_actor_writes_action_and_log_prob_and_mode_when_deterministic():
    pol = LinearGaussian(4, 1, batch_shape=(3,))
    actor = PolicyActor(pol, streams=BatchedStreams((3,), seed=0))
    td = TensorDict({"observation": torch.randn(3, 4)}, [3])
    out = actor(td.clone())
    assert out["action"].shape == (3, 1) and out["action_log_prob"].shape == (3,)
    torch.testing.assert_close(out["action_log_prob"], pol.log_prob(td["observation"], out["action"]))
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        det = actor(td.clone())
    torch.testing.assert_close(det["action"], pol.mean(td["observation"]))
    assert isinstance(actor.get_dist(td), torch.distributions.Independent)


def test_bad_input_raises_value_error_naming_the_problem():
    pol = LinearGaussian(4, 1, batch_shape=(3,))
    with pytest.raises(ValueError, match="observation: expected shape"):
        pol.log_prob(torch.zeros(3, 5), torch.zeros(3, 1))
    with pytest.raises(ValueError, match="observation: contains NaN"):
        pol.sample(torch.full((3, 4), float("nan")))
    with pytest.raises(ValueError, match="action: expected shape"):
        pol.log_prob(torch.zeros(3, 4), torch.zeros(3))
    with pytest.raises(ValueError, match="streams: batch shape"):
        pol.sample(torch.zeros(3, 4), BatchedStreams((2,), seed=0))
    with pytest.raises(ValueError, match="grid\\[1\\]"):
        BarycentricInterpolator([torch.tensor([0.0, 1.0]), torch.tensor([1.0, 0.0])])
    with pytest.raises(ValueError, match="sigma2"):
        LinearGaussian(4, 1, sigma2=2.0, learn_sigma=True)


def test_sampling_from_uniforms_is_the_inverse_cdf():
    """Gaussian: mu + sigma Phi^-1(u) (scipy's norm.ppf), finite at u = 0 and 1; softmax: action i exactly when
    cdf_{i-1} < u <= cdf_i. The actor writes the same actions into a TensorDict."""
    from scipy.stats import norm

    pol = LinearGaussian(3, 2, sigma2=0.3, batch_shape=(4,), dtype=torch.float64)
    obs = torch.randn(4, 3, dtype=torch.float64)
    u = torch.rand(4, 2, dtype=torch.float64)
    u[0] = torch.tensor([0.0, 1.0])
    a = pol.sample_from_uniforms(obs, u)
    want = pol.mean(obs).detach().numpy() + math.sqrt(0.3) * norm.ppf(u.clamp(1e-12, 1 - 1e-12).numpy())
    np.testing.assert_allclose(a.numpy(), want, rtol=1e-10)
    assert torch.isfinite(a).all() and pol.n_uniforms == 2
    head = SoftmaxHead(ANN(3, 4, 3, batch_shape=(4,), dtype=torch.float64))
    u = torch.rand(4, 50, 1, dtype=torch.float64)
    x = torch.randn(4, 50, 3, dtype=torch.float64)
    act = head.sample_from_uniforms(x, u)
    cdf = head.dist(x).probs.cumsum(-1).detach()
    lower = torch.where(act > 0, cdf.gather(-1, (act - 1).clamp(min=0).unsqueeze(-1)).squeeze(-1), 0.0)
    assert ((lower < u[..., 0]) & (u[..., 0] <= cdf.gather(-1, act.unsqueeze(-1)).squeeze(-1) + 1e-12)).all()
    actor = PolicyActor(head)
    td = actor.sample_from_uniforms(TensorDict({"observation": x}, [4, 50]), u)
    torch.testing.assert_close(td["action"], act)
    assert actor.n_uniforms == 1


@pytest.mark.parametrize("kind", ["gaussian", "softmax"])
def test_actor_log_prob_and_score_is_the_policys_and_equals_autograd(kind):
    pol = (
        LinearGaussian(3, 1, learn_sigma=True, batch_shape=(2,), dtype=torch.float64)
        if kind == "gaussian"
        else SoftmaxHead(ANN(3, 4, 3, batch_shape=(2,), dtype=torch.float64))
    )
    actor = PolicyActor(pol)
    td = actor(TensorDict({"observation": torch.randn(2, 3, dtype=torch.float64)}, [2]))
    lp, scores = actor.log_prob_and_score(td)
    torch.testing.assert_close(lp, td["action_log_prob"])
    want = torch.autograd.grad(pol.log_prob(td["observation"], td["action"]).sum(), list(pol.parameters()))
    for s, w in zip(scores, want):
        torch.testing.assert_close(s, w)
    assert actor.has_analytic_score
    with pytest.raises(ValueError, match="act: missing"):
        actor.log_prob_and_score(td, "act")
