"""CableTrackingEnv: specs, rewards and terminations at their boundaries (6.2.1, 6.4.2), the surge
rule, long runs (6.4.5), altitude changes (6.4.6), the reality gap, seeding, gymnasium."""

import math

import gymnasium
import numpy as np
import pytest
import torch
from tensordict.nn import TensorDictModule
from torchrl.envs import ObservationNorm, TransformedEnv
from torchrl.envs.utils import check_env_specs

from auv_torchrl.envs.cable_tracking import LAYOUTS, CableTrackingEnv, RealityGap, make_layout
from auv_torchrl.envs.cable_tracking.camera import PinholeCamera
from auv_torchrl.envs.cable_tracking.env import SEABED_DEPTH_M, ZONE_THETA, ZONE_X_G, observe

W = PinholeCamera().half_width
NO_GAP = dict(
    damping_std=0.0,
    added_mass_std=0.0,
    tau_p_std=0.0,
    theta_noise_deg=0.0,
    x_g_noise=0.0,
    drop_prob=0.0,
    current_mps=0.0,
)


def pose(td):
    return td["pose"]


def surge(td):
    return td["velocity"][..., 0]


def proportional(obs, k=(2.0, 0.5, 2.0, 0.3)):
    """A hand-written P(D) controller: sway towards the cable (x_g > 0: it lies to starboard) and
    yaw towards its heading (Theta > 0: it veers to starboard)."""
    theta, dtheta, x_g, dx_g = obs.unbind(-1)
    return torch.stack([k[0] * x_g + k[1] * dx_g, k[2] * theta + k[3] * dtheta], -1).clamp(-1, 1)


def run(env, policy, steps, td=None):
    """Step without auto-reset until every element is done; returns the "next" tensordicts."""
    td = env.reset() if td is None else td
    out = []
    for _ in range(steps):
        td["action"] = policy(td["observation"])
        nxt = env.step(td)["next"]
        out.append(nxt)
        td = nxt
        if nxt["done"].all():
            break
    return out


@pytest.mark.parametrize(
    "kwargs",
    [
        dict(batch_size=()),
        dict(batch_size=(3,), reward="continuous"),
        dict(batch_size=(2, 2), long_run=True),
        dict(batch_size=(2,), reality_gap=RealityGap(), layout="chicane_left", dtype=torch.float64),
    ],
)
def test_check_env_specs(kwargs):
    env = CableTrackingEnv(seed=0, **kwargs)
    check_env_specs(env)
    assert set(env.state_keys) == set(env.state_spec.keys()) and set(env.state_keys) <= set(env.observation_spec.keys())
    td = env.reset()
    for key in env.state_keys:  # every state entry is in its spec
        assert env.state_spec[key].is_in(td[key]), key


def test_start_law_puts_cable_anywhere_in_image():
    env = CableTrackingEnv(batch_size=(256,), seed=0)
    obs = env.reset()["observation"]
    assert env.reset()["cable_visible"].all()
    theta, x_g = obs[:, 0], obs[:, 2]
    assert theta.abs().max() <= math.radians(45.0) + 1e-6 and theta.abs().max() > math.radians(40.0)
    assert x_g.abs().max() <= 0.9 * W + 1e-6 and x_g.abs().max() > 0.8 * W
    assert (obs[:, [1, 3]] == 0).all()


def test_same_seed_same_numbers_and_batch_independence():
    def first(batch, seed):
        env = CableTrackingEnv(batch_size=(batch,), seed=seed, reality_gap=RealityGap(seed=4))
        return torch.stack([n["observation"][0] for n in run(env, lambda o: torch.full((batch, 2), 0.3), 20)])

    a, b = first(1, 7), first(5, 7)
    assert torch.equal(a, b)  # vehicle 0 is the same alone or among 5
    assert not torch.equal(a, first(1, 8))


