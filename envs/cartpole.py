"""The linearised cart-pole benchmark (thesis 6.3.1, eq. 6.4; SPEC 2.2)."""

from __future__ import annotations

import math

import torch
from torchrl.data import Bounded, Unbounded

from auv_torchrl.checks import check_finite

from ._base import EpisodicEnv
from ._checks import as_vector, check_continuous


def cartpole_matrices(tau_s: float = 1 / 60, nu: float = 13.2, g: float = 9.81, dtype: torch.dtype = torch.float64):
    """``A [4, 4]`` and ``B [4]`` of eq. 6.4: ``x' = A x + B a`` with x = (p, p_dot, theta, theta_dot)."""
    for name, value in (("tau_s", tau_s), ("nu", nu), ("g", g)):
        if not (math.isfinite(value) and value > 0):
            raise ValueError(f"{name}: expected a positive finite number, got {value}")
    A = torch.tensor(
        [[1.0, tau_s, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 1.0, tau_s], [0.0, 0.0, nu * tau_s, 1.0]], dtype=dtype
    )
    B = torch.tensor([0.0, tau_s, 0.0, nu * tau_s / g], dtype=dtype)
    return A, B


class CartPoleEnv(EpisodicEnv):
    """Batched linearised cart-pole (thesis 6.3.1) as a stateless TorchRL env.

    Dynamics (eq. 6.4): ``x' = A x + B a``; reward ``r = -(x^T Q x + a R a)`` on the state the action
    is taken in; terminated when ``|p'| > p_max`` or ``|theta'| > theta_max``; truncated after
    ``max_steps`` steps.

    - ``"state"``: ``[*B, 4]`` = (p, p_dot, theta, theta_dot); ``"step_count"``: ``[*B, 1]`` (``state_keys``).
    - ``"observation"``: ``[*B, 4]``, a copy of the state (what the policy sees; never read back).
    - ``"action"``: ``[*B, 1]`` float, spec ``Bounded(-action_max, action_max)``. Actions outside the
      bounds are clipped inside the env (a Gaussian policy's samples need not be in range); the
      dynamics and the reward both use the clipped action.
    - Starts: uniform in ``[-start_half_width, start_half_width]`` per coordinate (SPEC 2.2), per
      element from ``BatchedStreams``.

    Args:
        batch_size: any shape.
        Q: state weight, ``[4]`` (diagonal) or ``[4, 4]``; default diag(1.25, 1, 12, 0.25).
        R: action weight (scalar), default 0.01.
        start_half_width: scalar or ``[4]``, default 0.05.
        p_max, theta_max: termination bounds (1.5 m, pi/6 rad); action_max: action bound (1).
        tau_s, nu, g: eq. 6.4 constants (1/60 s, 13.2 s^-2, 9.81 m/s^2).
        max_steps: truncation length (``None``: none); seed, device, dtype: as ``MountainCarEnv``.
        compile_step: TorchRL's step path (``step``, ``step_and_maybe_reset``, ``rollout``) as one compiled
            graph per step (``EpisodicEnv``): what makes ``rollout`` fast at large batches.

    Example:
        >>> env = CartPoleEnv(batch_size=[4], seed=0)
        >>> td = env.rollout(10)
        >>> td["next", "state"].shape
        torch.Size([4, 10, 4])
    """

    def __init__(
        self,
        batch_size=(),
        *,
        Q=(1.25, 1.0, 12.0, 0.25),
        R: float = 0.01,
        start_half_width=0.05,
        p_max: float = 1.5,
        theta_max: float = math.pi / 6,
        action_max: float = 1.0,
        tau_s: float = 1 / 60,
        nu: float = 13.2,
        g: float = 9.81,
        max_steps: int | None = 200,
        seed: int | None = None,
        device="cpu",
        dtype: torch.dtype = torch.float32,
        compile_step: bool = False,
    ):
        half = as_vector("start_half_width", start_half_width, 4)
        if (half < 0).any():
            raise ValueError(f"start_half_width: expected non-negative values, got {half.tolist()}")
        for name, value in (("R", R), ("p_max", p_max), ("theta_max", theta_max), ("action_max", action_max)):
            if not (math.isfinite(value) and value >= 0):
                raise ValueError(f"{name}: expected a non-negative finite number, got {value}")
        super().__init__(
            start_low=-half,
            start_high=half,
            max_steps=max_steps,
            seed=seed,
            batch_size=batch_size,
            device=device,
            dtype=dtype,
            compile_step=compile_step,
        )
        Qt = torch.as_tensor(Q, dtype=torch.float64)
        if Qt.shape == (4,):
            Qt = torch.diag(Qt)
        if Qt.shape != (4, 4):
            raise ValueError(f"Q: expected shape [4] or [4, 4], got {list(Qt.shape)}")
        check_finite(Q=Qt)
        A, B = cartpole_matrices(tau_s, nu, g)
        for name, t in (("A", A), ("B", B), ("Q", Qt)):
            self.register_buffer(name, t.to(self.device, dtype))
        # the non-zero coefficients of A, B and the quadratic form x^T Q x, read once (the buffers are the
        # model's record, the step uses these): the step combines state columns with them (no
        # multiplication by an exact 1, no term for an exact 0)
        self._next_terms = [[(j, c) for j, c in enumerate(row) if c != 0.0] for row in self.A.tolist()]
        self._action_terms = self.B.tolist()
        q = self.Q.tolist()
        self._quad_terms = [(i, j, q[i][i] if i == j else q[i][j] + q[j][i]) for i in range(4) for j in range(i, 4)]
        self._quad_terms = [t for t in self._quad_terms if t[2] != 0.0]
        self.R, self.p_max, self.theta_max = float(R), float(p_max), float(theta_max)
        self.action_max = float(action_max)
        b = self.batch_size
        self._make_common_specs(
            Unbounded((*b, 4), dtype=dtype, device=self.device), Unbounded((*b, 4), dtype=dtype, device=self.device)
        )
        self.action_spec = Bounded(-self.action_max, self.action_max, (*b, 1), dtype=dtype, device=self.device)

    def check_action(self, action: torch.Tensor, finite: bool = True) -> None:
        check_continuous("action", action, self._column_shape, finite)

    def dynamics(self, state: torch.Tensor, action: torch.Tensor):
        """Eq. 6.4 for states ``[..., 4]`` and actions ``[..., 1]`` (clipped to the bounds first).

        Returns ``(next_state [..., 4], reward [..., 1], terminated [..., 1])``.
        """
        a = action.to(state.dtype).clamp(-self.action_max, self.action_max)[..., 0]
        # on the state's columns with scalar coefficients, each op one pass over the batch: no matmul (BLAS
        # rounds differently for different batch sizes, and run r's numbers must not depend on how many runs
        # share the batch), no [..., 4]-row broadcasts (a loop per row), no fused multiply-adds (their
        # vectorised and scalar loops may round differently)
        x = state.unbind(-1)
        cols = []
        for terms, b in zip(self._next_terms, self._action_terms):
            cols.append(_combine([(x[j], c) for j, c in terms] + ([(a, b)] if b != 0.0 else []), a))
        quad = _combine([(x[i] * x[j], c) for i, j, c in self._quad_terms], a)
        reward = -(quad + self.R * (a * a)).unsqueeze(-1)
        terminated = ((cols[0].abs() > self.p_max) | (cols[2].abs() > self.theta_max)).unsqueeze(-1)
        return torch.stack(cols, -1), reward, terminated


def _combine(terms: list[tuple[torch.Tensor, float]], like: torch.Tensor) -> torch.Tensor:
    """``sum_k c_k t_k`` over ``(t_k, c_k)`` pairs, left to right (``0 * like`` for none)."""
    out = None
    for t, c in terms:
        t = t if c == 1.0 else t * c
        out = t if out is None else out + t
    return torch.zeros_like(like) if out is None else out
