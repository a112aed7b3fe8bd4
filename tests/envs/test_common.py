"""Properties every benchmark env has: specs, seeding, partial resets, batch-shape independence, bad input."""

import math

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torchrl.envs import ObservationNorm, TransformedEnv
from torchrl.envs.utils import check_env_specs, step_mdp

from auv_torchrl.envs import CartPoleEnv, MountainCarEnv
from auv_torchrl.random import BatchedStreams

ENVS = [MountainCarEnv, CartPoleEnv]


def _action(env, fill):
    """A valid action batch: thrust index ``fill`` for mountain car, value ``fill - 1`` for cart-pole."""
    if isinstance(env, MountainCarEnv):
        return torch.full(env.batch_size, fill, dtype=torch.int64)
    return torch.full((*env.batch_size, 1), fill - 1.0, dtype=env.dtype)


@pytest.mark.parametrize("cls", ENVS)
@pytest.mark.parametrize("batch_size", [(), (3,), (2, 3)])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_check_env_specs(cls, batch_size, dtype):
    env = cls(batch_size=batch_size, seed=0, dtype=dtype)
    check_env_specs(env, seed=0)
    td = env.rollout(5)
    assert td["next", "reward"].shape == (*batch_size, 5, 1)
    assert td["next", "observation"].dtype == dtype and td["next", "state"].dtype == dtype
    assert env.state_keys == ("state", "step_count") and set(env.state_keys) <= set(env.state_spec.keys())
    for key in ("done", "terminated", "truncated"):
        assert td["next", key].shape == (*batch_size, 5, 1)


@pytest.mark.parametrize("cls", ENVS)
def test_starts_inside_the_start_box_and_uniform(cls):
    env = cls(batch_size=(4000,), seed=3, dtype=torch.float64)
    x = env.reset()["state"]
    u = (x - env.start_low) / (env.start_high - env.start_low)
    assert ((u > 0) & (u < 1)).all()
    # mean and variance of U(0, 1): 1/2 and 1/12, within 5 standard errors
    assert (u.mean(0) - 0.5).abs().max() < 5 * math.sqrt(1 / 12 / 4000)
    assert (u.var(0) - 1 / 12).abs().max() < 5 * math.sqrt(1 / 180 / 4000)


@pytest.mark.parametrize("cls", ENVS)
def test_same_seed_same_numbers(cls):
    def run(seed):
        env = cls(batch_size=(4,), seed=seed)
        td = env.reset()
        out = []
        for _ in range(250):
            td = env.step(td.set("action", _action(env, 2)))
            out.append(td["next", "state"])
            td = env.maybe_reset(step_mdp(td))
        return torch.stack(out)

    a, b, c = run(5), run(5), run(6)
    assert torch.equal(a, b)
    assert not torch.equal(a, c)
    env = cls(batch_size=(4,), seed=5)
    first = env.reset()["state"]
    env.set_seed(5)
    assert torch.equal(env.reset()["state"], first)


@pytest.mark.parametrize("cls", ENVS)
def test_starts_independent_of_batch_shape(cls):
    flat = cls(batch_size=(6,), seed=11).reset()["state"]
    grid = cls(batch_size=(2, 3), seed=11).reset()["state"]
    single = cls(batch_size=(), seed=11).reset()["state"]
    assert torch.equal(grid.reshape(6, -1), flat)
    assert torch.equal(single, flat[0])


@pytest.mark.parametrize("cls", ENVS)
def test_partial_reset_from_the_mask_alone(cls):
    env = cls(batch_size=(4,), seed=2)
    td = env.reset()
    td = step_mdp(env.step(td.set("action", _action(env, 1))))
    before = td.clone()
    mask = torch.tensor([True, False, True, False])
    # what _reset receives on a partial reset: nothing but the mask
    raw = env._reset(TensorDict({"_reset": mask[:, None]}, batch_size=env.batch_size))
    assert raw["step_count"].eq(0).all()
    td.set("_reset", mask[:, None])
    out = env.reset(td)
    assert torch.equal(out["state"][~mask], before["state"][~mask])
    assert out["step_count"][~mask].eq(1).all() and out["step_count"][mask].eq(0).all()
    assert not torch.equal(out["state"][mask], before["state"][mask])
    assert not out["done"].any()


