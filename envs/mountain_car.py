"""The mountain-car benchmark (thesis 6.1.1, eqs. 6.1-6.2; SPEC 2.1)."""

from __future__ import annotations

import torch
from torchrl.data import Bounded, Categorical

from ._base import EpisodicEnv
from ._checks import check_categories, check_shape

P_MIN, P_MAX = -1.2, 0.5  # position bounds; reaching P_MAX is the goal
V_MIN, V_MAX = -0.07, 0.07  # velocity bounds
FORCE, GRAVITY = 0.001, 0.0025  # eq. 6.1 coefficients of the thrust and of cos(3p)


class MountainCarEnv(EpisodicEnv):
    """Batched mountain car (thesis 6.1.1) as a stateless TorchRL env.

    Dynamics (eqs. 6.1-6.2): ``v' = bound(v + 0.001 a - 0.0025 cos 3p)``, ``p' = bound(p + v')``,
    ``v' = 0`` when ``p'`` hits the lower bound, the episode terminates when ``p' >= 0.5``.

    - ``"state"``: ``[*B, 2]`` = (p, v); ``"step_count"``: ``[*B, 1]`` steps taken this episode (``state_keys``).
    - ``"observation"``: ``[*B, 2]``, with ``observation="raw"`` (default) a copy of the state; with
      ``observation="scaled"`` the state box [-1.2, 0.5] x [-0.07, 0.07] mapped affinely onto
      [-1, 1]^2, the input range a tanh ANN is initialised for (the variant of ``recipes/mountain_car.py``,
      ``--scaled-inputs``; the thesis feeds the raw state). Either way the dynamics read ``"state"``.
    - ``"action"``: ``[*B]`` integer index of ``Categorical(3)``; index 0, 1, 2 is thrust a = -1, 0, +1.
    - ``("next", "reward")``: -1 per step, +1 on the step that reaches the goal (the thesis's "1 at the
      top of the hill"); ``terminated`` at the goal, ``truncated`` after ``max_steps`` (200) steps.
    - Starts: uniform over the whole state box, per element from ``BatchedStreams`` (SPEC 2.1).

    Args:
        batch_size: any shape (``()``, ``[N]``, ``[2, 3]``).
        observation: ``"raw"`` or ``"scaled"`` (above).
        max_steps: truncation length (``None``: none, e.g. under gymnasium's ``TimeLimit``).
        seed: start-law seed (``set_seed`` reseeds); device, dtype: where and in what float the state lives.

    Example:
        >>> env = MountainCarEnv(batch_size=[8], seed=0)
        >>> td = env.rollout(200, break_when_any_done=False)
        >>> td["next", "reward"].shape
        torch.Size([8, 200, 1])
    """

    def __init__(
        self,
        batch_size=(),
        *,
        observation: str = "raw",
        max_steps: int | None = 200,
        seed: int | None = None,
        device="cpu",
        dtype: torch.dtype = torch.float32,
    ):
        if observation not in ("raw", "scaled"):
            raise ValueError(f"observation: expected 'raw' or 'scaled', got {observation!r}")
        low = torch.tensor([P_MIN, V_MIN], dtype=torch.float64)
        high = torch.tensor([P_MAX, V_MAX], dtype=torch.float64)
        super().__init__(
            start_low=low,
            start_high=high,
            max_steps=max_steps,
            seed=seed,
            batch_size=batch_size,
            device=device,
            dtype=dtype,
        )
        self.observation_mode = observation
        b = self.batch_size
        state_spec = Bounded(low.expand(*b, 2), high.expand(*b, 2), (*b, 2), dtype=dtype, device=self.device)
        obs_spec = (
            state_spec.clone() if observation == "raw" else Bounded(-1.0, 1.0, (*b, 2), dtype=dtype, device=self.device)
        )
        self._make_common_specs(state_spec, obs_spec)
        self.action_spec = Categorical(3, b, dtype=torch.int64, device=self.device)
        # 0.001 a_t of eq. 6.1 per action index, looked up in one op on the step path
        self.register_buffer("_thrust", FORCE * torch.tensor([-1.0, 0.0, 1.0], dtype=dtype, device=self.device))
        self.register_buffer("_center", ((high + low) / 2).to(self.device, dtype))
        self.register_buffer("_half", ((high - low) / 2).to(self.device, dtype))

    def observe(self, state: torch.Tensor) -> torch.Tensor:
        if self.observation_mode == "raw":
            return state.clone()
        return (state - self._center) / self._half

    def check_action(self, action: torch.Tensor, finite: bool = True) -> None:
        check_shape("action", action, self.batch_size)
        check_categories("action", action, 3)

    def dynamics(self, state: torch.Tensor, action: torch.Tensor):
        """Eqs. 6.1-6.2 for states ``[..., 2]`` and action indices ``[...]``.

        Returns ``(next_state [..., 2], reward [..., 1], terminated [..., 1])``.
        """
        p, v = state.unbind(-1)
        v = (v + self._thrust.take(action.long())).sub_(torch.cos(3 * p), alpha=GRAVITY).clamp_(V_MIN, V_MAX)
        p = p + v
        at_wall = p <= P_MIN
        p.clamp_(P_MIN, P_MAX)
        v.masked_fill_(at_wall, 0.0)
        terminated = (p >= P_MAX).unsqueeze(-1)
        reward = terminated.to(state.dtype).mul_(2).sub_(1)
        return torch.stack([p, v], -1), reward, terminated
