"""Stage 4 -- integrate: leapfrog (kick--drift) for translation and rotation, and the clock.

Scheme (Verlet leapfrog; e.g. Allen & Tildesley, *Computer Simulation of
Liquids*, 2nd ed., sec. 3.2): velocities live at half steps,

    v^{n+1/2} = v^{n-1/2} + dt (F^n / m + g + a_body(t^n))
    x^{n+1}   = x^n + dt v^{n+1/2}
    w^{n+1/2} = w^{n-1/2} + dt T^n / I,         I = 2/5 m r^2 (solid sphere)

second-order accurate in positions for position-dependent forces, symplectic,
one launch per step.  Spheres need no orientation for contact, and for an
isotropic inertia tensor the gyroscopic term w x (I w) vanishes.

Fixed particles have infinite mass: they move with their prescribed velocity plus the
kinematic table velocity V(t) of the clock (``x += dt v``); both are zero for a static wall.

Positions are float32 with a compensated remainder (Kahan 1965; the Fast2Sum of
Dekker 1971): ``particle_x_residual`` keeps what the float32 add rounded away,
so a particle at |x| = 20 mm moving at 0.1 mm/s with dt = 1e-6 s (a step of
1e-10 m, below half an ulp of x) still moves at the right mean speed instead of
freezing, at the cost of one more vec3 per particle.

The clock keeps the step index on the device (``int64``) and evaluates the
frame (body) acceleration ``a_body(t) = a_0 + A sin(omega t + phi)`` for the
next step, so changing time never requires re-capturing a graph.
"""

import warp as wp

from .contact import ParticleMotion
from .coupling import drag_gamma, table_step
from .neighbors import flag_rebuild


@wp.kernel
def integrate_particles(
    # Model:
    particle_inv_mass: wp.array(dtype=float),
    particle_inv_inertia: wp.array(dtype=float),
    particle_fixed: wp.array(dtype=int),
    particle_prescribed_velocity: wp.array(dtype=wp.vec3),
    gravity: wp.vec3,
    dt_in: wp.array(dtype=float),
    half_skin: float,
    table_velocity: wp.array(dtype=wp.vec3),
    # State in:
    particle_f: wp.array(dtype=wp.vec3),
    particle_torque: wp.array(dtype=wp.vec3),
    body_acceleration: wp.array(dtype=wp.vec3),
    particle_x_ref: wp.array(dtype=wp.vec3),
    coupled: int,
    particle_radius: wp.array(dtype=float),
    drag_law: int,
    fluid_density: float,
    fluid_viscosity: float,
    added_mass_coefficient: float,
    buoyancy: int,
    particle_pressure_force: wp.array(dtype=wp.vec3),
    particle_fluid_velocity: wp.array(dtype=wp.vec3),
    particle_fluid_acceleration: wp.array(dtype=wp.vec3),
    particle_porosity: wp.array(dtype=float),
    # Out (updated in place):
    motion_inout: ParticleMotion,
    particle_exchange_impulse_inout: wp.array(dtype=wp.vec3),
    rebuild_flag_out: wp.array(dtype=int),
):
    i = wp.tid()
    dt = dt_in[0]
    v = motion_inout.v[i]
    g = gravity + body_acceleration[0]
    if coupled == 0:
        if particle_fixed[i] == 0:
            v = v + dt * (particle_f[i] * particle_inv_mass[i] + g)
    else:
        # 3 fluid forces (kernels/coupling.py) from the fluid state sampled at the last fluid step:
        # drag gamma (u_f - v), integrated implicitly; -V_p grad p with buoyancy -V_p rho_f (g + a);
        # added mass m_a (Du_f/Dt - dv/dt) with m_a moved to the left:
        # (m + m_a + dt gamma) dv = dt (F_c + F_p + m_a Du_f/Dt + gamma (u_f - v) + m g)
        r = particle_radius[i]
        vol = 4.0 / 3.0 * wp.pi * r * r * r
        u_f = particle_fluid_velocity[i]
        a_f = particle_fluid_acceleration[i]
        gamma = drag_gamma(
            drag_law,
            particle_porosity[i],
            wp.length(u_f - v),
            2.0 * r,
            vol,
            fluid_density,
            fluid_density * fluid_viscosity,
        )
        m_a = added_mass_coefficient * fluid_density * vol
        v_old = v
        if particle_fixed[i] == 0:
            m = 1.0 / particle_inv_mass[i]
            f_p = particle_pressure_force[i] - float(buoyancy) * vol * fluid_density * g
            f = particle_f[i] + f_p + m_a * a_f + gamma * (u_f - v) + m * g
            v = v + dt * f / (m + m_a + dt * gamma)
        # impulse of drag + added mass on the particle, returned to the fluid at its next step
        j = dt * (gamma * (u_f - v) + m_a * a_f) - m_a * (v - v_old)
        particle_exchange_impulse_inout[i] = particle_exchange_impulse_inout[i] + j
    if particle_fixed[i] == 0:
        motion_inout.omega[i] = motion_inout.omega[i] + dt * particle_torque[i] * particle_inv_inertia[i]
    else:
        v = particle_prescribed_velocity[i] + table_velocity[0]
    motion_inout.v[i] = v
    x_old = motion_inout.x[i]
    dx = dt * v + motion_inout.x_residual[i]
    x = x_old + dx
    motion_inout.x_residual[i] = dx - (x - x_old)  # what the float32 add rounded away
    motion_inout.x[i] = x
    flag_rebuild(x, particle_x_ref[i], half_skin, rebuild_flag_out)


@wp.kernel
def advance_clock(
    dt_in: wp.array(dtype=float),
    accel_vectors: wp.array(dtype=wp.vec3),
    accel_scalars: wp.array(dtype=wp.float64),
    table_vectors: wp.array(dtype=wp.vec3),
    table_scalars: wp.array(dtype=wp.float64),
    # Out:
    step_index_inout: wp.array(dtype=wp.int64),
    sim_time_out: wp.array(dtype=wp.float64),
    body_acceleration_out: wp.array(dtype=wp.vec3),
    table_velocity_inout: wp.array(dtype=wp.vec3),
    table_travel_inout: wp.array(dtype=wp.vec3d),
):
    """step += 1; t = step dt (float64); a_body(t) = a_0 + A sin(omega t + phi) of the frame; the
    kinematic table velocity V(t) = b_0 t + (B / w)(cos psi - cos(w t + psi)), the integral from 0 of
    the table acceleration b_0 + B sin(w t + psi); the table's travel (float64) += dt V of the step
    that ends here, the displacement ``integrate_particles`` gave the fixed particles.

    accel_vectors = [a_0, A] [m/s^2], accel_scalars = [omega [rad/s], phi [rad]];
    table_vectors = [b_0, B] [m/s^2], table_scalars = [w [rad/s], psi [rad]] (w = 0: no table motion).
    """
    n = step_index_inout[0] + wp.int64(1)
    step_index_inout[0] = n
    t = wp.float64(n) * wp.float64(dt_in[0])
    sim_time_out[0] = t
    s = wp.sin(accel_scalars[0] * t + accel_scalars[1])
    body_acceleration_out[0] = accel_vectors[0] + float(s) * accel_vectors[1]
    w = table_scalars[0]
    vel = wp.vec3(0.0)
    if w > wp.float64(0.0):
        table_travel_inout[0] = table_travel_inout[0] + table_step(dt_in[0], table_velocity_inout[0])
        c = (wp.cos(table_scalars[1]) - wp.cos(w * t + table_scalars[1])) / w
        vel = float(t) * table_vectors[0] + float(c) * table_vectors[1]
    table_velocity_inout[0] = vel