@pytest.mark.parametrize("cls", ENVS)
def test_element_starts_do_not_depend_on_other_resets(cls):
    """Element 1's k-th start is the same whatever the batch size and whenever others reset."""

    def starts_of_element_1(n, masks):
        env = cls(batch_size=(n,), seed=9)
        td = env.reset()
        seen = [td["state"][1].clone()]
        for m in masks:
            td.set("_reset", torch.tensor(m)[:, None])
            td = env.reset(td)
            if m[1]:
                seen.append(td["state"][1].clone())
        return torch.stack(seen)

    a = starts_of_element_1(2, [[True, True], [False, True], [True, True]])
    b = starts_of_element_1(
        5,
        [
            [True, False, True, False, True],
            [False, True, False, False, False],
            [True, False, True, True, True],
            [False, True, False, True, False],
            [True, True, True, True, True],
        ],
    )
    assert torch.equal(a, b)


@pytest.mark.parametrize("cls", ENVS)
def test_auto_reset_rollout_restarts_done_elements(cls):
    env = cls(batch_size=(8,), seed=1, max_steps=30)
    td = env.rollout(95, break_when_any_done=False)
    done = td["next", "done"][..., 0]
    assert done.any()
    nxt, cur = td["next", "state"][:, :-1], td["state"][:, 1:]
    cont = ~done[:, :-1]
    assert torch.equal(nxt[cont], cur[cont])
    assert td["step_count"][:, 1:][~cont].eq(0).all()
    assert td["next", "step_count"].max() == 30
    assert torch.equal(td["next", "truncated"][..., 0], td["next", "step_count"][..., 0] == 30)


def test_no_truncation_when_max_steps_is_none():
    env = MountainCarEnv(batch_size=(2,), seed=0, max_steps=None)
    td = env.reset()
    td["state"] = torch.tensor([[-0.5, 0.0], [-0.5, 0.0]])  # no thrust from the valley: never done
    for _ in range(250):
        td = step_mdp(env.step(td.set("action", _action(env, 1))))
    assert td["step_count"].eq(250).all() and not td["done"].any()


def test_bad_action_messages():
    mc = MountainCarEnv(batch_size=(2,), seed=0)
    with pytest.raises(ValueError, match=r"action: category out of range \[0, 3\), got -1"):
        mc.step(mc.reset().set("action", torch.tensor([0, -1])))
    with pytest.raises(ValueError, match=r"action: expected shape \[2\], got \[2, 1\]"):
        mc.step(mc.reset().set("action", torch.zeros(2, 1, dtype=torch.int64)))
    with pytest.raises(TypeError, match="action: expected an integer"):
        mc.step(mc.reset().set("action", torch.tensor([0.0, 1.0])))
    cp = CartPoleEnv(batch_size=(2,), seed=0)
    with pytest.raises(ValueError, match="action: contains NaN or inf"):
        cp.step(cp.reset().set("action", torch.tensor([[0.0], [float("inf")]])))
    with pytest.raises(ValueError, match="action: contains NaN or inf"):
        cp.step(cp.reset().set("action", torch.tensor([[float("nan")], [0.0]])))
    with pytest.raises(ValueError, match=r"action: expected shape \[2, 1\], got \[2\]"):
        cp.step(cp.reset().set("action", torch.zeros(2)))
    td = cp.reset().set("action", torch.zeros(2, 1))
    td["state"][0, 2] = float("nan")
    with pytest.raises(ValueError, match="state: contains NaN"):
        cp.step(td)
    td = cp.reset().set("action", torch.zeros(2, 1))
    td["state"] = torch.zeros(2, 3)
    with pytest.raises(ValueError, match=r"state: expected shape \[2, 4\], got \[2, 3\]"):
        cp.step(td)


