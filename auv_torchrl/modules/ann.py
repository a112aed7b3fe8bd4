"""The thesis's one-hidden-layer network (section 3.4.1, fig. 9), batched over independent runs."""

from __future__ import annotations

import math

import torch
from torch import nn

from auv_torchrl.modules._batched import batched_linear, check_input, check_streams, init_uniform_
from auv_torchrl.random import BatchedStreams


class ANN(nn.Module):
    """tanh hidden layer, linear outputs (fig. 9; eqs. 3.1-3.3 are its backprop).

    Biases are off by default, as the thesis's weight counts imply: 2-10-3 has 50 weights (6.1.3),
    4-3-2 has 18 (6.2). Parameters are ``[*batch_shape, ...]``; inputs ``[*batch_shape, *extra, in]``.

    Args:
        in_features, hidden, out_features: layer sizes.
        bias: add a bias to both layers.
        batch_shape: independent runs (DESIGN.md ensemble convention).
        streams: optional per-run ``BatchedStreams`` for the initial weights (U(+-1/sqrt(fan_in))).
    """

    def __init__(
        self,
        in_features: int,
        hidden: int,
        out_features: int,
        bias: bool = False,
        batch_shape=(),
        streams: BatchedStreams | None = None,
        dtype: torch.dtype | None = None,
    ):
        super().__init__()
        self.in_features, self.hidden, self.out_features = int(in_features), int(hidden), int(out_features)
        self.batch_shape = torch.Size(batch_shape)
        B = self.batch_shape
        self.W1 = nn.Parameter(torch.empty(*B, hidden, in_features, dtype=dtype))
        self.W2 = nn.Parameter(torch.empty(*B, out_features, hidden, dtype=dtype))
        self.b1 = nn.Parameter(torch.empty(*B, hidden, dtype=dtype)) if bias else None
        self.b2 = nn.Parameter(torch.empty(*B, out_features, dtype=dtype)) if bias else None
        self.reset_parameters(streams)

    def reset_parameters(self, streams: BatchedStreams | None = None) -> None:
        for p, fan_in in (
            (self.W1, self.in_features),
            (self.b1, self.in_features),
            (self.W2, self.hidden),
            (self.b2, self.hidden),
        ):
            if p is not None:
                init_uniform_(p, 1.0 / math.sqrt(fan_in), self.batch_shape, streams)

    def _layer(self, x, W, b):
        nb = len(self.batch_shape)
        y = batched_linear(x, W, nb)
        if b is not None:
            y = y + b.reshape(*self.batch_shape, *([1] * (y.dim() - nb - 1)), b.shape[-1])
        return y

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        check_input(x, self.in_features, self.batch_shape)
        return self._layer(torch.tanh(self._layer(x, self.W1, self.b1)), self.W2, self.b2)

    @torch.no_grad()
    def per_sample_grads(self, x: torch.Tensor, delta: torch.Tensor) -> dict[str, torch.Tensor]:
        """Backpropagation of the output gradient ``delta [*S, out]`` per sample (eqs. 3.1-3.3: output
        local gradient delta, hidden delta_h = (1 - y^2) W2^T delta, weight gradient = delta times input);
        each entry ``[*S, *param_shape]``."""
        y = torch.tanh(self._layer(x, self.W1, self.b1))
        delta_h = (1 - y**2) * batched_linear(delta, self.W2.transpose(-2, -1), len(self.batch_shape))
        grads = {"W2": delta.unsqueeze(-1) * y.unsqueeze(-2), "W1": delta_h.unsqueeze(-1) * x.unsqueeze(-2)}
        if self.b1 is not None:
            grads.update(b1=delta_h, b2=delta)
        return grads


class SoftmaxHead(nn.Module):
    """Categorical policy over a network's outputs: Pr_i = exp(o_i) / sum_z exp(o_z) (eq. 6.3).

    ``net`` maps ``[*batch_shape, *extra, in]`` observations to ``[..., n_actions]`` logits (e.g. an
    ``ANN``); actions are integer indices ``[*batch_shape, *extra]``.
    """

    def __init__(self, net: nn.Module):
        super().__init__()
        self.net = net
        self.batch_shape = torch.Size(getattr(net, "batch_shape", ()))
        self.in_features = net.in_features
        self.n_actions = net.out_features

    def dist(self, obs: torch.Tensor) -> torch.distributions.Categorical:
        return torch.distributions.Categorical(logits=self.net(obs), validate_args=False)

    def log_prob(self, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        if action.shape != obs.shape[:-1]:
            raise ValueError(
                f"action: expected shape {list(obs.shape[:-1])} (integer indices), got {list(action.shape)}"
            )
        return self.dist(obs).log_prob(action.long())

    def sample(self, obs: torch.Tensor, streams: BatchedStreams | None = None) -> torch.Tensor:
        """Draw actions; with ``streams`` (batch shape ``obs.shape[:-1]``) by inverse CDF of each run's uniform."""
        if streams is None:
            return self.dist(obs).sample()
        check_streams(streams, obs.shape[:-1])
        probs = self.dist(obs).probs
        u = streams.uniform().to(probs)
        cdf = probs.cumsum(-1)
        return (u.unsqueeze(-1) > cdf).sum(-1).clamp_(max=self.n_actions - 1)

    n_uniforms = 1
    """Uniforms per action of ``sample_from_uniforms``."""

    def sample_from_uniforms(self, obs: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """Integer actions by the inverse CDF of Pr (eq. 6.3) at the given uniforms ``u [*S, >= 1]`` (the
        first used): a runner's per-run streams drive the exploration, with no host sync."""
        with torch.no_grad():
            cdf = torch.softmax(self.net(obs), -1).cumsum(-1)
            return (u[..., :1] > cdf).sum(-1).clamp_(max=self.n_actions - 1)

    def mode(self, obs: torch.Tensor) -> torch.Tensor:
        return self.net(obs).argmax(-1)

    @torch.no_grad()
    def log_prob_and_score(self, obs: torch.Tensor, action: torch.Tensor):
        """``(log_prob [*S], [d log pi / d theta per sample, in self.parameters() order, [*S, *param_shape]])``:
        the output error onehot(a) - Pr (eq. 6.3) backpropagated through ``net`` (eqs. 3.1-3.3)."""
        logits = self.net(obs)
        logp = logits.log_softmax(-1)
        a = action.long().unsqueeze(-1)
        delta = torch.zeros_like(logp).scatter_(-1, a, 1.0) - torch.softmax(logits, -1)
        grads = self.net.per_sample_grads(obs, delta)
        return logp.gather(-1, a).squeeze(-1), [grads[n.removeprefix("net.")] for n, _ in self.named_parameters()]