def test_discrete_reward_follows_zone_and_loss():
    env = CableTrackingEnv(batch_size=(64,), seed=1)
    steps = run(env, lambda o: torch.rand(64, 2, generator=torch.Generator().manual_seed(0)) * 2 - 1, 60)
    alive = torch.ones(64, dtype=torch.bool)
    for nxt in steps:
        obs, r = nxt["observation"], nxt["reward"].squeeze(-1)
        lost = nxt["terminated"].squeeze(-1)
        zone = (obs[:, 2].abs() <= ZONE_X_G) & (obs[:, 0].abs() <= ZONE_THETA)
        expect = torch.where(lost, -10.0, torch.where(zone, 0.0, -1.0))
        assert torch.equal(r[alive], expect[alive])
        assert torch.equal(lost, ~nxt["cable_visible"].squeeze(-1))
        alive &= ~nxt["done"].squeeze(-1)
    assert not alive.all()  # random actions lose some cables


@pytest.mark.parametrize(
    "x_g, theta_deg, zone",
    [(0.15, 15.0, True), (-0.15, -15.0, True), (0.1501, 0.0, False), (0.0, 15.01, False), (0.0, -15.01, False)],
)
def test_zone_boundaries(x_g, theta_deg, zone):
    obs = torch.tensor([math.radians(theta_deg), 0.0, x_g, 0.0], dtype=torch.float64)
    assert bool(CableTrackingEnv.in_zone(obs)) is zone


def test_continuous_rewards_quadratic_on_state_and_action():
    env = CableTrackingEnv(batch_size=(32,), seed=2, reward="continuous")
    td = env.reset()
    a = torch.rand(32, 2, generator=torch.Generator().manual_seed(1)) * 3 - 1.5  # some outside [-1, 1]
    td["action"] = a
    nxt = env.step(td)["next"]
    th, dth, x, dx = td["observation"].unbind(-1)
    u = a.clamp(-1, 1)
    sway = -(1.1 * x**2 + 0.2 * dx**2 + 0.01 * u[:, 0] ** 2)
    yaw = -(2.0 * th**2 + 0.25 * dth**2 + 0.01 * u[:, 1] ** 2)
    assert torch.allclose(nxt["reward_sway"].squeeze(-1), sway)
    assert torch.allclose(nxt["reward_yaw"].squeeze(-1), yaw)
    assert torch.allclose(nxt["reward"].squeeze(-1), sway + yaw)
    assert torch.equal(nxt["observation_sway"], nxt["observation"][:, 2:])
    assert torch.equal(nxt["observation_yaw"], nxt["observation"][:, :2])


def test_true_rewards_are_the_costs_of_the_state_reached_on_the_noise_free_camera():
    # without a reality gap the report is the noise-free camera model: the true cost of the state reached at step
    # t is the reported cost of the state acted in at step t + 1, but for the action term (a_t against a_t+1)
    env = CableTrackingEnv(batch_size=(16,), seed=2, reward="continuous")
    g = torch.Generator().manual_seed(3)
    td, steps = env.reset(), []
    for _ in range(6):
        td["action"] = torch.rand(16, 2, generator=g) * 2 - 1
        out = env.step(td)
        steps.append((td["action"].clone(), out["next"]))
        td = out["next"]
    for (a, now), (b, later) in zip(steps[:-1], steps[1:]):
        alive = ~now["done"].squeeze(-1)
        for i, d in enumerate(("sway", "yaw")):
            r = 0.01 * (a[:, i] ** 2 - b[:, i] ** 2)
            truth, reported = now[f"true_reward_{d}"].squeeze(-1), later[f"reward_{d}"].squeeze(-1)
            torch.testing.assert_close((truth + r)[alive], reported[alive], rtol=1e-6, atol=1e-9)
    # with the gap's injected noise the reports differ, the truth of the same vehicles does not see the noise
    gap = RealityGap(theta_noise_deg=10.0, x_g_noise=0.05, drop_prob=0.0, delay_frames=0, current_mps=0.0, seed=1)
    noisy = CableTrackingEnv(batch_size=(16,), seed=2, reward="continuous", reality_gap=gap)
    td, reported, truth = noisy.reset(), 0.0, 0.0
    for _ in range(5):  # the first step is priced on the noise-free start frame, the next ones on noisy reports
        td = noisy.step(td.set("action", torch.zeros(16, 2)))["next"]
        reported, truth = reported + td["reward_yaw"], truth + td["true_reward_yaw"]
    # the noise in Theta and its finite-difference rate (~2.5 rad/s std, clipped at 1) costs ~0.2 a step
    assert float((truth - reported).mean()) > 0.3 and float((reported < truth).double().mean()) > 0.8


