"""The injected cable sensor (default: the geometric camera) and the navigator's stimuli."""

import math

import pytest
import torch

from auv_torchrl.behaviours import CableMeasurement, CameraPerception, GroupedPerception, Navigator


def poses(n, x=2.0, y=0.1, yaw=0.0, altitude=0.8):
    p = torch.zeros(n, 6, dtype=torch.float64)
    p[:, 0], p[:, 1], p[:, 2], p[:, 5] = x, y, 5.0 - altitude, yaw
    return p


def test_camera_perception_matches_the_pinhole_geometry():
    # a straight cable along north at east 0, seen from 0.1 m to starboard at 0.8 m with heading 0.2 rad:
    # x_g = lateral offset / altitude rotated into the image, Theta = cable heading - vehicle heading
    yaw = torch.tensor([0.0, 0.2], dtype=torch.float64)
    p = poses(2)
    p[:, 5] = yaw
    m = CameraPerception("straight")(p, torch.full((2,), 0.8, dtype=torch.float64))
    assert m.detected.all()
    assert m.theta.tolist() == pytest.approx([0.0, -0.2], abs=1e-9)
    assert m.x_g[0].item() == pytest.approx(-0.1 / 0.8)
    far = poses(1, y=2.0)  # 2 m to the side: out of the image
    assert not CameraPerception("straight")(far, torch.full((1,), 0.8, dtype=torch.float64)).detected.any()


def test_noise_drops_and_per_vehicle_streams():
    n = 4000
    p, h = poses(n), torch.full((n,), 0.8, dtype=torch.float64)
    exact = CameraPerception("straight")(p, h)
    cam = CameraPerception("straight", theta_noise_deg=2.0, x_g_noise=0.01, drop_prob=0.2, seed=3)
    m = cam(p, h)
    kept = m.detected
    assert abs(kept.double().mean().item() - 0.8) < 0.03
    assert (m.theta[kept] - exact.theta[kept]).std().item() == pytest.approx(math.radians(2.0), rel=0.05)
    assert (m.x_g[kept] - exact.x_g[kept]).std().item() == pytest.approx(0.01, rel=0.05)
    # vehicle n's draws do not depend on how many vehicles share the batch
    few = CameraPerception("straight", theta_noise_deg=2.0, x_g_noise=0.01, drop_prob=0.2, seed=3)(p[:5], h[:5])
    assert torch.equal(few.theta, m.theta[:5]) and torch.equal(few.detected, m.detected[:5])


def test_one_frame_delay():
    cam = CameraPerception("straight", delay_frames=1)
    h = torch.full((1,), 0.8, dtype=torch.float64)
    first = cam(poses(1, y=0.1), h)
    second = cam(poses(1, y=0.2), h)
    assert second.x_g.item() == pytest.approx(first.x_g.item())  # the frame before
    assert cam(poses(1, y=0.3), h).x_g.item() == pytest.approx(-0.2 / 0.8)


class Scripted:
    """A fake sensor replaying (theta, x_g, detected) frames (the injection seam)."""

    def __init__(self, frames):
        self.frames = iter(frames)

    def __call__(self, pose, altitude_m):
        theta, x_g, det = next(self.frames)
        t = lambda v: torch.tensor([v], dtype=torch.float64)
        return CableMeasurement(t(theta), t(x_g), torch.tensor([det]))


def test_navigator_rates_counters_and_held_measurement():
    frames = [(0.10, 0.00, True), (0.12, 0.01, True), (0.0, 0.0, False), (0.16, 0.05, True)]
    nav = Navigator(Scripted(frames), dt_s=0.1)
    vehicle = {"pose": poses(1), "velocity": torch.zeros(1, 6, dtype=torch.float64)}
    s = [nav(vehicle, 0.1 * k) for k in range(4)]
    assert s[0].cable[0].tolist() == pytest.approx([0.10, 0.0, 0.0, 0.0])  # no previous detection: rates 0
    assert s[1].cable[0].tolist() == pytest.approx([0.12, 0.2, 0.01, 0.1])  # finite differences / dt
    assert s[2].cable[0].tolist() == pytest.approx(s[1].cable[0].tolist())  # held while not detected
    assert s[3].cable[0].tolist() == pytest.approx([0.16, 0.2, 0.05, 0.2])  # over the 2 frames since the last
    assert [x.since_detection.item() for x in s] == [0, 0, 1, 0]
    assert [x.detections_in_row.item() for x in s] == [1, 2, 0, 1]
    assert s[0].altitude_m.item() == pytest.approx(0.8)


