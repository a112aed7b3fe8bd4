"""Online learners for ``BatchedRunner``: one update per transition, as in the thesis (6.1-6.3).

Each wraps a batched policy (``batch_shape=(runs,)``, DESIGN.md) and works on plain tensors of
shape ``[runs, envs, ...]``; scores are analytic (no autograd on the step path): the policy's
``log_prob_and_score`` when it has one, else the softmax-ANN backprop below (eqs. 3.1-3.3, 6.3).
"""

from __future__ import annotations

import math

import torch
from torch import nn

from ..modules._batched import batched_linear
from ..objectives.nac import LSTDQ
from ..objectives.traces import check_rate

def _softmax_ann_parts(head: nn.Module, obs: torch.Tensor):
    """Hidden activations and action probabilities of a ``SoftmaxHead(ANN)`` (fig. 9, eq. 6.3)."""
    ann = head.net
    h = torch.tanh(ann._layer(obs, ann.W1, ann.b1))
    return h, torch.softmax(ann._layer(h, ann.W2, ann.b2), -1)


def softmax_ann_score(head: nn.Module, obs: torch.Tensor, action: torch.Tensor, parts=None) -> list[torch.Tensor]:
    """d log Pr_a / d theta for every parameter of a ``SoftmaxHead(ANN)`` (in ``parameters()``
    order, each ``[*S, *param_shape]``): backprop of eq. 6.3 through the tanh layer (eqs. 3.1-3.3).
    ``parts``: ``_softmax_ann_parts(head, obs)`` when already computed."""
    ann, nb = head.net, len(head.batch_shape)
    h, p = _softmax_ann_parts(head, obs) if parts is None else parts
    g = (action.unsqueeze(-1) == torch.arange(p.shape[-1])).to(p) - p  # d log Pr_a / d o
    dpre = batched_linear(g, ann.W2.mT, nb) * (1 - h * h)  # back through W2 and tanh
    grads = {"W1": dpre.unsqueeze(-1) * obs.unsqueeze(-2), "W2": g.unsqueeze(-1) * h.unsqueeze(-2),
             "b1": dpre, "b2": g}
    return [grads[n] for n, _ in ann.named_parameters()]


