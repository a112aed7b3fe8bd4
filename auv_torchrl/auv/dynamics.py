"""The 6-DoF body-frame dynamics of eq. 4.1 with the simplifications of 4.1.1, as functions.

    M v_dot + C(v) v + D(v) v = tau + G(eta) + tau_p                       (4.1)

M is diagonal (4.14), D diagonal linear + quadratic (4.11), C the Coriolis and centripetal
matrix of 4.16, G the restoring forces of 4.8 (4.7 when weight and buoyancy differ) and
eta_dot = J(eta) v the Euler-angle (z-y-x) kinematics. ``p`` is ``VehicleParams.as_dict()``
(or the same keys with substituted tensors: the gradient fit passes its own). Shapes: velocity,
pose and force ``[..., 6]``; parameters broadcast against the leading dims.

The step path is component-major: a DoF-indexed quantity is a [6, ...] block, or its 6 "rows"
(tensors of the batch shape), so that every operation runs on contiguous memory; parameter
combinations are computed once per rollout (``constants``). ``acceleration`` and
``coriolis_force`` are the ``[..., 6]`` entry points for analysis.

Current (optional): a constant, irrotational current ``current_world`` [m/s] in the world frame.
Damping and the added-mass terms act on the relative velocity v_r = v - (R^T v_c, 0); since
v_c is constant in the world, d(R^T v_c)/dt = -omega x R^T v_c.
"""

from __future__ import annotations

import torch


def _trig(pose_rows):
    phi, theta, psi = pose_rows[3:6]
    return phi.sin(), phi.cos(), theta.sin(), theta.cos(), psi.sin(), psi.cos()


def mass_diag(p) -> torch.Tensor:
    """diag(M) = diag(M_RB) + diag(M_A), shape [..., 6] (eq. 4.14)."""
    m = p["mass_kg"].unsqueeze(-1)
    rigid = torch.cat([m.expand(*m.shape[:-1], 3), p["inertia_kg_m2"].expand(*m.shape[:-1], 3)], -1)
    return rigid + p["added_mass"]


def coriolis_matrix(velocity: torch.Tensor, p) -> torch.Tensor:
    """C(v) = C_RB(v) + C_A(v) of eq. 4.16 as a [..., 6, 6] matrix (diagonal M, CG at origin).

    The step path uses ``coriolis_force`` (the same product written with cross products); this
    matrix form is the thesis's, kept for analysis and to test the fast form against.
    """
    u, v, w, pr, q, r = velocity.unbind(-1)
    m = p["mass_kg"]
    ixx, iyy, izz = p["inertia_kg_m2"].unbind(-1)
    xa, ya, za, ka, ma, na = p["added_mass"].unbind(-1)  # -X_udot, ..., -N_rdot
    z = torch.zeros_like(u)
    mu, mv, mw = m * u, m * v, m * w
    rigid = [
        [z, z, z, z, mw, -mv],
        [z, z, z, -mw, z, mu],
        [z, z, z, mv, -mu, z],
        [z, mw, -mv, z, izz * r, -iyy * q],
        [-mw, z, mu, -izz * r, z, ixx * pr],
        [mv, -mu, z, iyy * q, -ixx * pr, z],
    ]
    # Rows 5-6 of the rigid part take Fossen's -m S(nu_1) where the thesis prints zeros (its
    # row 4 has it): that keeps C skew-symmetric; the product with v is the same either way.
    added = [
        [z, z, z, z, za * w, -ya * v],
        [z, z, z, -za * w, z, xa * u],
        [z, z, z, ya * v, -xa * u, z],
        [z, za * w, -ya * v, z, na * r, -ma * q],
        [-za * w, z, xa * u, -na * r, z, ka * pr],
        [ya * v, -xa * u, z, ma * q, -ka * pr, z],
    ]
    rows = [torch.stack([a + b for a, b in zip(ra, rb)], -1) for ra, rb in zip(rigid, added)]
    return torch.stack(rows, -2)


