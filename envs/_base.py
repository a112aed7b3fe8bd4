"""Shared machinery of the batched benchmark envs (SPEC 2): specs, seeded starts, partial resets.

The envs are stateless in the TorchRL sense: the state is the ``"observation"`` entry plus an
integer ``"step_count"`` (steps taken in the current episode, used for truncation), both in the
observation and the state specs, so ``_step`` reads everything it needs from its input and
``_reset`` needs only the ``"_reset"`` mask. The dynamics live in one pure-tensor method,
``transition(state, action) -> (next_state, reward, terminated)``, which ``_step`` calls and a fast
training loop may call directly.
"""

from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from auv_torchrl.random import BatchedStreams

from ._checks import check_finite, check_shape

# Starts take a few uniforms per episode; a small block keeps the per-element buffers light at N = 4096.
_STREAM_BLOCK = 128


class EpisodicEnv(EnvBase):
    """Base of ``MountainCarEnv`` and ``CartPoleEnv``: uniform box starts, step counter, done flags.

    Subclasses set the observation/action specs and implement ``transition`` and ``check_action``.

    Args:
        start_low, start_high: ``[obs_dim]`` corners of the uniform start box.
        max_steps: truncation after this many steps (``None``: never truncate).
        seed: seed of the per-element start streams (``None``: drawn from torch's global RNG).
        batch_size, device, dtype: the batch (any shape), device and float dtype of the env.
    """

    def __init__(self, *, start_low: torch.Tensor, start_high: torch.Tensor, max_steps: int | None,
                 seed: int | None, batch_size, device, dtype: torch.dtype):
        if max_steps is not None and (int(max_steps) != max_steps or max_steps < 1):
            raise ValueError(f"max_steps: expected a positive integer or None, got {max_steps}")
        if dtype not in (torch.float32, torch.float64):
            raise TypeError(f"dtype: expected torch.float32 or torch.float64, got {dtype}")
        super().__init__(batch_size=torch.Size(batch_size), device=torch.device(device))
        self.dtype = dtype
        self.max_steps = None if max_steps is None else int(max_steps)
        # constants are buffers so that env.to(device) moves them with the specs
        self.register_buffer("start_low", start_low.to(self.device, dtype))
        self.register_buffer("start_high", start_high.to(self.device, dtype))
        self.obs_dim = self.start_low.numel()
        self.start_uniforms = self.obs_dim  # a BatchedRunner task: one uniform per state component
        # the streams' CPU generators are the same on every device; start_states moves their draws
        self._streams = BatchedStreams(self.batch_size, 0, block=_STREAM_BLOCK, dtype=torch.float64)
        self._set_seed(seed)

    def _make_common_specs(self, observation_spec) -> None:
        """Observation (+ step counter), state, reward and done specs; the action spec is the subclass's."""
        b = self.batch_size
        self.observation_spec = Composite(
            observation=observation_spec,
            step_count=Unbounded((*b, 1), dtype=torch.int64, device=self.device),
            shape=b, device=self.device,
        )
        self.state_spec = self.observation_spec.clone()
        self.reward_spec = Unbounded((*b, 1), dtype=self.dtype, device=self.device)
        flag = Categorical(2, (*b, 1), dtype=torch.bool, device=self.device)
        self.done_spec = Composite(done=flag, terminated=flag.clone(), truncated=flag.clone(),
                                   shape=b, device=self.device)

    def start_states(self, u: torch.Tensor) -> torch.Tensor:
        """Start states from uniforms ``u`` in (0, 1) of shape ``[..., obs_dim]`` (the start law)."""
        return self.start_low + (self.start_high - self.start_low) * u.to(self.start_low)

    def transition(self, state: torch.Tensor, action: torch.Tensor):
        """``(state, action) -> (next_state, reward [..., 1], terminated [..., 1])``, pure tensors.

        The fast path: no validation (``_step`` runs ``check_action`` first), any leading dims.
        """
        raise NotImplementedError

    def check_action(self, action: torch.Tensor) -> None:
        """Raise ``ValueError``/``TypeError`` naming ``"action"`` if ``action`` is not a valid batch of actions."""
        raise NotImplementedError

    def _set_seed(self, seed: int | None) -> None:
        if seed is None:
            seed = int(torch.randint(0, 2**62, ()))
        self._streams.seed(int(seed))

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        mask = None
        if tensordict is not None and "_reset" in tensordict.keys():
            # only the masked elements draw (and advance their own streams); torchrl keeps the
            # others from the input tensordict
            mask = tensordict.get("_reset").reshape(self.batch_size)
        state = self.start_states(self._streams.uniform(self.obs_dim, mask=mask))
        b = self.batch_size
        false = torch.zeros((*b, 1), dtype=torch.bool, device=self.device)
        return TensorDict(
            observation=state,
            step_count=torch.zeros((*b, 1), dtype=torch.int64, device=self.device),
            done=false, terminated=false.clone(), truncated=false.clone(),
            batch_size=b, device=self.device,
        )

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = tensordict.get("action")
        self.check_action(action)
        state = tensordict.get("observation")
        check_shape("observation", state, (*self.batch_size, self.obs_dim))
        check_finite("observation", state)
        count = tensordict.get("step_count") + 1
        next_state, reward, terminated = self.transition(state, action)
        if self.max_steps is None:
            truncated = torch.zeros_like(terminated)
        else:
            truncated = count >= self.max_steps
        return TensorDict(
            observation=next_state, step_count=count, reward=reward,
            done=terminated | truncated, terminated=terminated, truncated=truncated,
            batch_size=self.batch_size, device=self.device,
        )
