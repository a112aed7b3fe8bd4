"""``CartPoleEnv(compile_step=True)``: TorchRL's step path through one compiled graph per step gives the eager
env's trajectories (same seed, restarts included), the same errors for bad input, and TorchRL's semantics."""

import pytest
import torch
from torchrl.envs import EnvBase, ObservationNorm, TransformedEnv
from torchrl.envs.utils import check_env_specs, step_mdp

from auv_torchrl.envs import CartPoleEnv
from auv_torchrl.envs._base import _POOL_DEPTH, StartPool
from auv_torchrl.random import BatchedStreams

N = 6
# the direct inductor compile must work here (its fallback to torch.compile warns "compile_step: ...")
pytestmark = pytest.mark.filterwarnings("error:compile_step")


def _actions(steps, dtype, seed=0):
    g = torch.Generator().manual_seed(seed)
    return (torch.rand(steps, N, 1, generator=g, dtype=torch.float64) * 4 - 2).to(dtype)  # some clipped


def _pair(dtype=torch.float32, **kw):
    kw = dict(batch_size=(N,), seed=7, dtype=dtype, **kw)
    return CartPoleEnv(**kw), CartPoleEnv(compile_step=True, **kw)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_rollout_gives_the_eager_trajectories(dtype):
    """Same seed, same actions: the compiled rollout's states, rewards and flags are the eager ones (within
    rounding; the done flags and step counts exactly), over more restarts per element than the prefetched
    pool holds (its refills included)."""
    eager, compiled = _pair(dtype, max_steps=4)
    actions = _actions(60, dtype)
    runs = []
    for env in (eager, compiled):
        env.set_seed(7)
        td, out = env.reset(), []
        for t in range(60):
            data, td = env.step_and_maybe_reset(td.set("action", actions[t]))
            out.append(data.clone())
        runs.append(torch.stack(out, 1))
    a, b = runs
    restarts = int(a["next", "done"].sum(1).min())
    assert restarts > _POOL_DEPTH  # every element used its prefetched draws up and refilled
    for key in (("next", "done"), ("next", "terminated"), ("next", "truncated"), ("next", "step_count"), "step_count"):
        assert torch.equal(a[key], b[key]), key
    tol = dict(rtol=1e-6, atol=1e-7) if dtype == torch.float32 else dict(rtol=1e-12, atol=1e-14)
    for key in ("state", ("next", "state"), ("next", "observation"), ("next", "reward"), "observation"):
        torch.testing.assert_close(a[key], b[key], **tol)
    assert set(a.keys(True)) == set(b.keys(True))


def test_rollout_and_step_paths_agree_with_torchrl_own_loop():
    """``rollout`` (TorchRL's loop over this env's ``step_and_maybe_reset``) equals TorchRL's generic
    ``step`` + ``step_mdp`` + ``EnvBase.maybe_reset`` on the compiled env, and the eager env's rollout."""
    actions = _actions(40, torch.float32, seed=1)
    policy_calls = iter(range(40))

    def policy(td):
        return td.set("action", actions[next(policy_calls)])

    eager, compiled = _pair(max_steps=5)
    got = compiled.rollout(40, policy, break_when_any_done=False)
    policy_calls = iter(range(40))
    want = eager.rollout(40, policy, break_when_any_done=False)
    assert torch.equal(got["next", "done"], want["next", "done"])
    torch.testing.assert_close(got["next", "state"], want["next", "state"], rtol=1e-6, atol=1e-7)

    other = CartPoleEnv(batch_size=(N,), seed=7, max_steps=5, compile_step=True)
    td, states = other.reset(), []
    for t in range(40):
        td = other.step(td.set("action", actions[t]))
        states.append(td["next", "state"])
        td = EnvBase.maybe_reset(other, step_mdp(td))  # TorchRL's reset path: _reset with the "_reset" mask
    torch.testing.assert_close(torch.stack(states, 1), got["next", "state"], rtol=1e-6, atol=1e-7)


