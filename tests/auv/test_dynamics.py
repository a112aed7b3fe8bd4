"""Eq. 4.1 against closed forms: a damped DoF, free decay, energy, kinematics, RK4 order."""

import math

import pytest
import torch

from auv_torchrl.auv import AUV, VehicleParams, dynamics

F64 = torch.float64


@pytest.mark.parametrize("dof", [0, 1, 5])
def test_single_dof_step_matches_closed_form(dof):
    base = VehicleParams.ictineu(dtype=F64)
    only = torch.zeros(6, dtype=F64)
    only[dof] = base.tau_p[dof]  # the other DoFs' tau_p would couple in through 4.16
    p = base.replace(tau_p=only)
    auv = AUV(p, dtype=F64)
    big_m = (p.rigid_body_diag() + p.added_mass)[dof].item()
    d, tau_p = p.linear_damping[dof].item(), p.tau_p[dof].item()
    tau = torch.zeros(1, 400, 6, dtype=F64)
    tau[..., dof] = 3.0
    v, _ = auv.rollout_forces(tau, dt_s=0.1)
    t = torch.arange(401, dtype=F64) * 0.1
    expected = (3.0 + tau_p) / d * (1 - torch.exp(-d * t / big_m))
    torch.testing.assert_close(v[0, :, dof], expected, atol=1e-7, rtol=0)
    others = [i for i in range(6) if i != dof]
    assert v[0, :, others].abs().max() < 1e-12


def test_free_decay_is_exponential_and_rk4_is_fourth_order():
    p = VehicleParams.ictineu(dtype=F64).replace(tau_p=torch.zeros(6, dtype=F64))
    big_m = (p.rigid_body_diag() + p.added_mass)[1].item()
    d = p.linear_damping[1].item()
    v0 = torch.tensor([[0.0, 0.4, 0, 0, 0, 0]], dtype=F64)
    errors = []
    for dt in (0.8, 0.4):
        auv = AUV(p, dtype=F64, max_integration_dt_s=dt)
        steps = int(16 / dt)
        v, _ = auv.rollout_forces(torch.zeros(1, steps, 6, dtype=F64), dt, velocity=v0)
        exact = 0.4 * math.exp(-d * 16 / big_m)
        errors.append(abs(v[0, -1, 1].item() - exact))
    assert errors[1] < 1e-5
    assert 12 < errors[0] / errors[1] < 20  # 2^4 = 16 for a fourth-order method


def test_coriolis_matrix_form_matches_fast_form_and_does_no_work():
    g = torch.Generator().manual_seed(1)
    v = torch.randn(50, 6, generator=g, dtype=F64)
    p = VehicleParams.ictineu(dtype=F64).as_dict()
    c = dynamics.coriolis_matrix(v, p)
    torch.testing.assert_close((c @ v.unsqueeze(-1)).squeeze(-1), dynamics.coriolis_force(v, p))
    rigid = dict(p, added_mass=torch.zeros(6, dtype=F64))
    c_rb = dynamics.coriolis_matrix(v, rigid)
    work = (v.unsqueeze(-2) @ c_rb @ v.unsqueeze(-1)).squeeze()
    assert work.abs().max() < 1e-12
    torch.testing.assert_close(c_rb, -c_rb.transpose(-1, -2))


def test_undamped_unforced_vehicle_keeps_kinetic_energy():
    zero6 = torch.zeros(6, dtype=F64)
    p = VehicleParams.ictineu(dtype=F64).replace(
        linear_damping=zero6, tau_p=zero6, center_of_buoyancy_m=torch.zeros(3, dtype=F64)
    )
    auv = AUV(p, dtype=F64, max_integration_dt_s=0.025)
    v0 = torch.tensor([[0.3, -0.2, 0.1, 0.2, -0.1, 0.4]], dtype=F64)
    with torch.no_grad():
        v, _ = auv.rollout_forces(torch.zeros(1, 100, 6, dtype=F64), 0.1, velocity=v0)
    m = dynamics.mass_diag(p.as_dict())
    energy = 0.5 * (m * v**2).sum(-1)
    assert (v[0, -1] - v0[0]).abs().max() > 1e-2  # the state does change (coupling)
    assert (energy / energy[0, 0] - 1).abs().max() < 1e-8


