"""``CableTrackingEnv`` and the online learners as ``BatchedRunner`` pieces (6.2, 6.4).

``CableTrackingEnv`` is itself a runner task (``max_steps``, ``start_uniforms``, ``start_states``,
``transition``): the runner carries the env's state vector (the observation in its first 4
columns); a learner sees either the whole observation (``Observed``: the 4-3-2 ANN of 6.2.2) or
each sub-policy its own part of it with its own continuous reward (``SubPolicyLearners``: the sway and yaw sub-policies of 6.4.2 - 6.4.3).
``SubPolicyMeans`` joins two 2-D means into one (a_sway, a_yaw) mean (the barycentric
sub-policies of 6.2.3, trained on the shared discrete reward).

Example (6.2.3's barycentric GPOMDP, two runs of two episodes)::

    from auv_torchrl.envs.cable_tracking import CableTrackingEnv
    from auv_torchrl.modules import GaussianHead
    from auv_torchrl.training.cable import Observed, barycentric_sub_policies
    from auv_torchrl.training.learners import OnlineGPOMDP
    from auv_torchrl.training.runner import BatchedRunner

    task = CableTrackingEnv(batch_size=(2, 1))
    learner = Observed(OnlineGPOMDP(GaussianHead(barycentric_sub_policies(2, 10, 1.0), 0.1), 0.98, 0.001))
    curves = BatchedRunner(task, learner, runs=2, episodes=2, metric="return").run().curves
"""

from __future__ import annotations

import torch
from torch import nn

from ..envs.cable_tracking import CableTrackingEnv
from ..envs.cable_tracking.env import DOF_OBS, OBS_BOUNDS
from ..modules import BarycentricInterpolator, uniform_mesh
from ..random import BatchedStreams

DOFS = tuple(DOF_OBS)
"""The sub-policies, in the order of their actions (a_sway, a_yaw)."""


class Observed:
    """A runner learner acting on the observation (Theta, dTheta/dt, x_g, dx_g/dt) of the task's
    state vector (6.2.1); its exploration uniforms are the wrapped learner's."""

    def __init__(self, learner):
        self.learner = learner
        self.n_uniforms = learner.n_uniforms

    def act(self, state, u):
        return self.learner.act(CableTrackingEnv.observation(state), u)

    def update(self, state, action, reward, next_state, terminated, done, active):
        self.learner.update(CableTrackingEnv.observation(state), action, reward,
                            CableTrackingEnv.observation(next_state), terminated, done, active)

    def state_dict(self) -> dict:
        return self.learner.state_dict()

    def load_state_dict(self, state: dict) -> None:
        self.learner.load_state_dict(state)


class SubPolicyMeans(nn.Module):
    """(a_sway, a_yaw) from two 2-D modules (6.2.3, figs. 35-36): sway on (x_g, dx_g/dt), yaw on
    (Theta, dTheta/dt) of the observation."""

    in_features, out_features = 4, 2

    def __init__(self, sway: nn.Module, yaw: nn.Module):
        super().__init__()
        self.sway, self.yaw = sway, yaw
        self.batch_shape = sway.batch_shape

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return torch.cat([self.sway(obs[..., DOF_OBS["sway"]]), self.yaw(obs[..., DOF_OBS["yaw"]])], -1)

    def per_sample_grads(self, obs: torch.Tensor, delta: torch.Tensor) -> dict[str, torch.Tensor]:
        return {f"{d}.{k}": g for i, d in enumerate(DOFS)
                for k, g in getattr(self, d).per_sample_grads(obs[..., DOF_OBS[d]], delta[..., i:i + 1]).items()}


def sub_policy_mesh(dof: str, runs: int, divisions: int, init_bound: float,
                    streams: BatchedStreams | None = None) -> BarycentricInterpolator:
    """A barycentric mesh (3.4.2) of ``divisions`` cells per axis over a sub-policy's observation
    bounds (6.2.1): ``"sway"`` on (x_g, dx_g/dt), ``"yaw"`` on (Theta, dTheta/dt); one output,
    node values U(-init_bound, init_bound) (6.2.3)."""
    if dof not in DOF_OBS:
        raise ValueError(f"dof: expected one of {DOFS}, got {dof!r}")
    bounds = OBS_BOUNDS[DOF_OBS[dof]]
    return BarycentricInterpolator(uniform_mesh([-b for b in bounds], bounds, divisions), 1, batch_shape=(runs,),
                                   init_bound=init_bound, streams=streams)


def barycentric_sub_policies(runs: int, divisions: int, init_bound: float,
                             streams: BatchedStreams | None = None) -> SubPolicyMeans:
    """The two meshes of 6.2.3 as one (a_sway, a_yaw) mean (sway's nodes drawn first from ``streams``)."""
    return SubPolicyMeans(*(sub_policy_mesh(d, runs, divisions, init_bound, streams) for d in DOFS))


class SubPolicyLearners:
    """Two runner learners, sway on (x_g, dx_g/dt) with ``reward_sway`` and yaw on (Theta,
    dTheta/dt) with ``reward_yaw`` (6.4.2, 6.4.3), on the env's state vector; records each DoF's
    return per episode (``curves[dof]`` ``[runs, episodes]``). One env per run."""

    def __init__(self, sway, yaw, runs: int, episodes: int):
        self.learners = {"sway": sway, "yaw": yaw}
        # each sub-learner's exploration uniforms, side by side in the runner's draw
        widths = [self.learners[d].n_uniforms for d in DOFS]
        self._u_slices = dict(zip(DOFS, (slice(sum(widths[:i]), sum(widths[:i + 1])) for i in range(len(DOFS)))))
        self.n_uniforms = sum(widths)
        self.episodes = episodes
        self.returns = torch.zeros(runs, 2, dtype=torch.float64)
        self._curves = torch.full((runs, 2, episodes + 1), float("nan"), dtype=torch.float64)
        self.count = torch.zeros(runs, dtype=torch.long)

    @property
    def curves(self) -> dict[str, torch.Tensor]:
        return {d: self._curves[:, i, :-1] for i, d in enumerate(DOFS)}

    @staticmethod
    def observations(state: torch.Tensor) -> dict[str, torch.Tensor]:
        """Each sub-policy's part of the observation of ``state``."""
        return CableTrackingEnv.dof_observations(CableTrackingEnv.observation(state))

    def act(self, state, u):
        obs = self.observations(state)
        return torch.cat([self.learners[d].act(obs[d], u[..., self._u_slices[d]]) for d in DOFS], -1)

    def update(self, state, action, reward, next_state, terminated, done, active):
        obs, nxt = self.observations(state), self.observations(next_state)
        rewards = CableTrackingEnv.dof_rewards(next_state)
        for i, d in enumerate(DOFS):
            self.learners[d].update(obs[d], action[..., i:i + 1], rewards[i], nxt[d], terminated, done, active)
        self.returns += torch.stack(rewards, -1)[:, 0].double()
        ended = done[:, 0] & active
        slot = torch.where(ended & (self.count < self.episodes), self.count, self.episodes)
        self._curves[torch.arange(slot.numel()), :, slot] = self.returns
        self.count += ended
        self.returns.masked_fill_(done[:, :1], 0.0)

    def state_dict(self) -> dict:
        return {"learners": {d: l.state_dict() for d, l in self.learners.items()}, "returns": self.returns.clone(),
                "curves": self._curves.clone(), "count": self.count.clone()}

    def load_state_dict(self, state: dict) -> None:
        for d, l in self.learners.items():
            l.load_state_dict(state["learners"][d])
        self.returns, self._curves, self.count = (state[k].clone() for k in ("returns", "curves", "count"))