def test_bad_input_raises_the_eager_errors():
    env = CartPoleEnv(batch_size=(2,), seed=0, compile_step=True)
    td = env.reset()
    with pytest.raises(ValueError, match="action: contains NaN or inf"):
        env.step_and_maybe_reset(td.clone().set("action", torch.tensor([[0.0], [float("inf")]])))
    with pytest.raises(ValueError, match="action: contains NaN or inf"):
        env.step(td.clone().set("action", torch.tensor([[float("nan")], [0.0]])))
    with pytest.raises(ValueError, match=r"action: expected shape \[2, 1\], got \[2\]"):
        env.step_and_maybe_reset(td.clone().set("action", torch.zeros(2)))
    with pytest.raises(TypeError, match="action: expected a floating-point tensor"):
        env.step_and_maybe_reset(td.clone().set("action", torch.zeros(2, 1, dtype=torch.int64)))
    bad = td.clone().set("action", torch.zeros(2, 1))
    bad["state"][1, 0] = float("nan")
    with pytest.raises(ValueError, match="state: contains NaN or inf"):
        env.step_and_maybe_reset(bad)
    bad = td.clone().set("action", torch.zeros(2, 1))
    bad["state"] = torch.zeros(2, 3)
    with pytest.raises(ValueError, match=r"state: expected shape \[2, 4\], got \[2, 3\]"):
        env.step_and_maybe_reset(bad)
    # a rejected step consumed nothing: the next valid step is the one a fresh env takes
    fresh = CartPoleEnv(batch_size=(2,), seed=0, compile_step=True)
    ok = torch.full((2, 1), 0.5)
    a = env.step_and_maybe_reset(td.clone().set("action", ok))[1]
    b = fresh.step_and_maybe_reset(fresh.reset().set("action", ok))[1]
    assert (a == b).all()
    with pytest.raises(TypeError, match="compile_step: expected a bool"):
        CartPoleEnv(compile_step=1)