def test_true_rewards_without_gap_are_the_camera_on_the_poses_before_and_after_each_step():
    # independent truth: the camera's view of the pose a step starts from and of the pose it reaches (the true
    # rates are their finite differences), across restarts from start_states as the batched runner does them
    env = CableTrackingEnv(batch_size=(32,), seed=4, reward="continuous", layout="chicane_left", max_steps=15)
    g = torch.Generator().manual_seed(5)
    td = env.start_states(torch.rand(32, 3, generator=g)).select(*env.state_keys)
    restarted = 0
    for _ in range(60):
        a = torch.rand(32, 2, generator=g) * 2 - 1
        nxt = env.transition(td.clone().set("action", a))
        seen = [
            env.camera.view(env.layout.segments_m, p[:, :2], p[:, 5], SEABED_DEPTH_M - p[:, 2], env.layout.thickness_m)
            for p in (td["pose"], nxt["pose"])
        ]
        before, after = [torch.stack([v.theta, v.x_g], -1) for v in seen]
        sway, yaw = env.continuous_costs(observe(after, before, env.dt_s), a)
        kept = seen[1].visible  # a lost cable's cost is weighted (test_cable_lost_where_geometry_says_and_priced)
        torch.testing.assert_close(nxt["true_reward_sway"][kept, 0], -sway[kept], rtol=1e-5, atol=1e-7)
        torch.testing.assert_close(nxt["true_reward_yaw"][kept, 0], -yaw[kept], rtol=1e-5, atol=1e-7)
        done = nxt["done"]
        start = env.start_states(torch.rand(32, 3, generator=g))
        td = td.empty()
        for key in env.state_keys:
            td.set(key, torch.where(done.reshape(32, *[1] * (nxt[key].dim() - 1)), start[key], nxt[key]))
        restarted += int(done.sum())
    assert restarted > 0


def test_cable_lost_where_geometry_says_and_priced():
    # centred and aligned over the straight cable (along world x), full sway to starboard: the cable
    # leaves the image (both edges needed) once the lateral offset passes h W - t / 2
    env = CableTrackingEnv(batch_size=(1,), seed=0, reward="continuous", start_heading_deg=0.0, start_fraction=0.0)
    steps = run(env, lambda o: torch.tensor([[1.0, 0.0]]), 40)
    k = next(i for i, s in enumerate(steps) if bool(s["done"]))
    edge = 0.8 * W - env.layout.thickness_m / 2

    def offset(s):
        return float(pose(s)[0, 1])  # the cable is the x axis: lateral offset = y

    assert bool(steps[k]["terminated"]) and not bool(steps[k]["truncated"])
    assert offset(steps[k]) > edge - 1e-3 and offset(steps[k - 1]) < edge + 1e-3
    prev = steps[k - 1]["observation"][0]
    cost = 1.1 * prev[2] ** 2 + 0.2 * prev[3] ** 2 + 0.01
    remaining = env.max_steps - (k + 1) + 1
    assert float(steps[k]["reward_sway"]) == pytest.approx(-remaining * float(cost), rel=1e-5)


def test_truncation_at_150_steps_and_surge_rule():
    env = CableTrackingEnv(batch_size=(2,), seed=0, start_heading_deg=0.0, start_fraction=0.0)
    steps = run(env, lambda o: proportional(o), 150)
    assert not any(bool(s["done"].any()) for s in steps[:-1])
    assert steps[-1]["truncated"].all() and not steps[-1]["terminated"].any()
    # in the zone: surge at 0.3 m/s (after the PID's rise), 15 s of it along the cable
    assert float(surge(steps[-1])[0]) == pytest.approx(0.3, abs=0.01)
    assert float(pose(steps[-1])[0, 0] - pose(steps[0])[0, 0]) > 3.5
    # outside the zone (cable at the image edge, no action): no surge
    env = CableTrackingEnv(batch_size=(16,), seed=0)
    td = env.reset()
    outside = ~CableTrackingEnv.in_zone(td["observation"])
    assert outside.any() and not outside.all()
    out = run(env, lambda o: torch.zeros(16, 2), 30, td)
    assert (surge(out[-1])[outside].abs() < 0.02).all()
    assert (surge(out[-1])[~outside] > 0.25).all()


