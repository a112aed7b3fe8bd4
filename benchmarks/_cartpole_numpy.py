"""The linearised cart-pole of ``auv_torchrl.envs.cartpole`` (thesis 6.3.1, eq. 6.4) in numpy, one env at a time,
and as a MushroomRL ``Environment`` (``mushroom_env``) for the peer comparison of ``benchmarks/peers.py``.

Every constant (A, B, Q, R, bounds, start box, step cap) is read from a ``CartPoleEnv``, so the two cannot
drift apart; importing this module needs numpy and auv_torchrl only (MushroomRL is imported by
``mushroom_env`` alone).
"""

from __future__ import annotations

import numpy as np
import torch

from auv_torchrl.envs.cartpole import CartPoleEnv


class NumpyCartPole:
    """Eq. 6.4 on one state ``[4]`` in float64 numpy: ``x' = A x + B a`` with ``a`` clipped to
    ``[-action_max, action_max]``, reward ``-(x^T Q x + a R a)`` on the state the action is taken in,
    terminated when ``|p'| > p_max`` or ``|theta'| > theta_max``, starts uniform in the env's start box,
    ``max_steps`` steps at most (the MushroomRL horizon).

    Args:
        env: the ``CartPoleEnv`` whose constants to copy (default: the recipe's, ``CartPoleEnv(max_steps=200)``).
    """

    def __init__(self, env: CartPoleEnv | None = None):
        env = CartPoleEnv(max_steps=200, dtype=torch.float64) if env is None else env
        if not isinstance(env, CartPoleEnv):
            raise TypeError(f"env: expected a CartPoleEnv, got {type(env).__name__}")
        if env.max_steps is None:
            raise ValueError("env: needs a max_steps (MushroomRL's horizon)")
        as_np = lambda t: t.detach().cpu().to(torch.float64).numpy().copy()
        self.A, self.B, self.Q = as_np(env.A), as_np(env.B), as_np(env.Q)
        self.start_low, self.start_high = as_np(env.start_low), as_np(env.start_high)
        self.R, self.p_max, self.theta_max = env.R, env.p_max, env.theta_max
        self.action_max, self.max_steps = env.action_max, env.max_steps

    def start(self, rng: np.random.Generator) -> np.ndarray:
        """A start state ``[4]`` from the env's uniform start law."""
        return self.start_low + (self.start_high - self.start_low) * rng.random(4)

    def step(self, state: np.ndarray, action) -> tuple[np.ndarray, float, bool]:
        """``(next_state [4], reward, terminated)`` for ``state [4]`` and a scalar or ``[1]`` action."""
        a = float(np.clip(np.asarray(action, dtype=np.float64).reshape(-1)[0], -self.action_max, self.action_max))
        next_state = self.A @ state + self.B * a
        reward = -float(state @ self.Q @ state) - self.R * a * a
        terminated = bool(abs(next_state[0]) > self.p_max or abs(next_state[2]) > self.theta_max)
        return next_state, reward, terminated


def mushroom_env(gamma: float, seed: int = 0, env: CartPoleEnv | None = None):
    """``NumpyCartPole`` as a MushroomRL ``Environment`` with discount ``gamma`` and horizon ``max_steps``;
    starts drawn from ``numpy.random.default_rng(seed)``. Needs ``mushroom-rl`` (the ``peers`` extra)."""
    from mushroom_rl.core import Environment, MDPInfo
    from mushroom_rl.utils import spaces

    if not 0 < gamma <= 1:
        raise ValueError(f"gamma: must be in (0, 1], got {gamma}")

    class MushroomCartPole(Environment):
        def __init__(self):
            self.cp = NumpyCartPole(env)
            self.rng = np.random.default_rng(seed)
            self._state = None
            high = np.array([self.cp.p_max, np.inf, self.cp.theta_max, np.inf])
            info = MDPInfo(
                spaces.Box(-high, high),
                spaces.Box(-np.full(1, self.cp.action_max), np.full(1, self.cp.action_max)),
                gamma,
                self.cp.max_steps,
            )
            super().__init__(info)

        def reset(self, state=None):
            self._state = self.cp.start(self.rng) if state is None else np.asarray(state, dtype=np.float64)
            return self._state

        def step(self, action):
            self._state, reward, terminated = self.cp.step(self._state, action)
            return self._state, reward, terminated, {}

    return MushroomCartPole()
