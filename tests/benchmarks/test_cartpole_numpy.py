"""benchmarks/_cartpole_numpy.py (the peer comparison's numpy cart-pole) gives CartPoleEnv's transitions, start law
and step cap; its MushroomRL wrapper (skipped without the ``peers`` extra) steps the same numpy dynamics."""

import importlib.util
import math
from pathlib import Path

import numpy as np
import pytest
import torch
from scipy import stats
from tensordict import TensorDict

from auv_torchrl.envs.cartpole import CartPoleEnv

_spec = importlib.util.spec_from_file_location(
    "_cartpole_numpy", Path(__file__).resolve().parents[2] / "benchmarks" / "_cartpole_numpy.py"
)
cpn = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(cpn)


def _torch_step(env, state, action):
    td = TensorDict(
        {
            "state": torch.as_tensor(state),
            "step_count": torch.zeros(len(state), 1, dtype=torch.int64),
            "action": torch.as_tensor(action),
        },
        batch_size=[len(state)],
    )
    nxt = env.transition(td)
    return nxt["state"].numpy(), nxt["reward"][:, 0].numpy(), nxt["terminated"][:, 0].numpy()


def test_numpy_step_is_the_envs_transition():
    env = CartPoleEnv(max_steps=200, dtype=torch.float64)
    cp = cpn.NumpyCartPole(env)
    rng = np.random.default_rng(1)
    # states across and beyond the termination box, actions beyond the clip bound (both sides)
    state = rng.uniform(-1, 1, (500, 4)) * np.array([1.6, 3.0, 0.6, 4.0])
    action = rng.uniform(-3, 3, (500, 1))
    want_x, want_r, want_t = _torch_step(env, state, action)
    got = [cp.step(s, a) for s, a in zip(state, action)]
    np.testing.assert_allclose(np.stack([g[0] for g in got]), want_x, rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(np.array([g[1] for g in got]), want_r, rtol=1e-12, atol=1e-14)
    assert np.array_equal(np.array([g[2] for g in got]), want_t)
    assert 0 < want_t.sum() < len(want_t)  # both outcomes were exercised


def test_numpy_trajectory_follows_the_env_until_it_terminates():
    env = CartPoleEnv(max_steps=200, dtype=torch.float64)
    cp = cpn.NumpyCartPole(env)
    rng = np.random.default_rng(2)
    x_np = x_t = cp.start(rng)[None]
    x_np = x_np[0]
    for a in rng.normal(0, 0.5, (400, 1)):
        x_np, r_np, term = cp.step(x_np, a)
        x_t, r_t, term_t = _torch_step(env, x_t, a[None])
        np.testing.assert_allclose(x_np, x_t[0], rtol=1e-10, atol=1e-13)
        assert math.isclose(r_np, r_t[0], rel_tol=1e-10) and term == bool(term_t[0])
        if term:
            break
    assert term  # an open-loop unstable pole falls within 400 steps


def test_numpy_start_law_is_the_envs_uniform_box():
    env = CartPoleEnv(max_steps=200, dtype=torch.float64)
    cp = cpn.NumpyCartPole(env)
    starts = np.stack([cp.start(np.random.default_rng(s)) for s in range(2000)])
    low, high = env.start_low.numpy(), env.start_high.numpy()
    for j in range(4):  # each coordinate U(low_j, high_j) (Kolmogorov-Smirnov)
        assert stats.kstest(starts[:, j], stats.uniform(low[j], high[j] - low[j]).cdf).pvalue > 1e-3
    assert cp.max_steps == env.max_steps == 200


def test_numpy_cartpole_rejects_other_envs():
    with pytest.raises(TypeError, match="env"):
        cpn.NumpyCartPole("cartpole")
    with pytest.raises(ValueError, match="max_steps"):
        cpn.NumpyCartPole(CartPoleEnv(max_steps=None))


def test_mushroom_env_steps_the_numpy_dynamics_with_the_envs_horizon():
    pytest.importorskip("mushroom_rl")
    from mushroom_rl.core import Agent, Core
    from mushroom_rl.policy import Policy

    env = CartPoleEnv(max_steps=200, dtype=torch.float64)
    cp = cpn.NumpyCartPole(env)
    menv = cpn.mushroom_env(0.99, seed=3)
    assert menv.info.horizon == env.max_steps and menv.info.gamma == 0.99
    x = menv.reset()
    for a in (np.array([0.3]), np.array([-2.0]), np.array([1.5])):
        want = cp.step(x, a)
        got = menv.step(a)
        np.testing.assert_array_equal(got[0], want[0])
        assert got[1] == want[1] and got[2] == want[2]
        x = got[0]
    with pytest.raises(ValueError, match="gamma"):
        cpn.mushroom_env(0.0)

    class Zero(Policy):  # a = 0: the unstable pole falls well before the cap
        def draw_action(self, state):
            return np.zeros(1)

    class Hold(Agent):
        def fit(self, dataset, **info):
            pass

    class Lqr(Policy):  # a = K* x, the discrete LQR gain, keeps every start up: episodes end at the horizon
        def draw_action(self, state):
            return k @ state

    from auv_torchrl.envs import references

    k = np.asarray(references.cartpole_lqr(env)[0], dtype=np.float64).reshape(1, 4)
    for policy, falls in ((Zero(), True), (Lqr(), False)):
        core = Core(Hold(menv.info, policy), cpn.mushroom_env(0.99, seed=4))
        data = core.evaluate(n_episodes=3, quiet=True)
        lengths = np.diff(np.flatnonzero([True] + [s[-1] for s in data]))
        assert len(lengths) == 3
        assert (lengths < 200).all() if falls else (lengths == 200).all()