@pytest.mark.parametrize("layout", LAYOUTS)
def test_proportional_controller_tracks_every_layout(layout):
    # long-run mode from the start corner: every vehicle follows the whole (6 m) cable to its end
    env = CableTrackingEnv(make_layout(layout, length_m=6.0), batch_size=(6,), seed=3, long_run=True)
    steps = run(env, proportional, 300)
    done = torch.stack([s["done"].squeeze(-1) for s in steps])
    first = done.float().argmax(0)
    assert done.any(0).all()
    ended = torch.stack([steps[int(f)]["truncated"][i, 0] for i, f in enumerate(first)])
    assert ended.all()  # ended by completing the run, not by losing the cable
    end_xy = torch.stack([pose(steps[int(f)])[i, :2] for i, f in enumerate(first)]).double()
    s = env.layout.progress(end_xy)
    assert (s >= env.layout.length_m - env.end_margin_m - 1e-6).all()


def test_proportional_controller_beats_doing_nothing_from_random_starts():
    env = CableTrackingEnv(batch_size=(32,), seed=5)

    def ret(policy):
        env.set_seed(5)
        total, alive, lost = torch.zeros(32), torch.ones(32, dtype=torch.bool), torch.zeros(32, dtype=torch.bool)
        for nxt in run(env, policy, 150):
            total += nxt["reward"].squeeze(-1) * alive
            lost |= nxt["terminated"].squeeze(-1) & alive
            alive &= ~nxt["done"].squeeze(-1)
        return total, lost

    p_ret, p_lost = ret(proportional)
    z_ret, _ = ret(lambda o: torch.zeros(o.shape[0], 2))
    assert not p_lost.any()  # never loses the cable
    assert p_ret.mean() > z_ret.mean() + 20


def test_long_run_turns_180_and_goes_back():
    """The reset after a completed run runs the mission's turn task (6.4.5): the vehicle, coming to a stop from
    its surge, turns about its vertical axis to the reverse heading (Turn180's 5 deg) over the cable's end."""
    env = CableTrackingEnv(make_layout("straight", length_m=4.0), batch_size=(1,), seed=0, long_run=True)
    steps = run(env, proportional, 300)
    k = next(i for i, s in enumerate(steps) if bool(s["done"]))
    assert bool(steps[k]["truncated"])
    end = pose(steps[k])[0]
    td = env.reset(steps[k].clone().set("_reset", torch.ones(1, 1, dtype=torch.bool)))
    start = pose(td)[0]
    # stopping from 0.3 m/s takes a few decimetres; no lateral motion is commanded
    assert 0 < float(start[0] - end[0]) < 0.4 and abs(float(start[1] - end[1])) < 0.05
    assert abs(float(start[5] - end[5]) - math.pi) < math.radians(5.0)
    assert bool(td["cable_visible"][0]) and td["direction"].item() == -1.0
    back = run(env, proportional, 300, td)
    k2 = next(i for i, s in enumerate(back) if bool(s["done"]))
    assert bool(back[k2]["truncated"])
    assert float(env.layout.progress(pose(back[k2])[:, :2].double())) <= env.end_margin_m + 1e-6


def test_altitude_change_mid_run():
    env = CableTrackingEnv(batch_size=(2,), seed=0, long_run=True, long_run_max_steps=2000)
    td = env.reset()
    steps = run(env, proportional, 20, td)
    td = env.set_altitude(1.2, steps[-1])
    assert td["altitude"].eq(1.2).all()
    steps = run(env, proportional, 80, td)
    altitude = SEABED_DEPTH_M - pose(steps[-1])[:, 2]
    assert torch.allclose(altitude, torch.full((2,), 1.2), atol=0.02)
    assert not any(bool(s["terminated"].any()) for s in steps)
    # new episodes start at the new altitude; the state entry alone also moves a running vehicle
    start = env.reset()
    assert start["altitude"].eq(1.2).all()
    assert torch.allclose(SEABED_DEPTH_M - pose(start)[:, 2], torch.full((2,), 1.2))
    start["altitude"] = torch.tensor([[0.8], [1.2]])
    last = run(env, proportional, 80, start)[-1]
    assert torch.allclose(SEABED_DEPTH_M - pose(last)[:, 2], torch.tensor([0.8, 1.2]), atol=0.02)