def test_navigator_clips_to_the_bounds_and_wraps_theta():
    nav = Navigator(Scripted([(1.5, 0.0, True), (-1.5, 0.0, True)]), dt_s=0.1)
    vehicle = {"pose": poses(1), "velocity": torch.zeros(1, 6, dtype=torch.float64)}
    nav(vehicle, 0.0)
    # 1.5 -> -1.5 rad is a turn of pi - 3 = 0.14 rad of the line (Theta modulo pi), 1.4 rad/s, clipped to 1
    assert nav(vehicle, 0.1).cable[0, 1].item() == pytest.approx(1.0)


def test_grouped_perception_is_the_groups_side_by_side():
    h = torch.full((3,), 0.8, dtype=torch.float64)
    p = torch.cat([poses(2, y=0.1), poses(1, x=4.5, y=0.2)])
    a, b = CameraPerception("straight"), CameraPerception("chicane_left")
    m = GroupedPerception([a, b], [2, 1])(p, h)
    assert torch.equal(m.x_g[:2], a(p[:2], h[:2]).x_g) and torch.equal(m.x_g[2:], b(p[2:], h[2:]).x_g)
    with pytest.raises(ValueError, match="pose: expected 3 vehicles"):
        GroupedPerception([a, b], [2, 1])(p[:2], h[:2])


def test_bad_sensor_output_raises():
    nav = Navigator(lambda pose, h: CableMeasurement(torch.zeros(2), torch.zeros(2), torch.ones(2, dtype=torch.bool)))
    with pytest.raises(ValueError, match="perception: theta must be a tensor of shape \\[1\\]"):
        nav({"pose": poses(1), "velocity": torch.zeros(1, 6, dtype=torch.float64)}, 0.0)
    with pytest.raises(TypeError, match="perception"):
        Navigator(3)


def test_vision_perception_reports_the_filtered_line_of_the_geometry():
    from auv_torchrl.behaviours import VisionPerception

    p = poses(3)
    p[:, 1] = torch.tensor([0.1, -0.15, 0.0], dtype=torch.float64)
    p[:, 5] = torch.tensor([0.0, 0.2, -0.3], dtype=torch.float64)
    h = torch.full((3,), 0.8, dtype=torch.float64)
    exact = CameraPerception("straight")(p, h)
    sensor = VisionPerception("straight", seed=1)
    for _ in range(3):  # the same view three times: the filter settles on it
        m = sensor(p, h)
        assert m.detected.all()
        assert (m.theta - exact.theta).abs().max() <= math.radians(1.0)
        assert (m.x_g - exact.x_g).abs().max() <= 0.01
    # vehicle 0's images and filter do not depend on the others
    alone = VisionPerception("straight", seed=1)
    for _ in range(3):
        a = alone(p[:1], h[:1])
    assert torch.equal(a.theta, m.theta[:1]) and torch.equal(a.x_g, m.x_g[:1])
    with pytest.raises(ValueError, match="reset"):
        alone(p, h)


def test_vision_perception_rides_through_transient_failures_then_loses_the_cable():
    from auv_torchrl.behaviours import VisionPerception
    from auv_torchrl.vision import TrackerConfig, VisionSystem

    sensor = VisionPerception("straight", vision=VisionSystem(tracker=TrackerConfig(max_failures=2)))
    h = torch.full((1,), 0.8, dtype=torch.float64)
    assert sensor(poses(1), h).detected.all()
    seen = [bool(sensor(poses(1, y=3.0), h).detected) for _ in range(4)]  # no cable in view from here on
    assert seen == [True, True, False, False]  # two transient failures predicted through, then reset (5.4)


def test_navigator_and_env_observe_the_same_numbers():
    """One observe step (envs/cable_tracking/env.observe): the navigator fed the env's reported (Theta, x_g)
    gives the env's observations, finite differences and clipping included."""
    from auv_torchrl.envs.cable_tracking import CableTrackingEnv
    from auv_torchrl.envs.cable_tracking.references import proportional_action

    env = CableTrackingEnv("wide_left", batch_size=(3,), seed=1, dtype=torch.float64, start_heading_deg=60.0)
    td = env.reset()
    reports, observations = [td["reported"]], [td["observation"]]
    for _ in range(40):
        td = env.step(td.set("action", proportional_action(td["observation"])))["next"]
        assert not td["done"].any()
        reports.append(td["reported"])
        observations.append(td["observation"])
    frames = iter(reports)

    def perception(pose, altitude):
        r = next(frames)
        return CableMeasurement(r[:, 0], r[:, 1], torch.ones(3, dtype=torch.bool))

    nav = Navigator(perception, dt_s=env.dt_s)
    vehicle = {"pose": poses(3), "velocity": torch.zeros(3, 6, dtype=torch.float64)}
    cables = torch.stack([nav(vehicle, 0.1 * k).cable for k in range(len(reports))])
    expected = torch.stack(observations)
    assert (expected[:, :, [1, 3]].abs() > 0.01).all(-1).any()  # the rates are exercised
    assert torch.equal(cables, expected)
