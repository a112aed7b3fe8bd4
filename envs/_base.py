"""Shared machinery of the batched benchmark envs (SPEC 2): state keys, specs, seeded starts, partial resets.

The envs follow the env <-> runner contract (issue 9) and TorchRL's stateless-env pattern
(``torchrl/envs/custom/pendulum.py``): the physical state is the ``"state"`` entry plus an integer
``"step_count"`` (``state_keys``), both in the observation and the state specs; ``"observation"``
is computed from the state and never read back, so an observation transform (``ObservationNorm``,
...) cannot change the dynamics. The dynamics live in one pure method on TensorDicts,
``transition(td) -> td``, which ``_step`` calls after validating its input and which a fast
training loop (the batched runner, ``torch.compile``) calls directly; ``start_states(u)`` maps
uniforms to start states, and ``_reset`` feeds it from per-element ``BatchedStreams``.
"""

from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from auv_torchrl.checks import check_finite
from auv_torchrl.random import BatchedStreams

from ._checks import check_shape

# Starts take a few uniforms per episode; a small block keeps the per-element buffers light at N = 4096.
_STREAM_BLOCK = 128
# what start_states writes and a restart replaces
_RESTART_KEYS = ("state", "step_count", "observation")


def done_specs(batch_size, device) -> Composite:
    """``done``, ``terminated``, ``truncated``: ``[*batch_size, 1]`` bools (TorchRL's done spec)."""
    flag = Categorical(2, (*batch_size, 1), dtype=torch.bool, device=device)
    return Composite(done=flag, terminated=flag.clone(), truncated=flag.clone(), shape=batch_size, device=device)


def not_done(batch_shape, device) -> dict[str, torch.Tensor]:
    """All-false ``done`` / ``terminated`` / ``truncated`` entries of a reset."""
    false = torch.zeros((*batch_shape, 1), dtype=torch.bool, device=device)
    return {"done": false, "terminated": false.clone(), "truncated": false.clone()}


def unchecked_tensordict(entries: dict[str, torch.Tensor], batch_size, device=None) -> TensorDict:
    """A TensorDict of ``entries`` built without TensorDict's per-entry shape and device checks: for
    the step path's own outputs, whose shapes and device hold by construction (``TensorDict._new_unsafe``,
    as TorchRL's own ``GymLikeEnv`` builds its step outputs)."""
    return TensorDict._new_unsafe(entries, batch_size=torch.Size(batch_size), device=device)


def truncation(step_count: torch.Tensor, max_steps: int | None) -> torch.Tensor:
    """``[*S, 1]`` bool: the episode has taken ``max_steps`` steps (never when ``max_steps`` is ``None``)."""
    if max_steps is None:
        return torch.zeros_like(step_count, dtype=torch.bool)
    return step_count >= max_steps


def auto_reset(env: EnvBase, tensordict: TensorDictBase, with_state: bool = False) -> TensorDictBase:
    """TorchRL's auto-reset (``maybe_reset``, run by ``rollout`` and ``step_and_maybe_reset``) for the
    stateless envs, with the result of ``EnvBase.maybe_reset`` (tested) at a fraction of its cost: the
    done elements get ``env._reset``'s new start, the other elements and the entries that are not the
    env's keep theirs. ``_reset`` sees the done mask as ``"_reset"`` and, ``with_state``, the whole
    TensorDict (a long run's restart depends on where it ended). Under a ``TransformedEnv`` TorchRL's
    own path runs instead."""
    done = tensordict.get("done", None)
    if done is None or not bool(done.any()):
        return tensordict
    source = (tensordict.clone(False) if with_state else TensorDict(batch_size=env.batch_size)).set("_reset", done)
    fresh = env._reset(source)
    for key, value in fresh.items():
        old = tensordict.get(key, None)
        tensordict.set(key, value if old is None else torch.where(done, value, old))
    return tensordict