def test_partial_reset_keeps_the_others():
    env = CableTrackingEnv(batch_size=(3,), seed=0)
    nxt = run(env, proportional, 5)[-1]
    mask = torch.tensor([[False], [True], [False]])
    out = env.reset(nxt.clone().set("_reset", mask))
    for key in env.state_keys:
        assert torch.equal(out[key][[0, 2]], nxt[key][[0, 2]]), key
    assert int(out["step_count"][1]) == 0 and not torch.equal(out["pose"][1], nxt["pose"][1])


def test_reality_gap_delay_noise_drops():
    # delay only: the observation at t + 1 is the true measurement at t
    env = CableTrackingEnv(batch_size=(4,), seed=0, reality_gap=RealityGap(**NO_GAP, delay_frames=1))
    ref = CableTrackingEnv(batch_size=(4,), seed=0)
    a_steps = run(env, lambda o: torch.full((4, 2), 0.2), 6)
    b_steps = run(ref, lambda o: torch.full((4, 2), 0.2), 6)
    for t in range(1, 6):
        assert torch.allclose(a_steps[t]["observation"][:, [0, 2]], b_steps[t - 1]["observation"][:, [0, 2]], atol=1e-6)
    # noise and drops: reported minus true has the configured std; a drop repeats the measurement
    gap = RealityGap(**{**NO_GAP, "theta_noise_deg": 3.0, "x_g_noise": 0.02, "drop_prob": 0.2}, delay_frames=0)
    env = CableTrackingEnv(batch_size=(400,), seed=1, reality_gap=gap, dtype=torch.float64, start_fraction=0.5)
    td = env.reset()
    td["action"] = torch.zeros(400, 2, dtype=torch.float64)
    nxt = env.step(td)["next"]
    p = pose(nxt)
    view = env.camera.view(env._segments, p[:, :2], p[:, 5], SEABED_DEPTH_M - p[:, 2], env.layout.thickness_m)
    err_x = nxt["observation"][:, 2] - view.x_g
    kept = nxt["observation"][:, 2] == td["observation"][:, 2]
    assert 0.12 < kept.double().mean() < 0.28
    assert float(err_x[~kept].std()) == pytest.approx(0.02, rel=0.2)
    err_t = nxt["observation"][~kept, 0] - view.theta[~kept]
    assert float(err_t.std()) == pytest.approx(math.radians(3.0), rel=0.2)


def test_reality_gap_vehicles_differ_and_are_seeded():
    a = RealityGap(seed=3).vehicle((4,), torch.float32, "cpu")
    b = RealityGap(seed=3).vehicle((2,), torch.float32, "cpu")
    assert torch.equal(a.params.linear_damping[:2], b.params.linear_damping)
    assert not torch.equal(a.params.linear_damping[0], a.params.linear_damping[1])
    assert torch.allclose(a.current_world_mps.norm(dim=-1), torch.full((4,), 0.05))


def test_gymnasium_make():
    env = gymnasium.make("auv_torchrl/CableTracking-v0")
    o1, _ = env.reset(seed=11)
    o2, _ = env.reset(seed=11)
    assert np.array_equal(o1, o2) and env.observation_space.contains(o1)
    obs, reward, terminated, truncated, info = env.step(np.array([0.1, -0.1], dtype=np.float32))
    assert env.observation_space.contains(obs) and reward in (0.0, -1.0, -10.0)
    assert set(info) == {"reward_sway", "reward_yaw", "cable_visible"}
    from gymnasium.utils.env_checker import check_env

    check_env(gymnasium.make("auv_torchrl/CableTracking-v0", reward="continuous").unwrapped)