@pytest.mark.parametrize("dtype", [torch.bool, torch.int64, torch.int32])
def test_continuous_action_rejects_bool_and_integer_dtypes(dtype):
    """A bool or integer tensor is never a sample of a continuous spec (issue 12): TypeError naming it."""
    cp = CartPoleEnv(batch_size=(2,), seed=0)
    with pytest.raises(TypeError, match=f"action: expected a floating-point tensor.*got dtype {dtype}"):
        cp.step(cp.reset().set("action", torch.zeros(2, 1, dtype=dtype)))
    cp.step(cp.reset().set("action", torch.zeros(2, 1, dtype=torch.float64)))  # any float dtype is fine


def test_bad_constructor_arguments():
    with pytest.raises(ValueError, match="max_steps"):
        MountainCarEnv(max_steps=0)
    with pytest.raises(ValueError, match="Q: expected shape"):
        CartPoleEnv(Q=torch.ones(3))
    with pytest.raises(ValueError, match="start_half_width"):
        CartPoleEnv(start_half_width=(0.1, 0.1))
    with pytest.raises(ValueError, match="tau_s"):
        CartPoleEnv(tau_s=-1.0)
    with pytest.raises(ValueError, match="R"):
        CartPoleEnv(R=float("nan"))


@pytest.mark.parametrize("cls", ENVS)
def test_tensor_constants_are_buffers(cls):
    """env.to(device) moves specs and buffers (no GPU here to run it): no constant may be a plain attribute."""
    env = cls(batch_size=(2,), seed=0)
    assert not [k for k, v in vars(env).items() if isinstance(v, torch.Tensor)]
    assert len(list(env.buffers())) >= 2


def _state_policy(env):
    """A deterministic policy of the physical state (not of the observation): forward thrust for
    mountain car, a weak stabilising feedback for cart-pole (episodes last tens of steps)."""
    if isinstance(env, MountainCarEnv):
        fn = lambda s: torch.where(s[..., 1] >= 0, 2, 0)
    else:
        fn = lambda s: (s * torch.tensor([0.5, 1.0, -8.0, -1.0], dtype=s.dtype)).sum(-1, keepdim=True)
    return TensorDictModule(fn, in_keys=["state"], out_keys=["action"])


@pytest.mark.parametrize("cls", ENVS)
def test_observation_transform_keeps_the_dynamics(cls):
    """ObservationNorm on "observation" changes what a policy sees, never the state (issue 12):
    same states, rewards and episode lengths as without the transform, and check_env_specs passes."""
    kw = dict(batch_size=(8,), seed=3, dtype=torch.float64)

    def transformed():
        return TransformedEnv(cls(**kw), ObservationNorm(loc=0.5, scale=10.0, in_keys=["observation"]))

    check_env_specs(transformed(), seed=0)
    plain, norm = cls(**kw), transformed()
    a = plain.rollout(250, _state_policy(plain), break_when_any_done=False)
    b = norm.rollout(250, _state_policy(plain), break_when_any_done=False)
    assert a["next", "done"].sum() >= 8  # every element ended an episode and restarted
    for key in (("next", "state"), ("next", "reward"), ("next", "done"), ("next", "step_count")):
        assert torch.equal(a[key], b[key])
    assert torch.allclose(b["next", "observation"], a["next", "observation"] * 10.0 + 0.5)


@pytest.mark.parametrize("cls", ENVS)
def test_reset_draws_the_start_law_from_the_element_streams(cls):
    """Starts are start_low + (start_high - start_low) u with u from BatchedStreams(seed): the start law
    the recipes' runs are seeded with, element by element."""
    env = cls(batch_size=(5,), seed=21, dtype=torch.float64)
    u = BatchedStreams((5,), 21, block=128, dtype=torch.float64).uniform(env.start_uniforms)
    assert torch.equal(env.reset()["state"], env.start_low + (env.start_high - env.start_low) * u)