class _PolicyOps:
    """Sampling from pre-drawn uniforms and analytic scores for the thesis's two policy kinds, on
    one env per run (observations ``[runs, 1, d]``). The forward pass of ``act`` is kept for the
    ``score`` of the same observations (the parameters do not change in between)."""

    def __init__(self, policy: nn.Module):
        self.policy = policy
        self.discrete = hasattr(policy, "n_actions")
        if not self.discrete and not hasattr(policy, "log_prob_and_score"):
            raise TypeError(f"policy: {type(policy).__name__} has neither a softmax head nor log_prob_and_score")
        self.params = list(policy.parameters())
        self._cache = (None, None)
        # uniforms per action: one inverse-CDF draw for a categorical head, one normal per action dim
        self.n_uniforms = 1 if self.discrete else int(policy.out_features)

    @torch.no_grad()
    def act(self, obs: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        if obs.dim() < 2 or obs.shape[1] != 1:
            raise ValueError(f"observation: policy-gradient learners take one env per run, [runs, 1, d], "
                             f"got {list(obs.shape)}")
        if self.discrete:  # inverse CDF of each run's uniform
            parts = _softmax_ann_parts(self.policy, obs)
            self._cache = (obs, parts)
            return (u[..., :1] > parts[1].cumsum(-1)).sum(-1).clamp_(max=parts[1].shape[-1] - 1)
        loc = self.policy.mean(obs)
        # float32 uniforms can round to exactly 0 or 1: clamp in float64 so the normal stays finite
        z = torch.special.ndtri(u.double().clamp(1e-12, 1 - 1e-12)).to(loc.dtype)
        return loc + self.policy._scale(loc) * z

    @torch.no_grad()
    def score(self, obs: torch.Tensor, action: torch.Tensor) -> list[torch.Tensor]:
        """Per-run scores, each ``[runs, *param_shape]`` (the one env dim dropped)."""
        if self.discrete:
            parts = self._cache[1] if self._cache[0] is obs else None
            scores = softmax_ann_score(self.policy, obs, action, parts)
        else:
            scores = self.policy.log_prob_and_score(obs, action)[1]
        return [s[:, 0] for s in scores]


class OnlineGPOMDP:
    """Algorithm 4, online: ``z <- lmbda z + d log pi(a_t|s_t) / d theta`` (eq. 2.25), then
    ``theta <- theta + alpha r_{t+1} z`` (eq. 2.26) after every transition; the trace is reset
    when an episode ends (``reset_traces``, SPEC 5). One env per run.

    Args:
        policy: batched ``SoftmaxHead(ANN)`` or ``LinearGaussian`` (``batch_shape=(runs,)``).
        lmbda: trace decay; alpha: learning rate.
    """

    def __init__(self, policy: nn.Module, lmbda: float, alpha: float, reset_traces: bool = True):
        self.ops = _PolicyOps(policy)
        self.n_uniforms = self.ops.n_uniforms
        self.lmbda, self.alpha, self.reset_traces = check_rate("lmbda", lmbda), float(alpha), bool(reset_traces)
        self.z = [torch.zeros_like(p) for p in self.ops.params]

    def act(self, obs, u):
        return self.ops.act(obs, u)

    @torch.no_grad()
    def update(self, obs, action, reward, next_obs, terminated, done, active):
        r = reward[:, 0] * active
        keep = ~done[:, 0] if self.reset_traces else None
        for p, z, s in zip(self.ops.params, self.z, self.ops.score(obs, action)):
            shape = (-1,) + (1,) * (p.dim() - 1)
            z.mul_(self.lmbda).add_(s)
            p.add_(self.alpha * r.reshape(shape) * z)
            if keep is not None:
                z.mul_(keep.reshape(shape))

    def state_dict(self) -> dict:
        return {"policy": {k: v.clone() for k, v in self.ops.policy.state_dict().items()},
                "z": [z.clone() for z in self.z]}

    def load_state_dict(self, state: dict) -> None:
        self.ops.policy.load_state_dict(state["policy"])
        for z, s in zip(self.z, state["z"]):
            z.copy_(s)


class OnlineNAC:
    """Algorithm 10 (NAC with LSTD-Q(lambda), eqs. 2.49-2.53) after every transition: the
    critic statistics of ``LSTDQ`` with phi = ``features`` of the state; the actor steps
    ``theta <- theta + alpha w`` when the angle test passes. One env per run.

    Args:
        policy: batched ``LinearGaussian`` (or any policy with ``log_prob_and_score``).
        features: critic basis phi(s) (``QuadraticFeatures(4)``: 11 features, 6.3.3).
        lmbda, alpha, gamma, beta, epsilon: 0.8, 0.01, 0.95, 0.9, pi/180 in 6.3.3.
        lag, solver: ``LSTDQ``'s (defaults: consecutive w, the LU solve of A^-1 b).
        dtype: of the critic statistics, float64 by default: cond(A) ~1e8 on the cart-pole.
    """

    def __init__(self, policy: nn.Module, features: nn.Module, *, lmbda: float, alpha: float, gamma: float,
                 beta: float, epsilon: float, lag: int = 1, solver: str = "lu", dtype: torch.dtype = torch.float64):
        self.ops = _PolicyOps(policy)
        self.n_uniforms = self.ops.n_uniforms
        self.features, self.alpha = features, float(alpha)
        B = torch.Size(policy.batch_shape)
        n_actor = sum(p[(0,) * len(B)].numel() for p in self.ops.params)
        self.lstdq = LSTDQ(features.out_features, n_actor, B, lmbda, gamma, beta, epsilon, lag=lag,
                           dtype=dtype, solver=solver)
        self.episode_ended = torch.zeros(B, dtype=torch.bool)
        self.stepped = torch.zeros(B, dtype=torch.long)  # actor steps taken per run (diagnostic)

    def act(self, obs, u):
        return self.ops.act(obs, u)

    @torch.no_grad()
    def update(self, obs, action, reward, next_obs, terminated, done, active):
        R = self.lstdq.batch_shape
        score = torch.cat([s.reshape(*R, -1) for s in self.ops.score(obs, action)], -1)
        out = self.lstdq.step(self.features(obs[:, 0]), self.features(next_obs[:, 0]), score,
                              reward[:, 0], terminated[:, 0], self.episode_ended)
        gate = out["stepped"] & active
        step = self.alpha * out["w"] * gate.unsqueeze(-1).to(out["w"])
        for p, d in zip(self.ops.params, step.split([p[(0,) * len(R)].numel() for p in self.ops.params], -1)):
            p.add_(d.reshape(p.shape))
        self.stepped += gate
        self.episode_ended = done[:, 0].clone()

    def state_dict(self) -> dict:
        return {"policy": {k: v.clone() for k, v in self.ops.policy.state_dict().items()},
                "lstdq": {k: v.clone() for k, v in self.lstdq.state_dict().items()},
                "episode_ended": self.episode_ended.clone(), "stepped": self.stepped.clone()}

    def load_state_dict(self, state: dict) -> None:
        self.ops.policy.load_state_dict(state["policy"])
        self.lstdq.load_state_dict(state["lstdq"])
        self.episode_ended, self.stepped = state["episode_ended"].clone(), state["stepped"].clone()


class _Uniforms:
    """Pre-drawn per-env uniforms ``[*batch, k]`` served through the ``BatchedStreams`` draw API,
    so a module's own sampling code runs on the runner's per-run streams."""

    def __init__(self, u: torch.Tensor):
        self.u, self.batch_shape = u, u.shape[:-1]

    def uniform(self, *event_shape: int) -> torch.Tensor:
        return self.u[..., : max(1, math.prod(event_shape))].reshape(*self.batch_shape, *event_shape)


class OnlineQLearning:
    """Algorithm 2 (tabular Q-learning, 2.5.2) after every transition, epsilon-greedy actions;
    ``envs`` envs of a run feed its one table (``QLearning`` adds their updates).

    Args:
        ql: a batched ``QLearning`` (``batch_shape=(runs,)``; 180 x 150 grid, 6.1.2).
    """

    n_uniforms = 2

    def __init__(self, ql: nn.Module):
        self.ql = ql

    def act(self, obs, u):
        return self.ql.act(obs, _Uniforms(u))

    @torch.no_grad()
    def update(self, obs, action, reward, next_obs, terminated, done, active):
        idle = ~active
        frozen = self.ql.table[idle].clone() if bool(idle.any()) else None
        self.ql.update(obs, action, reward, next_obs, terminated)
        if frozen is not None:  # runs that have all their episodes stop learning
            self.ql.table[idle] = frozen

    def state_dict(self) -> dict:
        return {"table": self.ql.table.clone()}

    def load_state_dict(self, state: dict) -> None:
        self.ql.table.copy_(state["table"])


class GreedyQ:
    """The greedy policy argmax_a Q(s, a) of learned ``QLearning`` tables, frozen: for evaluation
    runs that measure what the table has learned without the epsilon exploration."""

    n_uniforms = 0

    def __init__(self, ql: nn.Module):
        self.ql = ql

    def act(self, obs, u):
        return self.ql.greedy(obs)

    def update(self, *transition) -> None:
        pass

    def state_dict(self) -> dict:
        return {}

    def load_state_dict(self, state: dict) -> None:
        pass