def test_bad_input_raises():
    env = CableTrackingEnv(batch_size=(2,), seed=0)
    td = env.reset()
    td["action"] = torch.tensor([[0.0, float("nan")], [0.0, 0.0]])
    with pytest.raises(ValueError, match="action"):
        env.step(td)
    with pytest.raises(ValueError, match="reward"):
        CableTrackingEnv(reward="shaped")
    with pytest.raises(ValueError, match="altitude_m"):
        env.set_altitude(-1.0)
    with pytest.raises(
        ValueError, match=r"altitude_m: expected a scalar or a batch_size \[2\] tensor, got shape \[3\]"
    ):
        env.set_altitude(torch.ones(3))
    with pytest.raises(ValueError, match="drop_prob"):
        RealityGap(drop_prob=1.0)
    with pytest.raises(ValueError, match="end_margin_m"):
        CableTrackingEnv(make_layout("straight", length_m=0.8))


def test_long_run_continues_through_torchrl_auto_reset():
    """rollout's auto-reset hands the env the previous state: a completed run turns 180 deg (the mission's
    turn task) and the next run goes back (6.4.5), as with an explicit env.reset(td)."""
    env = CableTrackingEnv(make_layout("straight", length_m=4.0), batch_size=(2,), seed=0, long_run=True)
    policy = TensorDictModule(proportional, in_keys=["observation"], out_keys=["action"])
    td = env.rollout(260, policy, break_when_any_done=False)
    done = td["next", "done"][0, :, 0]
    k = int(done.float().argmax())
    assert done.any() and bool(td["next", "run_completed"][0, k]) and bool(td["next", "truncated"][0, k])
    end, start = td["next", "pose"][0, k], td["pose"][0, k + 1]
    assert float((start[:2] - end[:2]).norm()) < 0.4 and abs(float(start[5] - end[5]) - math.pi) < math.radians(5.0)
    assert td["direction"][0, k + 1].item() == -1.0 and td["direction"][0, k].item() == 1.0
    # under a transform TorchRL strips the state from the reset's input: a clear error, not a silent restart
    base = CableTrackingEnv(make_layout("straight", length_m=4.0), batch_size=(2,), seed=0, long_run=True)
    wrapped = TransformedEnv(base, ObservationNorm(loc=0.0, scale=2.0, in_keys=["observation"]))
    with pytest.raises(ValueError, match="tensordict: a long run's partial reset"):
        wrapped.rollout(260, policy, break_when_any_done=False)


def test_observation_transform_keeps_the_dynamics():
    """An observation transform changes what a policy sees, never the simulator (issue 12)."""
    kw = dict(batch_size=(4,), seed=2, reward="continuous")
    norm = TransformedEnv(CableTrackingEnv(**kw), ObservationNorm(loc=0.5, scale=10.0, in_keys=["observation"]))
    check_env_specs(
        TransformedEnv(CableTrackingEnv(**kw), ObservationNorm(loc=0.5, scale=10.0, in_keys=["observation"]))
    )
    plain = CableTrackingEnv(**kw)
    norm.set_seed(2), plain.set_seed(2)
    policy = TensorDictModule(
        lambda y, s: proportional(torch.cat([y, s], -1)),
        in_keys=["observation_yaw", "observation_sway"],
        out_keys=["action"],
    )
    a = plain.rollout(200, policy, break_when_any_done=False)
    b = norm.rollout(200, policy, break_when_any_done=False)
    assert a["next", "done"].sum() >= 4
    for key in ("pose", "reward", "reward_sway", "done", "measurement"):
        assert torch.equal(a["next", key], b["next", key]), key
    assert torch.allclose(b["next", "observation"], a["next", "observation"] * 10.0 + 0.5)


def test_transition_is_pure_batch_invariant_and_one_graph():
    env = CableTrackingEnv(batch_size=(3,), seed=0, reward="continuous")
    td = env.reset().set("action", torch.tensor([[0.5, -0.2], [1.0, 1.0], [-0.3, 0.1]]))
    before = td.clone()
    out = env.transition(td)
    assert (td == before).all()
    assert set(env.state_keys) <= set(out.keys())
    single = env.transition(td[1:2])
    assert (single == out[1:2]).all()  # element 1's numbers alone or among others
    explanation = torch._dynamo.explain(env.transition)(td)
    assert explanation.graph_count == 1 and explanation.graph_break_count == 0


