"""CableTrackingEnv(observation="vision"): the vision system of 5.4 as the env's camera.

The independent truth is the camera model's exact line (``env._measure``, the analytic geometry of
eq. 5.1 that the geometric observation reports); the vision tolerances are those of issue 11
(|Theta| error <= 1 deg, |x_g| error <= 0.01)."""

import math

import pytest
import torch
from tensordict.nn import TensorDictModule
from torchrl.envs.utils import check_env_specs

from auv_torchrl.envs.cable_tracking import CableTrackingEnv, RealityGap
from auv_torchrl.envs.cable_tracking.references import proportional_action
from auv_torchrl.envs.cable_tracking.vision_observation import VISION_STATE_KEYS
from auv_torchrl.vision import TrackerConfig, VisionSystem

THETA_TOL, X_G_TOL = math.radians(1.0), 0.01


def vision_env(n=6, **kwargs):
    kwargs.setdefault("start_heading_deg", 20.0)
    kwargs.setdefault("start_fraction", 0.5)
    return CableTrackingEnv(observation="vision", batch_size=(n,), seed=kwargs.pop("seed", 3), **kwargs)


def steps(env, td, k):
    out = []
    for _ in range(k):
        td = env.step(td.set("action", proportional_action(td["observation"])))["next"]
        out.append(td)
    return out


def test_check_env_specs_and_state_keys():
    env = vision_env(2)
    check_env_specs(env)
    assert env.state_keys[-len(VISION_STATE_KEYS) :] == VISION_STATE_KEYS
    assert not set(VISION_STATE_KEYS) & set(CableTrackingEnv(batch_size=(2,)).state_keys)  # geometric unchanged


def test_observation_within_vision_tolerances_of_the_geometry():
    env = vision_env()
    td = env.reset()
    for nxt in steps(env, td, 6):
        truth = env._measure(nxt["pose"])  # the exact line of the camera model at the reached pose
        assert nxt["vision_tracking"].all() and not nxt["done"].any()
        assert (nxt["observation"][:, 0] - truth[:, 0]).abs().max() <= THETA_TOL
        assert (nxt["observation"][:, 2] - truth[:, 1]).abs().max() <= X_G_TOL


def test_cable_out_of_view_terminates_within_the_failure_limit():
    limit = 3
    env = vision_env(2, vision=VisionSystem(tracker=TrackerConfig(max_failures=limit)))
    td = steps(env, env.reset(), 3)[-1]
    assert td["vision_tracking"].all()
    pose = td["pose"].clone()
    pose[0, 1] += 4.0  # element 0 flies 4 m east of the straight cable (along north): no cable in view
    td["pose"] = pose
    out = steps(env, td, limit + 1)
    lost = torch.stack([o["terminated"][:, 0] for o in out])  # [step, element]
    # transient failures (5.4): the filter predicts through `limit` images, then the system gives up
    assert not lost[:limit].any() and lost[limit, 0] and not lost[:, 1].any()
    assert out[limit]["reward"][0, 0] == -10.0 and not out[limit]["vision_tracking"][0, 0]


def test_first_image_without_cable_is_lost():
    env = vision_env(1)
    td = env.reset()
    td["pose"] = td["pose"] + torch.tensor([0.0, 4.0, 0, 0, 0, 0])
    assert steps(env, td, 1)[0]["terminated"].all()


def test_partial_reset_resets_the_filter_of_the_reset_elements_only():
    env = vision_env(3)
    td = steps(env, env.reset(), 3)[-1]
    fresh = env._vision.start_entries(torch.Size([3]), env.device)
    assert td["vision_tracking"].all() and not torch.equal(td["vision_P"], fresh["vision_P"])
    mask = torch.tensor([[False], [True], [False]])
    out = env.reset(td.clone().set("_reset", mask))
    for k in VISION_STATE_KEYS:
        assert torch.equal(out[k][1], fresh[k][1]), k
        assert torch.equal(out[k][[0, 2]], td[k][[0, 2]]), k
    assert not out["vision_tracking"][1].any()


def test_short_rollout_with_auto_reset():
    env = vision_env(2, max_steps=4)
    policy = TensorDictModule(proportional_action, in_keys=["observation"], out_keys=["action"])
    td = env.rollout(7, policy=policy, break_when_any_done=False)
    assert td.batch_size == (2, 7)
    assert td["next", "truncated"][:, 3].all()  # 4 steps, then the auto-reset starts anew
    assert td["step_count"][:, 4].eq(0).all() and not td["vision_tracking"][:, 4].any()
    assert td["next", "vision_tracking"][:, 4].all()