def test_constant_surge_and_yaw_rate_traces_a_circle():
    p = VehicleParams.ictineu(dtype=F64)
    auv = AUV(
        p.replace(linear_damping=torch.zeros(6, dtype=F64), tau_p=torch.zeros(6, dtype=F64)),
        dtype=F64,
        max_integration_dt_s=0.02,
    )
    u, r = 0.4, 0.2
    # sway row of 4.16 with v = 0: the sway force (m - X_udot) u r keeps the vehicle on the circle
    m_x = (p.rigid_body_diag() + p.added_mass)[0].item()
    tau = torch.zeros(1, 100, 6, dtype=F64)
    tau[..., 1] = m_x * u * r
    v0 = torch.tensor([[u, 0, 0, 0, 0, r]], dtype=F64)
    with torch.no_grad():
        v, pose = auv.rollout_forces(tau, 0.1, velocity=v0)
    t = torch.arange(101, dtype=F64) * 0.1
    torch.testing.assert_close(pose[0, :, 0], u / r * torch.sin(r * t), atol=1e-6, rtol=0)
    torch.testing.assert_close(pose[0, :, 1], u / r * (1 - torch.cos(r * t)), atol=1e-6, rtol=0)
    torch.testing.assert_close(pose[0, :, 5], r * t, atol=1e-9, rtol=0)


def test_current_drags_a_resting_vehicle_to_the_current_speed():
    base = VehicleParams.ictineu(dtype=F64)
    # equal surge and sway added mass: no Munk moment, so the heading stays put
    added = base.added_mass.detach().clone()
    added[1] = added[0]
    p = base.replace(tau_p=torch.zeros(6, dtype=F64), added_mass=added)
    auv = AUV(p, current_world_mps=[0.1, -0.05, 0.0], dtype=F64)
    pose0 = torch.tensor([[0, 0, 0, 0, 0, 0.7]], dtype=F64)
    with torch.no_grad():
        v, pose = auv.rollout_forces(torch.zeros(1, 300, 6, dtype=F64), 0.1, pose=pose0)
    t = 30.0
    big_m = (p.rigid_body_diag() + p.added_mass)[:2]
    # without rotation each relative velocity decays as exp(-D t / M) (different per axis, so
    # compare in the body frame, where the current's components are fixed by the heading 0.7)
    c, s = math.cos(0.7), math.sin(0.7)
    vc_body = torch.tensor([c * 0.1 + s * -0.05, -s * 0.1 + c * -0.05], dtype=F64)
    expected = vc_body * (1 - torch.exp(-p.linear_damping[:2] * t / big_m))
    torch.testing.assert_close(v[0, -1, :2], expected, atol=1e-7, rtol=0)
    assert abs(pose[0, -1, 5].item() - 0.7) < 1e-12


def test_restoring_moments_make_small_roll_oscillate_at_the_closed_form_frequency():
    p = VehicleParams.ictineu(dtype=F64).replace(
        linear_damping=torch.zeros(6, dtype=F64), tau_p=torch.zeros(6, dtype=F64)
    )
    auv = AUV(p, dtype=F64, max_integration_dt_s=0.02)
    phi0 = 1e-3
    with torch.no_grad():
        _, pose = auv.rollout_forces(
            torch.zeros(1, 100, 6, dtype=F64), 0.1, pose=torch.tensor([[0, 0, 0, phi0, 0, 0]], dtype=F64)
        )
    stiffness = p.buoyancy_kg.item() * p.gravity_mps2 * -p.center_of_buoyancy_m[2].item()
    omega = math.sqrt(stiffness / (p.inertia_kg_m2[0] + p.added_mass[3]).item())
    t = torch.arange(101, dtype=F64) * 0.1
    torch.testing.assert_close(pose[0, :, 3], phi0 * torch.cos(omega * t), atol=1e-8, rtol=0)


