"""Tasks (episodic dynamics) for ``BatchedRunner`` whose numbers do not depend on the batch size.

``CartPoleEnv.transition`` computes eq. 6.4 and its cost with one matrix product over the whole
batch; BLAS rounds such products differently for different batch sizes (measured: ~2e-6 in the
float32 reward, in float64 too), and the learning dynamics amplify that, so run r of 100 would
differ from run r alone. ``RowwiseCartPole`` evaluates the same equations with per-row
broadcast products and sums (identical for any batch size), from the env's own A, B, Q, R.
"""

from __future__ import annotations

import torch


class RowwiseCartPole:
    """Eq. 6.4 and r = -(x^T Q x + a R a) of a ``CartPoleEnv``, batch-size invariant.

    Same interface as the env for the runner: ``max_steps``, ``obs_dim``, ``start_states``,
    ``transition(state [..., 4], action [..., 1]) -> (next [..., 4], reward [..., 1], terminated [..., 1])``.
    """

    def __init__(self, env):
        self.env = env
        self.max_steps, self.obs_dim = env.max_steps, env.obs_dim
        self.A, self.B, self.Q, self.R = env.A, env.B, env.Q, env.R

    def start_states(self, u: torch.Tensor) -> torch.Tensor:
        return self.env.start_states(u)

    def transition(self, state: torch.Tensor, action: torch.Tensor):
        e = self.env
        a = action.to(state.dtype).clamp(-e.action_max, e.action_max)
        x = state.unsqueeze(-2)
        next_state = (x * self.A).sum(-1) + a * self.B
        reward = -((x.mT * self.Q).sum(-2) * state).sum(-1, keepdim=True) - self.R * a * a
        terminated = ((next_state[..., 0].abs() > e.p_max) | (next_state[..., 2].abs() > e.theta_max)).unsqueeze(-1)
        return next_state, reward, terminated