def test_specs_seeding_and_observation_transforms():
    """check_env_specs passes; set_seed restarts the prefetched draws (the same starts as a fresh env); an
    observation transform on top changes what is seen, not the dynamics."""
    env = CartPoleEnv(batch_size=(N,), seed=3, compile_step=True, dtype=torch.float64)
    check_env_specs(env, seed=0)
    env.rollout(30, break_when_any_done=False)
    env.set_seed(3)
    first = CartPoleEnv(batch_size=(N,), seed=3, dtype=torch.float64).reset()["state"]
    assert torch.equal(env.reset()["state"], first)
    plain = CartPoleEnv(batch_size=(N,), seed=3, dtype=torch.float64)
    norm = TransformedEnv(
        CartPoleEnv(batch_size=(N,), seed=3, compile_step=True, dtype=torch.float64),
        ObservationNorm(loc=0.5, scale=10.0, in_keys=["observation"]),
    )
    td_a, td_b = plain.reset(), norm.reset()
    for t in range(80):
        act = torch.full((N, 1), 0.3 * (-1) ** (t // 7), dtype=torch.float64)
        da, td_a = plain.step_and_maybe_reset(td_a.set("action", act))
        db, td_b = norm.step_and_maybe_reset(td_b.set("action", act.clone()))
        assert torch.equal(da["next", "done"], db["next", "done"])
        torch.testing.assert_close(db["next", "state"], da["next", "state"], rtol=1e-12, atol=1e-14)
        torch.testing.assert_close(db["next", "observation"], da["next", "observation"] * 10.0 + 0.5)


def test_start_pool_reads_each_stream_in_order():
    """StartPool.take (masked and full) gives exactly the draws of the element's own stream, in order,
    across refills: the numbers of BatchedStreams.uniform_at on a separate copy of the streams."""
    n, k, depth = 5, 3, 4
    pool = StartPool(BatchedStreams((n,), 11, block=16, dtype=torch.float64), k, depth, "cpu")
    reference = BatchedStreams((n,), 11, block=16, dtype=torch.float64)
    g = torch.Generator().manual_seed(0)
    for t in range(30):
        mask = torch.rand(n, generator=g) < 0.6 if t % 5 else None
        got = pool.take(mask)
        rows = torch.arange(n) if mask is None else mask.nonzero().squeeze(-1)
        assert torch.equal(got[rows], reference.uniform_at(rows, k)), t
        if mask is not None:
            assert got[~mask].eq(0).all()


@pytest.mark.parametrize("nested", [False, True])
def test_step_mdp_root_is_torchrl_one(nested):
    """The root the compiled step_and_maybe_reset returns has TorchRL's step_mdp keys and values (extra root
    entries such as a policy's outputs kept, reward and "next" dropped, nested entries too), step by step."""
    eager, compiled = _pair(max_steps=3)
    actions = _actions(8, torch.float32, seed=2)
    ta, tb = eager.reset(), compiled.reset()
    for t in range(8):
        for td in (ta, tb):
            td.set("action", actions[t].clone()).set("loc", torch.full((N, 2), float(t)))
            if nested:
                td.set(("policy", "hidden"), torch.full((N, 3), float(t)))
        da, ta = eager.step_and_maybe_reset(ta)
        db, tb = compiled.step_and_maybe_reset(tb)
        assert set(ta.keys(True)) == set(tb.keys(True)) and "reward" not in tb.keys()
        assert set(da.keys(True)) == set(db.keys(True))
        assert (ta == tb).all() and (da == db).all(), t


def test_pickled_env_compiles_its_own_step():
    """A compiled env pickles (e.g. for a worker process) and its copy steps with the same numbers."""
    import pickle

    env = CartPoleEnv(batch_size=(N,), seed=7, compile_step=True)
    td = env.reset().set("action", torch.full((N, 1), 0.2))
    env.step_and_maybe_reset(td.clone())
    copy = pickle.loads(pickle.dumps(env))
    a, b = env.step_and_maybe_reset(td.clone())[1], copy.step_and_maybe_reset(td.clone())[1]
    assert (a == b).all()


def test_reseeding_between_reset_and_step_reads_the_new_streams():
    """set_seed after reset, then a step (no reset in between): the restarts come from the new seed's
    streams, as in eager mode (the pool is refilled on reseeding, never read past its end)."""
    eager, compiled = _pair(max_steps=1)  # every element restarts after every step
    for env in (eager, compiled):
        env.reset()
        env.set_seed(123)
    td = CartPoleEnv(batch_size=(N,), seed=5).reset()  # a start that consumes neither env's draws
    act = torch.zeros(N, 1)
    a = eager.step_and_maybe_reset(td.clone().set("action", act))[1]
    b = compiled.step_and_maybe_reset(td.clone().set("action", act))[1]
    assert (a == b).all()


@pytest.mark.parametrize("batch", [(3, 7), (37,)])
def test_batch_shapes_and_input_layouts(batch):
    """Any batch shape (a tail beyond the vector width, two batch dims): the compiled rollout's flags equal the
    eager env's and its states agree within rounding; a row-major or a column-major state gives the same step
    (the compiled step is built for one layout and converts the other)."""
    kw = dict(batch_size=batch, seed=4, max_steps=4)
    eager, compiled = CartPoleEnv(**kw), CartPoleEnv(compile_step=True, **kw)
    g = torch.Generator().manual_seed(3)
    actions = torch.rand(30, *batch, 1, generator=g) * 4 - 2
    runs = []
    for env in (eager, compiled):
        td, out = env.reset(), []
        for t in range(30):
            data, td = env.step_and_maybe_reset(td.set("action", actions[t]))
            out.append(data.clone())
        runs.append(torch.stack(out, -1))
    a, b = runs
    assert int(a["next", "done"].sum()) > 0
    for key in (("next", "done"), ("next", "terminated"), ("next", "truncated"), ("next", "step_count")):
        assert torch.equal(a[key], b[key]), key
    torch.testing.assert_close(a["next", "state"], b["next", "state"], rtol=1e-6, atol=1e-7)
    td = CartPoleEnv(**kw).reset().set("action", actions[0])
    row = td.clone().set("state", td["state"].contiguous())
    col = td.clone().set("state", td["state"].movedim(-1, 0).contiguous().movedim(0, -1))
    assert row["state"].stride() != col["state"].stride()
    assert (compiled.step(row)["next"] == compiled.step(col)["next"]).all()


def test_compile_tensor_fn_folds_restacked_columns():
    """compile_tensor_fn gives the eager function's values, and the stack a graph unbinds again is folded away
    (the columns are used directly); a stack unbound along another dim is kept."""
    from torch.fx.experimental.proxy_tensor import make_fx

    from auv_torchrl.envs._base import _fold_stack_unbind, compile_tensor_fn

    def fn(x, y):
        first = torch.stack([x * 2, x + y], -1)  # [n, 2], unbound along the same dim: folded
        second = torch.stack([x, y], 0)  # [2, n], unbound along dim 1: kept
        a, b = first.unbind(-1)
        return a * b, torch.stack(second.unbind(1), 0).sum(0)

    x, y = torch.randn(5, dtype=torch.float64), torch.randn(5, dtype=torch.float64)
    graph = make_fx(fn, tracing_mode="fake", _allow_non_fake_inputs=True)(x, y)
    stacks = lambda: sum(node.target is torch.ops.aten.stack.default for node in graph.graph.nodes)
    assert stacks() == 3
    _fold_stack_unbind(graph)
    assert stacks() == 2
    want = fn(x, y)
    for got in (graph(x, y), compile_tensor_fn(fn, (x, y), "compile_step")(x, y)):
        for g, w in zip(got, want):
            torch.testing.assert_close(g, w, rtol=1e-15, atol=0)


def test_collector_gives_the_eager_batches():
    """TorchRL's ``Collector`` (its shuttle TensorDict stepped by ``step_and_maybe_reset``, batches written from
    it) over the compiled env gives the eager env's batches: same flags and step counts, states within rounding,
    same keys, across restarts and batch boundaries."""
    from tensordict.nn import TensorDictModule
    from torchrl.collectors import Collector

    torch.manual_seed(0)
    linear = torch.nn.Linear(4, 1)
    batches = []
    for compile_step in (False, True):
        env = CartPoleEnv(batch_size=(N,), seed=3, max_steps=6, compile_step=compile_step)
        policy = TensorDictModule(linear, in_keys=["observation"], out_keys=["action"])
        collector = Collector(env, policy, frames_per_batch=N * 20, total_frames=N * 60)
        batches.append(torch.cat([batch.clone() for batch in collector], 1))
        collector.shutdown()
    a, b = batches
    assert int(a["next", "done"].sum()) > N  # several restarts per element
    assert set(a.keys(True)) == set(b.keys(True))
    exact = (("next", "done"), ("next", "truncated"), ("next", "step_count"), "step_count", ("collector", "traj_ids"))
    for key in exact:
        assert torch.equal(a[key], b[key]), key
    for key in ("state", ("next", "state"), ("next", "reward"), "action"):
        torch.testing.assert_close(a[key], b[key], rtol=1e-6, atol=1e-7)


def test_compile_tensor_fn_takes_in_place_ops_and_constants():
    """A function with in-place ops on its intermediates and a captured constant tensor (as mountain car's
    dynamics) compiles directly (no fallback warning: the module's filter makes it an error), gives the eager
    values and leaves its inputs alone."""
    from auv_torchrl.envs._base import compile_tensor_fn

    table = torch.tensor([-1.0, 0.0, 1.0], dtype=torch.float64)

    def fn(x, i):
        v = (x + table.take(i)).sub_(torch.cos(3 * x), alpha=0.0025).clamp_(-0.07, 0.07)
        p = x * 2
        p.clamp_(-1.2, 0.5)
        return v, p

    x = torch.linspace(-2, 2, 11, dtype=torch.float64)
    i = torch.arange(11) % 3
    before = x.clone()
    for got, want in zip(compile_tensor_fn(fn, (x, i), "compile_step")(x, i), fn(x, i)):
        torch.testing.assert_close(got, want, rtol=1e-15, atol=0)
    assert torch.equal(x, before)


def test_compile_tensor_fn_takes_scalar_constants_through_views_and_eager_only_checks():
    """A captured 0-d constant reshaped by a view op (inductor lowers a 0-d ``get_attr`` to a bare ``Constant``,
    which its view lowerings cannot take: ``_inline_scalar_constants`` makes it a ``full``) and an eager-only input
    check (``check_finite``, a host read: skipped while tracing, as under ``torch.compile``) compile directly and
    give the eager values; the eager function still raises on a NaN."""
    from auv_torchrl.checks import check_finite
    from auv_torchrl.envs._base import compile_tensor_fn

    scale = torch.tensor(55.0, dtype=torch.float64)

    def fn(x):
        check_finite(x=x)
        return (x * scale.unsqueeze(-1).expand(x.shape[-1]) + scale,)

    x = torch.randn(4, 3, dtype=torch.float64)
    torch.testing.assert_close(compile_tensor_fn(fn, (x,), "compile_step")(x)[0], fn(x)[0], rtol=1e-15, atol=0)
    with pytest.raises(ValueError, match="x: contains NaN"):
        fn(torch.full((4, 3), float("nan"), dtype=torch.float64))


def test_compile_tensor_fn_compiles_the_cable_env_transition_directly():
    """The cable-tracking env's transition (the Ictineu model, camera and discrete reward of 6.2.1) as one tensor
    function compiles on the direct path (no fallback warning: the module's filter makes it an error) and gives the
    eager transition's next state within float32 rounding (flags and counts exactly)."""
    from tensordict import TensorDict

    from auv_torchrl.envs._base import compile_tensor_fn
    from auv_torchrl.envs.cable_tracking import CableTrackingEnv
    from auv_torchrl.envs.cable_tracking.env import START_UNIFORMS

    n = 4
    env = CableTrackingEnv(batch_size=(n,), seed=0, reward="discrete")
    keys = env.state_keys
    td = env.start_states(torch.rand(n, START_UNIFORMS, generator=torch.Generator().manual_seed(0)))
    action = torch.rand(n, 2, generator=torch.Generator().manual_seed(1)) * 2 - 1
    args = (action, *[td.get(k).clone() for k in keys])

    def step(a, *state):
        return tuple(env.transition(TensorDict(dict(zip(keys, state)), batch_size=(n,)).set("action", a)).values())

    got, want = compile_tensor_fn(step, args, "compile_step")(*args), step(*args)
    assert len(got) == len(want) > len(keys)
    for g, w in zip(got, want):
        if w.is_floating_point():
            torch.testing.assert_close(g, w, rtol=1e-5, atol=1e-5)
        else:
            assert torch.equal(g, w)