def test_start_states_from_uniforms_match_the_reset():
    from auv_torchrl.random import BatchedStreams

    env = CableTrackingEnv(batch_size=(4,), seed=7)
    u = BatchedStreams((4,), 7, block=1024, dtype=torch.float64).uniform(env.start_uniforms)
    a, b = env.start_states(u), env.reset()
    for key in (*env.state_keys, "observation", "observation_sway", "cable_visible"):
        assert torch.equal(a[key], b[key]), key


def test_bad_actions_name_the_key():
    env = CableTrackingEnv(batch_size=(2,), seed=0)
    for dtype in (torch.bool, torch.int64):
        with pytest.raises(TypeError, match="action: expected a floating-point tensor"):
            env.step(env.reset().set("action", torch.zeros(2, 2, dtype=dtype)))
    with pytest.raises(ValueError, match=r"action: expected shape \[2, 2\], got \[2, 3\]"):
        env.step(env.reset().set("action", torch.zeros(2, 3)))
    td = env.reset().set("action", torch.zeros(2, 2))
    td["pose"] = torch.zeros(2, 5)
    with pytest.raises(ValueError, match=r"pose: expected shape \[2, 6\], got \[2, 5\]"):
        env.step(td)
    gym_env = gymnasium.make("auv_torchrl/CableTracking-v0")
    gym_env.reset(seed=0)
    with pytest.raises(ValueError, match=r"action: expected shape \[2\], got \[3\]"):
        gym_env.step(np.zeros(3, dtype=np.float32))


def test_importable_from_the_envs_package():
    from auv_torchrl.envs import CableTrackingEnv as FromEnvs

    assert FromEnvs is CableTrackingEnv


def test_gymnasium_long_run_reset_continues_the_world():
    """Through gymnasium, an unseeded reset after a completed long run turns the vehicle (the mission's turn)."""
    env = gymnasium.make(
        "auv_torchrl/CableTracking-v0", layout=make_layout("straight", length_m=4.0), long_run=True
    ).unwrapped
    obs, _ = env.reset(seed=0)
    for _ in range(400):
        obs, _, terminated, truncated, _ = env.step(proportional(torch.as_tensor(obs, dtype=torch.float64)).numpy())
        if terminated or truncated:
            break
    assert truncated and bool(env._td["run_completed"])
    end = env._td["pose"].clone()
    env.reset()
    start = env._td["pose"]
    assert float((start[:2] - end[:2]).norm()) < 0.4 and abs(float(start[5] - end[5]) - math.pi) < math.radians(5.0)
    env.reset(seed=0)  # a seeded reset starts afresh at the start of the cable
    assert float(env._td["direction"]) == 1.0 and float(env._td["pose"][0]) < 1.0


@pytest.mark.parametrize("long_run", [False, True])
def test_auto_reset_equals_torchrl_reset(long_run):
    """maybe_reset gives TorchRL's result: EnvBase.maybe_reset's, or in long runs (whose restart needs the
    previous state) env.reset(td) with the done mask."""
    from torchrl.envs import EnvBase
    from torchrl.envs.utils import step_mdp

    kw = dict(
        layout=make_layout("straight", length_m=2.0),
        batch_size=(4,),
        seed=1,
        long_run=long_run,
        max_steps=20,
        long_run_max_steps=60,
    )
    a, b = CableTrackingEnv(**kw), CableTrackingEnv(**kw)
    ta, tb = a.reset(), b.reset()
    resets, turns = 0, 0
    for t in range(150):
        act = proportional(ta["observation"]) + 0.2 * torch.tensor([1.0, -1.0]) * (t % 2)
        ta = step_mdp(a.step(ta.set("action", act)))
        tb = step_mdp(b.step(tb.set("action", act.clone())))
        resets += int(ta["done"].sum())
        turns += int(ta["run_completed"].sum())
        ta = a.maybe_reset(ta)
        if long_run:
            tb = b.reset(tb.set("_reset", tb["done"].clone())) if tb["done"].any() else tb
        else:
            tb = EnvBase.maybe_reset(b, tb)
        assert set(ta.keys()) == set(tb.keys()) and (ta == tb).all(), t
    assert resets >= 4 and (turns >= 2 if long_run else turns == 0)