def constants(p, batch_ndim: int) -> dict:
    """The parameter combinations the step path needs, computed once per rollout rather than in
    every RK4 stage: rows (per-DoF tensors broadcasting against a state row of ``batch_ndim``
    dims) and component-major columns [6, ...]."""

    def col(x):
        x = x.movedim(-1, 0)
        return x.reshape(*x.shape, *([1] * (1 + batch_ndim - x.dim())))

    g = p["gravity_mps2"]
    buoy = p["buoyancy_kg"] * g
    added = p["added_mass"].unbind(-1)
    inertia = p["inertia_kg_m2"].unbind(-1)
    xb, yb, zb = p["center_of_buoyancy_m"].unbind(-1)
    return {
        "m": p["mass_kg"],
        "added": added,
        "rot": tuple(i + a for i, a in zip(inertia, added[3:])),
        "net": p["mass_kg"] * g - buoy,
        "bx": buoy * xb,
        "by": buoy * yb,
        "bz": buoy * zb,
        "lin": col(p["linear_damping"]),
        "quad": col(p["quadratic_damping"]),
        "tau_p": col(p["tau_p"]),
        "inv_mass": col(1.0 / mass_diag(p)),
    }


def coriolis_rows(vel, c, rel=None) -> list[torch.Tensor]:
    """C_RB(v) v + C_A(v_r) v_r (eq. 4.16) in row form; ``rel`` = v_r rows (default v); ``c``
    from ``constants``.

    With diagonal M: (omega x (m nu_1 + A_1 nu_1r), omega x ((I + A_2) omega) + nu_1r x A_1 nu_1r).
    """
    u, v, w, pr, q, r = vel
    ur, vr, wr = (u, v, w) if rel is None else rel[:3]
    m = c["m"]
    xa, ya, za = c["added"][:3]
    ax, ay, az = xa * ur, ya * vr, za * wr  # A_1 nu_1r
    lx, ly, lz = m * u + ax, m * v + ay, m * w + az  # m nu_1 + A_1 nu_1r
    jx, jy, jz = c["rot"][0] * pr, c["rot"][1] * q, c["rot"][2] * r
    return [
        q * lz - r * ly,
        r * lx - pr * lz,
        pr * ly - q * lx,
        q * jz - r * jy + vr * az - wr * ay,
        r * jx - pr * jz + wr * ax - ur * az,
        pr * jy - q * jx + ur * ay - vr * ax,
    ]


def restoring_rows(trig, c) -> list[torch.Tensor]:
    """G(eta) of eq. 4.7 (4.8 when neutrally buoyant), CG at the body origin, row form."""
    sphi, cphi, sth, cth = trig[:4]
    cs, cc = cth * sphi, cth * cphi
    net, bx, by, bz = c["net"], c["bx"], c["by"], c["bz"]
    return [-net * sth, net * cs, net * cc, bz * cs - by * cc, bx * cc + bz * sth, -bx * cs - by * sth]


def kinematics_rows(vel, trig) -> list[torch.Tensor]:
    """eta_dot = J(eta) v: world position rate R(eta) v_1 and Euler-angle rates T(eta) omega."""
    u, v, w, p_, q, r = vel
    sf, cf, st, ct, sp, cp = trig
    # R = Rz Ry Rx applied factor by factor (the entries of ``rotation_body_to_world``)
    a, b = cf * v - sf * w, sf * v + cf * w
    c = ct * u + st * b
    qr = sf * q + cf * r
    return [cp * c - sp * a, sp * c + cp * a, ct * b - st * u, p_ + qr * st / ct, cf * q - sf * r, qr / ct]


def _world_to_body(vec, trig):
    """R(eta)^T x for a world vector's rows (x, y, z)."""
    sf, cf, st, ct, sp, cp = trig
    x, y, z = vec
    a1, a2 = cp * x + sp * y, -sp * x + cp * y
    b1, b3 = ct * a1 - st * z, st * a1 + ct * z
    return [b1, cf * a2 + sf * b3, -sf * a2 + cf * b3]


def as_column(x: torch.Tensor, like: torch.Tensor) -> torch.Tensor:
    """A [..., k] parameter as a component-major [k, ...] block broadcasting against ``like``."""
    x = x.movedim(-1, 0)
    return x.reshape(*x.shape, *([1] * (like.dim() - x.dim())))


def damping_rows(vel, c) -> list[torch.Tensor]:
    """D(v) v with the diagonal D of eq. 4.11, as 6 rows for the velocity's 6 rows."""
    lin, quad = c["lin"].unbind(0), c["quad"].unbind(0)
    return [(lin[i] + quad[i] * vel[i].abs()) * vel[i] for i in range(6)]