@pytest.mark.parametrize("cls", ENVS)
def test_transition_is_pure_and_truncates_from_the_step_count(cls):
    env = cls(batch_size=(3,), seed=0, max_steps=10, dtype=torch.float64)
    td = env.reset()
    td["step_count"] = torch.tensor([[0], [8], [9]])
    td["action"] = _action(env, 1)
    before = td.clone()
    out = env.transition(td)
    assert (td == before).all()  # the input is left unchanged
    assert out["step_count"][:, 0].tolist() == [1, 9, 10]
    assert out["truncated"][:, 0].tolist() == [False, False, True]
    assert torch.equal(out["done"], out["terminated"] | out["truncated"])
    assert set(env.state_keys) | {"observation", "reward", "terminated", "truncated", "done"} == set(out.keys())
    # any leading dims: a [2, 3] batch of the same rows gives the same rows
    grid = env.transition(torch.stack([td, td]))
    assert grid.batch_size == (2, 3) and torch.equal(grid["state"][1], out["state"])


@pytest.mark.parametrize("cls", ENVS)
def test_transition_compiles_to_one_graph(cls):
    """The runner compiles ``transition`` (issue 9): one graph, no break."""
    env = cls(batch_size=(4,), seed=0)
    td = env.reset().set("action", _action(env, 2))
    explanation = torch._dynamo.explain(env.transition)(td)
    assert explanation.graph_count == 1 and explanation.graph_break_count == 0


@pytest.mark.parametrize("cls", ENVS)
def test_fast_auto_reset_equals_torchrl_generic_one(cls):
    """The envs' maybe_reset gives what EnvBase.maybe_reset gives (new starts on the done elements,
    TorchRL's pad=0 on their other entries, the rest kept), step after step."""
    from torchrl.envs import EnvBase

    a, b = cls(batch_size=(6,), seed=4, max_steps=5), cls(batch_size=(6,), seed=4, max_steps=5)
    ta, tb = a.reset(), b.reset()
    resets = 0
    for t in range(12):
        act = _action(a, t % 3)
        ta = step_mdp(a.step(ta.set("action", act))).set("loc", torch.full((6, 2), 3.0))
        tb = step_mdp(b.step(tb.set("action", act.clone()))).set("loc", torch.full((6, 2), 3.0))
        resets += int(ta["done"].sum())
        ta, tb = a.maybe_reset(ta), EnvBase.maybe_reset(b, tb)
        assert set(ta.keys()) == set(tb.keys()) and (ta == tb).all(), t
    assert resets >= 6


@pytest.mark.parametrize("cls", ENVS)
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_transition_rows_do_not_depend_on_the_batch_size(cls, dtype):
    """Element r's step is bitwise the same alone and in batches whose vectorised loops end at different
    rows (odd sizes around the SIMD widths, and a large one)."""
    env = cls(dtype=dtype)
    g = torch.Generator().manual_seed(0)
    n = 1037
    td = env.start_states(torch.rand(n, env.start_uniforms, generator=g, dtype=torch.float64))
    if cls is CartPoleEnv:
        td["state"] = td["state"] * 30  # far from the start box: many elements terminate
        td["action"] = (torch.randn(n, 1, generator=g) * 2).to(dtype)
    else:
        td["action"] = torch.randint(0, 3, (n,), generator=g)
    rows = [env.transition(td[i : i + 1]) for i in range(n)]
    for size in (1, 3, 7, 9, 17, 33, n):
        whole = env.transition(td[:size])
        for key in ("state", "reward", "terminated", "observation"):
            assert torch.equal(whole[key], torch.cat([r[key] for r in rows[:size]])), (size, key)
    assert whole["terminated"].any() or cls is MountainCarEnv


@pytest.mark.parametrize("cls", ENVS)
def test_run_type_checks_runs_torchrl_own_output_processing(cls, monkeypatch):
    """_step_proc_data skips TorchRL's generic pass only while run_type_checks is off (the default); on,
    TorchRL's own pass (its spec type checks) runs on every step and passes."""
    from torchrl.envs import EnvBase

    calls = []
    generic = EnvBase._step_proc_data
    monkeypatch.setattr(EnvBase, "_step_proc_data", lambda self, td: calls.append(1) or generic(self, td))
    env = cls(batch_size=(3,), seed=0)
    env.rollout(4, break_when_any_done=False)
    assert calls == []
    env.run_type_checks = True
    td = env.rollout(4, break_when_any_done=False)
    assert len(calls) == 4 and td["next", "reward"].shape == (3, 4, 1)
