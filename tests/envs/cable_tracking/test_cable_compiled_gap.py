"""The reality gap's noise under torch.compile: the per-element streams' draws are an opaque op of the compiled
transition (no graph break, no guard on the streams' position), so a compiled step draws what the eager step draws,
across a refill of the streams' blocks, without recompiling; a copy of the env draws from its own streams."""

import copy

import torch
import torch._dynamo.config as dynamo_config

from auv_torchrl.envs.cable_tracking import CableTrackingEnv, RealityGap


def _env():
    return CableTrackingEnv(reward="continuous", reality_gap=RealityGap(seed=2), batch_size=(3,), seed=5)


def _steps(env, transition, n):
    row_major = lambda x: x.clone(memory_format=torch.contiguous_format)
    td = env.reset().select(*env.state_keys).apply(row_major)
    gen = torch.Generator().manual_seed(0)
    frames = []
    for _ in range(n):
        action = torch.rand(3, 2, generator=gen) * 0.4 - 0.2
        nxt = transition(td.clone().set("action", action))
        frames.append(nxt["frame"].clone())
        # row-major, as a runner keeps its state (a compiled step's outputs have other strides)
        td = nxt.select(*env.state_keys).apply(row_major)
    return torch.stack(frames)


def test_a_compiled_transition_draws_the_eager_noise_across_a_refill_without_recompiling():
    steps = 360  # the streams' block (1024 uniforms per element) runs out after 341 steps of 3 draws
    eager_env, compiled_env = _env(), _env()
    eager = _steps(eager_env, eager_env.transition, steps)
    torch._dynamo.reset()
    with dynamo_config.patch(error_on_recompile=True):
        compiled = _steps(compiled_env, torch.compile(compiled_env.transition, fullgraph=True), steps)
    # the frames carry the noise and the dropped frames: the same draws give them within rounding of the dynamics
    torch.testing.assert_close(compiled, eager, rtol=0, atol=1e-4)
    assert torch.equal(compiled_env._streams._pos, eager_env._streams._pos)
    assert torch.equal(compiled_env._streams._buf, eager_env._streams._buf)


def test_a_copy_of_the_env_draws_from_its_own_streams_when_compiled():
    env = _env()
    env.reset()  # (the streams' first block drawn)
    twin = copy.deepcopy(env)
    before = env._streams.state_dict()
    _steps(twin, torch.compile(twin.transition, fullgraph=True), 3)
    assert torch.equal(env._streams._buf, before["buf"]) and torch.equal(env._streams._pos, before["pos"])
    assert twin._streams._pos.tolist() == [3 + 3 + 3 * 3] * 3  # the two resets and 3 steps of 3 draws