def test_gradcheck_short_rollout():
    p = VehicleParams.ictineu(dtype=F64)
    damping = p.linear_damping.detach().clone().requires_grad_(True)
    added = p.added_mass.detach().clone().requires_grad_(True)
    tau = (torch.randn(1, 3, 6, dtype=F64) * 2).requires_grad_(True)
    v0 = torch.randn(1, 6, dtype=F64) * 0.2
    pose0 = torch.randn(1, 6, dtype=F64) * 0.1

    def run(damping, added, tau):
        from auv_torchrl.auv import rollout_body_forces

        q = dict(
            p.as_dict(), linear_damping=damping, added_mass=added, quadratic_damping=torch.full((6,), 2.0, dtype=F64)
        )
        v, pose = rollout_body_forces(
            q, v0, pose0, tau, 0.1, n_sub=1, current_world=torch.tensor([0.1, 0.0, 0.0], dtype=F64)
        )
        return v[:, -1], pose[:, -1]

    assert torch.autograd.gradcheck(run, (damping, added, tau))


def test_acceleration_at_rest_is_force_over_total_mass():
    p = VehicleParams.ictineu(dtype=F64)
    tau = torch.tensor([[2.0, -1.0, 0.5, 0.0, 0.0, 0.3]], dtype=F64)
    acc = dynamics.acceleration(torch.zeros(1, 6, dtype=F64), torch.zeros(1, 6, dtype=F64), tau, p.as_dict())
    total = torch.tensor([55 + 26.472, 55 + 29.235, 55 + 29.235, 1, 1, 4.583 + 7.674], dtype=F64)
    tau_p = torch.tensor([0.326, -0.033, 0.0, 0.0, 0.0, -0.013], dtype=F64)
    torch.testing.assert_close(acc[0, [0, 1, 2, 5]], ((tau[0] + tau_p) / total)[[0, 1, 2, 5]])
    assert acc[0, 3:5].abs().max() < 1e-15


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_row_form_rk4_is_the_block_form_bit_for_bit(dtype):
    """The step path's RK4 over rows (``rk4_step_rows`` of ``state_derivative_rows``) does, per element, the
    operations of the classical RK4 on the [12, N] block (of ``derivative_cm``): the same numbers exactly, with
    per-vehicle parameters and a current."""
    from auv_torchrl.auv.integrators import rk4_step_rows

    def rk4_step(f, y, dt_s):  # the block form: each stage one [12, N] tensor
        k1 = f(y)
        k2 = f(torch.add(y, k1, alpha=0.5 * dt_s))
        k3 = f(torch.add(y, k2, alpha=0.5 * dt_s))
        k4 = f(torch.add(y, k3, alpha=dt_s))
        return torch.add(y, torch.add(torch.add(k1, k4), torch.add(k2, k3), alpha=2.0), alpha=dt_s / 6.0)

    def state_derivative(y, tau, c, current):
        return torch.cat(dynamics.derivative_cm(y[:6], y[6:], tau, c, current), 0)

    g = torch.Generator().manual_seed(3)
    n = 37
    base = VehicleParams.ictineu(dtype=dtype)
    params = base.replace(linear_damping=base.linear_damping * (1 + 0.2 * torch.rand(n, 6, generator=g, dtype=dtype)))
    c = dynamics.constants(params.as_dict(), 1)
    y = torch.randn(12, n, generator=g, dtype=dtype) * 0.3
    tau = torch.randn(6, n, generator=g, dtype=dtype) * 5
    current = torch.randn(n, 3, generator=g, dtype=dtype) * 0.1
    block = rk4_step(lambda y_: state_derivative(y_, tau, c, current), y, 0.1)
    rows = rk4_step_rows(lambda y_: dynamics.state_derivative_rows(y_, tau.unbind(0), c, current), list(y), 0.1)
    assert torch.equal(torch.stack(rows, 0), block)
    assert not torch.equal(block, y)  # the step moved the state
