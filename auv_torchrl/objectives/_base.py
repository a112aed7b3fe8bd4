"""What GPOMDPLoss and NACLoss share: a plain (non-functional) actor and per-run episode bookkeeping."""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from torchrl.objectives import LossModule

from auv_torchrl.objectives.traces import next_key, read


class EpisodicLoss(LossModule):
    """Base of the online learners: the actor stays an ordinary submodule (its parameters are the
    learner's, ensemble-batched), and ``episode_ended`` (a buffer ``[*batch_shape]``) remembers whether
    the previous transition ended an episode, so traces restart at the next one."""

    @property
    def functional(self) -> bool:
        return False

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        pass

    def _init_episodes(self, batch_shape: torch.Size) -> None:
        self.batch_shape = torch.Size(batch_shape)
        self.register_buffer("episode_ended", torch.zeros(self.batch_shape, dtype=torch.bool))

    def _episode_start(self, td: TensorDictBase) -> torch.Tensor:
        """[*R] bool: this transition starts an episode (previous one done, or ``is_init`` set)."""
        start = self.episode_ended.clone()
        if self.tensor_keys.is_init in td.keys(include_nested=True):
            start |= read(td, self.tensor_keys.is_init, self.batch_shape).bool()
        return start

    def _record_episode_end(self, td: TensorDictBase) -> torch.Tensor:
        done = read(td, next_key(self.tensor_keys.done), self.batch_shape).bool()
        self.episode_ended.copy_(done)
        return done