def test_element_numbers_do_not_depend_on_the_batch_and_set_seed_repeats_them():
    alone, among = vision_env(1, seed=5), vision_env(3, seed=5)
    a, b = steps(alone, alone.reset(), 4), steps(among, among.reset(), 4)
    for x, y in zip(a, b):
        for k in ("observation", "pose", "vision_x", "vision_P"):
            torch.testing.assert_close(x[k][0], y[k][0], rtol=0, atol=1e-6, msg=k)
    among.set_seed(5)
    again = steps(among, among.reset(), 4)
    assert all(torch.equal(x["vision_P"], y["vision_P"]) for x, y in zip(b, again))
    among.set_seed(6)
    other = steps(among, among.reset(), 4)
    assert not torch.equal(b[-1]["vision_x"], other[-1]["vision_x"])


def test_cable_detected_is_a_detection_of_this_image():
    env = vision_env(4)
    for nxt in steps(env, env.reset(), 5):
        want = nxt["vision_tracking"] & (nxt["vision_failures"] == 0)
        assert torch.equal(nxt["cable_detected"], want.to(nxt["cable_detected"].dtype))
    assert bool(nxt["cable_detected"].all())  # the cable in view: every image detected
    assert "cable_detected" not in CableTrackingEnv(batch_size=(2,)).reset().keys()


def test_rng_state_dict_repeats_the_images_and_checks_its_input():
    # the render noise (and the gap's measurement noise) of the next steps is fixed by the td and rng_state_dict
    gap = RealityGap(drop_prob=0.3, seed=1)
    env = vision_env(3, reality_gap=gap, gap_vision_noise=True)
    td = steps(env, env.reset(), 3)[-1]
    saved = env.rng_state_dict()
    first = steps(env, td.clone(), 4)
    steps(env, td.clone(), 2)  # the streams move on
    env.load_rng_state_dict(saved)
    again = steps(env, td.clone(), 4)
    for x, y in zip(first, again):
        for k in ("observation", "vision_x", "vision_P", "vision_failures", "measurement"):
            assert torch.equal(x[k], y[k]), k
    with pytest.raises(ValueError, match="vision"):
        CableTrackingEnv(batch_size=(3,)).load_rng_state_dict(saved)
    with pytest.raises(ValueError, match="vision"):
        env.load_rng_state_dict({"streams": saved["streams"]})
    with pytest.raises(ValueError, match="generators"):
        env.load_rng_state_dict(
            {"streams": saved["streams"], "vision": {"generators": saved["vision"]["generators"][:2]}}
        )
    with pytest.raises(ValueError, match="streams"):
        env.load_rng_state_dict({})


def test_reality_gap_keeps_the_model_but_not_the_injected_noise():
    gap = RealityGap(theta_noise_deg=30.0, x_g_noise=0.2, drop_prob=0.5, current_mps=0.0, seed=1)
    quiet, noisy = vision_env(4, reality_gap=gap), vision_env(4, reality_gap=gap, gap_vision_noise=True)
    geometric = CableTrackingEnv(batch_size=(4,), reality_gap=gap)
    for name in ("linear_damping", "added_mass", "tau_p"):  # the same perturbed vehicles
        assert torch.equal(getattr(quiet.auv.params, name), getattr(geometric.auv.params, name))
    err = []
    for env in (quiet, noisy):
        td, e = env.reset(), []
        for nxt in steps(env, td, 4):
            e.append((nxt["observation"][:, 0] - env._measure(nxt["pose"])[:, 0]).abs().max())
        err.append(max(e))
    assert err[0] <= THETA_TOL < err[1]


def test_bad_arguments_raise():
    with pytest.raises(ValueError, match="observation"):
        CableTrackingEnv(observation="camera")
    with pytest.raises(ValueError, match="vision"):
        CableTrackingEnv(vision=VisionSystem())
    with pytest.raises(ValueError, match="dt_s"):
        CableTrackingEnv(observation="vision", dt_s=0.2, vision=VisionSystem())
    with pytest.raises(TypeError, match="vision"):
        CableTrackingEnv(observation="vision", vision="opencv")
    env = vision_env(2)
    with pytest.raises(ValueError, match="batch"):
        env.transition(env.reset()[:1].set("action", torch.zeros(1, 2)))


def test_long_run_turns_back_with_a_reset_filter():
    from auv_torchrl.envs.cable_tracking import make_layout

    env = CableTrackingEnv(
        make_layout("straight", length_m=2.5),
        observation="vision",
        long_run=True,
        reality_gap=RealityGap(seed=0),
        batch_size=(1,),
        seed=0,
    )
    td = env.reset()
    for _ in range(120):
        td = env.step_and_maybe_reset(td.set("action", proportional_action(td["observation"])))[1]
        assert not td["terminated"].any()
        if td["direction"][0, 0] < 0:
            break
    assert td["direction"][0, 0] < 0 and td["step_count"][0, 0] == 0  # the 180 deg turn of 6.4.5 ...
    assert not td["vision_tracking"].any()  # ... restarts the vision system
    nxt = steps(env, td, 2)
    assert nxt[-1]["vision_tracking"].all() and not nxt[-1]["done"].any()