def derivative_rows(vel, pose, tau, c, current_world=None):
    """(v_dot, eta_dot) of eq. 4.1 and the kinematics as rows (6 tensors of the batch shape each), ``c`` from
    ``constants``: v_dot = M^-1 (tau + G(eta) + tau_p - C(v) v - D(v_r) v_r). Elementwise over the batch, with no
    [6, ...] block in between: a compiled integrator keeps every stage's rows in registers (one loop over the
    vehicles); the same operations, in the same order, as ``derivative_cm``."""
    vel, tau = list(vel), list(tau)
    trig = _trig(pose)
    g = restoring_rows(trig, c)
    if current_world is None:
        rel, cor = vel, coriolis_rows(vel, c)
    else:
        vc = _world_to_body(current_world.unbind(-1), trig)
        rel = [vel[0] - vc[0], vel[1] - vc[1], vel[2] - vc[2], *vel[3:]]
        cor = coriolis_rows(vel, c, rel)
        # M_A acts on v_r_dot = v_dot + omega x vc (vc is constant in the world frame)
        pr, q, r = vel[3:]
        xa, ya, za = c["added"][:3]
        cor[0] = cor[0] + xa * (q * vc[2] - r * vc[1])
        cor[1] = cor[1] + ya * (r * vc[0] - pr * vc[2])
        cor[2] = cor[2] + za * (pr * vc[1] - q * vc[0])
    tau_p, inv_mass, damping = c["tau_p"].unbind(0), c["inv_mass"].unbind(0), damping_rows(rel, c)
    vdot = [((tau[i] + g[i]) + tau_p[i] - cor[i] - damping[i]) * inv_mass[i] for i in range(6)]
    return vdot, kinematics_rows(vel, trig)


def derivative_cm(vel: torch.Tensor, pose: torch.Tensor, tau: torch.Tensor, c, current_world=None):
    """(v_dot, eta_dot) of eq. 4.1 and the kinematics for component-major [6, ...] blocks, ``c``
    from ``constants`` (``derivative_rows`` on their rows)."""
    vdot, etadot = derivative_rows(vel.unbind(0), pose.unbind(0), tau.unbind(0), c, current_world)
    return torch.stack(torch.broadcast_tensors(*vdot), 0), torch.stack(torch.broadcast_tensors(*etadot), 0)


def state_derivative_rows(y, tau, c, current_world=None) -> list[torch.Tensor]:
    """y_dot as 12 rows for the state y = (v, eta) as 12 rows under forces tau as 6 rows (``derivative_rows``)."""
    vdot, etadot = derivative_rows(y[:6], y[6:], tau, c, current_world)
    return [*vdot, *etadot]


def coriolis_force(velocity: torch.Tensor, p, relative: torch.Tensor | None = None) -> torch.Tensor:
    """C_RB(v) v + C_A(v_r) v_r (eq. 4.16), shape [..., 6]."""
    rel = None if relative is None else relative.unbind(-1)
    return torch.stack(coriolis_rows(velocity.unbind(-1), constants(p, velocity.dim() - 1), rel), -1)


def acceleration(
    velocity: torch.Tensor, pose: torch.Tensor, tau: torch.Tensor, p, current_world: torch.Tensor | None = None
) -> torch.Tensor:
    """v_dot of eq. 4.1, shape [..., 6]."""
    c = constants(p, velocity.dim() - 1)
    vdot, _ = derivative_cm(velocity.movedim(-1, 0), pose.movedim(-1, 0), tau.movedim(-1, 0), c, current_world)
    return vdot.movedim(0, -1)


def rotation_body_to_world(euler: torch.Tensor) -> torch.Tensor:
    """R(phi, theta, psi) = Rz Ry Rx (z-y-x Euler angles), [..., 3] -> [..., 3, 3]."""
    phi, theta, psi = euler.unbind(-1)
    sf, cf, st, ct, sp, cp = phi.sin(), phi.cos(), theta.sin(), theta.cos(), psi.sin(), psi.cos()
    return torch.stack(
        [
            torch.stack([cp * ct, -sp * cf + cp * st * sf, sp * sf + cp * cf * st], -1),
            torch.stack([sp * ct, cp * cf + sf * st * sp, -cp * sf + st * sp * cf], -1),
            torch.stack([-st, ct * sf, ct * cf], -1),
        ],
        -2,
    )