class EpisodicEnv(EnvBase):
    """Base of ``MountainCarEnv`` and ``CartPoleEnv``: uniform box starts, step counter, done flags.

    Subclasses set the action spec and implement ``dynamics`` and ``check_action``; they may
    override ``observe`` (the observation as a function of the state; default: a copy of it).

    Keys: ``"state"`` ``[*B, state_dim]`` and ``"step_count"`` ``[*B, 1]`` int64 (``state_keys``),
    ``"observation"`` (``observe(state)``), ``"action"``, ``("next", "reward")`` ``[*B, 1]`` and the
    three done flags ``[*B, 1]``.

    Args:
        start_low, start_high: ``[state_dim]`` corners of the uniform start box.
        max_steps: truncation after this many steps (``None``: never truncate).
        seed: seed of the per-element start streams (``None``: drawn from torch's global RNG).
        batch_size, device, dtype: the batch (any shape), device and float dtype of the env.
    """

    state_keys = ("state", "step_count")

    def __init__(
        self,
        *,
        start_low: torch.Tensor,
        start_high: torch.Tensor,
        max_steps: int | None,
        seed: int | None,
        batch_size,
        device,
        dtype: torch.dtype,
    ):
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
        self.state_dim = self.start_low.numel()
        self.start_uniforms = self.state_dim  # one uniform per state component
        # the streams' CPU generators are the same on every device; start_states moves their draws
        self._streams = BatchedStreams(self.batch_size, 0, block=_STREAM_BLOCK, dtype=torch.float64)
        self._set_seed(seed)

    def _make_common_specs(self, state_spec, observation_spec) -> None:
        """State (+ step counter), observation, reward and done specs; the action spec is the subclass's."""
        b = self.batch_size
        self.state_spec = Composite(
            state=state_spec,
            step_count=Unbounded((*b, 1), dtype=torch.int64, device=self.device),
            shape=b,
            device=self.device,
        )
        self.observation_spec = Composite(
            observation=observation_spec,
            state=state_spec.clone(),
            step_count=self.state_spec["step_count"].clone(),
            shape=b,
            device=self.device,
        )
        self.reward_spec = Unbounded((*b, 1), dtype=self.dtype, device=self.device)
        self.done_spec = done_specs(b, self.device)

    # ---------------------------------------------------------------- the pure API
    def dynamics(self, state: torch.Tensor, action: torch.Tensor):
        """``(state, action) -> (next_state, reward [..., 1], terminated [..., 1])`` on plain tensors."""
        raise NotImplementedError

    def observe(self, state: torch.Tensor) -> torch.Tensor:
        """The observation of ``state`` ``[..., state_dim]``: a copy of it (a new tensor, so that an
        in-place observation transform cannot reach the state)."""
        return state.clone()

    def check_action(self, action: torch.Tensor, finite: bool = True) -> None:
        """Raise ``ValueError``/``TypeError`` naming ``"action"`` if ``action`` is not a valid batch of actions
        (``finite``: a continuous action's finiteness too)."""
        raise NotImplementedError

    def start_states(self, u: torch.Tensor, previous: TensorDictBase | None = None) -> TensorDict:
        """Start states from uniforms ``u`` in (0, 1) of shape ``[*S, start_uniforms]`` (the start law):
        ``"state"``, ``"step_count"`` (0) and ``"observation"``, batch ``*S``. ``previous`` (the state an
        episode ended in) is ignored: these starts do not depend on it (the signature is
        ``CableTrackingEnv``'s, whose long runs continue from it)."""
        state = self.start_low + (self.start_high - self.start_low) * u.to(self.start_low)
        lead = state.shape[:-1]
        count = torch.zeros((*lead, 1), dtype=torch.int64, device=state.device)
        return unchecked_tensordict(
            {"state": state, "step_count": count, "observation": self.observe(state)}, lead, state.device
        )

    def transition(self, td: TensorDictBase) -> TensorDict:
        """One step of every element of ``td`` (batch ``*S``): reads ``"state"``, ``"step_count"``, ``"action"``.

        Returns a new TensorDict (batch ``*S``) with the next ``"state"`` and ``"step_count"``,
        ``"observation"``, ``"reward"``, ``"terminated"``, ``"truncated"`` (after ``max_steps``) and
        ``"done"``. Pure and unchecked (``_step`` validates first): no Python branch on the data, so
        it traces as one ``torch.compile`` graph.
        """
        next_state, reward, terminated = self.dynamics(td.get("state"), td.get("action"))
        count = td.get("step_count") + 1
        truncated = truncation(count, self.max_steps)
        return unchecked_tensordict(
            {
                "state": next_state,
                "step_count": count,
                "observation": self.observe(next_state),
                "reward": reward,
                "terminated": terminated,
                "truncated": truncated,
                "done": terminated | truncated,
            },
            td.batch_size,
            td.device,
        )

    # ---------------------------------------------------------------- TorchRL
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
        out = self.start_states(self._streams.uniform(self.start_uniforms, mask=mask).to(self.device))
        return out.update(not_done(self.batch_size, self.device))

    def maybe_reset(self, tensordict: TensorDictBase) -> TensorDictBase:
        """TorchRL's auto-reset (``rollout``, ``step_and_maybe_reset``) with ``EnvBase.maybe_reset``'s result
        (tested): the done elements restart from ``start_states`` of the next uniforms of their own streams
        (the draws ``_reset`` would make for them), written by index, with their done flags cleared; the
        other elements and the entries that are not the env's keep theirs. Without the state entries
        (a hand-made TensorDict) ``auto_reset``'s generic path runs."""
        done = tensordict.get("done", None)
        olds = [tensordict.get(key, None) for key in _RESTART_KEYS]
        if done is None or any(old is None for old in olds):
            return auto_reset(self, tensordict)
        rows = done.reshape(-1).nonzero().squeeze(-1)
        if not rows.numel():
            return tensordict
        fresh = self.start_states(self._streams.uniform_at(rows, self.start_uniforms).to(self.device))
        n = done.numel()
        for key, old in zip(_RESTART_KEYS, olds):
            value = fresh.get(key)
            new = old.clone()
            new.view(n, *value.shape[1:]).index_copy_(0, rows, value)
            tensordict.set(key, new)
        keep = ~done  # a restarted element is not done; the others keep their flags
        for key in ("done", "terminated", "truncated"):
            flag = tensordict.get(key, None)
            if flag is not None:
                tensordict.set(key, flag & keep)
        return tensordict

    def _step_proc_data(self, next_tensordict_out: TensorDictBase) -> TensorDictBase:
        """TorchRL's post-processing of ``_step``'s output (reshaping the reward, filling in missing done
        flags) has nothing to do here: ``transition`` returns ``reward`` ``[*B, 1]`` and the three done
        flags by construction. With ``run_type_checks`` on, TorchRL's own pass (and its spec checks) runs."""
        if self.run_type_checks:
            return super()._step_proc_data(next_tensordict_out)
        return next_tensordict_out

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = tensordict.get("action")
        self.check_action(action, finite=False)
        state = tensordict.get("state")
        check_shape("state", state, (*self.batch_size, self.state_dim))
        check_shape("step_count", tensordict.get("step_count"), (*self.batch_size, 1))
        # one finiteness check (one host sync) for the state and, if continuous, the action
        check_finite(state=state, **({"action": action} if action.dtype.is_floating_point else {}))
        return self.transition(tensordict)
