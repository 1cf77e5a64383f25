"""Stage 2 -- contacts: Hertz--Mindlin particle--particle and particle--plane forces.

The pair law is written once for one contact (:func:`hertz_mindlin`) and used for
both particle--particle and particle--plane contacts.  The contact kernel is a
*gather*: thread ``i`` loops over its own neighbour list and the planes and sums
the forces that act on particle ``i`` only, so no atomics are needed (with
``contact_lanes`` L > 1, L threads share particle i's slots and a second kernel
adds their sums up, in lane order).  Each
free--free pair is therefore evaluated twice, once from each side; the two
evaluations are exact mirror images in IEEE arithmetic (every quantity is built
from antisymmetric differences and commutative sums), so Newton's third law
holds to round-off.

Tangential history lives in fixed-capacity per-particle slots, keyed by the
partner id (a particle index, or ``particle_count + plane index`` for planes),
double-buffered: the kernel reads ``history_in`` and writes ``history_out`` (:class:`HistorySlots`).
Overflow of the slots is reported through ``overflow_out`` and never drops a
contact silently: the host grows the buffers and repeats the interval.

Equations (sources):

* Hertz normal force  F_n = 4/3 E* sqrt(R*) delta^(3/2)               (Hertz 1882; Johnson 1985, eq. 4.22)
* Mindlin tangential stiffness  k_t = 8 G* sqrt(R* delta)               (Mindlin 1949; Di Renzo & Di Maio 2004)
* Dashpots  c = 2 h sqrt(m* k), k the tangent stiffness dF/d(delta)    (damping ratio h of the seed paper)
* Effective properties  1/E* = (1-nu_i^2)/E_i + (1-nu_j^2)/E_j,
  1/G* = 2(2-nu_i)(1+nu_i)/E_i + 2(2-nu_j)(1+nu_j)/E_j,
  1/R* = 1/R_i + 1/R_j,  1/m* = 1/m_i + 1/m_j                           (Di Renzo & Di Maio 2004, Table 1)
* Pair friction  mu = min(mu_i, mu_j)  (a frictionless wall stays frictionless);
  pair damping ratio  h = (h_i + h_j) / 2.
  E*, sqrt(4 G*/E*), mu and h of every material pair are tabulated once on the host
  (warpdem.materials.contact_pair, Model.material_pair): the kernel reads one vec4 per contact.
"""

import warp as wp

from .stage import stage


@wp.struct
class ContactModel:
    """What the contact kernels read of the model (set-up tables): per particle the radius [m], 1/mass
    [1/kg], material and fixed flag; the material-pair table (E*, sqrt(4 G*/E*), mu, h at row
    material_i * material_count + material_j); per plane a point [m], the unit normal and material."""

    particle_radius: wp.array(dtype=float)
    particle_inv_mass: wp.array(dtype=float)
    particle_material: wp.array(dtype=int)
    particle_fixed: wp.array(dtype=int)
    material_pair: wp.array(dtype=wp.vec4)
    material_count: int
    plane_point: wp.array(dtype=wp.vec3)
    plane_normal: wp.array(dtype=wp.vec3)
    plane_material: wp.array(dtype=int)
    plane_count: int
    particle_count: int


@wp.struct
class ParticleMotion:
    """The particles' centres [m] (float32 with the compensated remainder), velocities [m/s] and angular
    velocities [rad/s]."""

    x: wp.array(dtype=wp.vec3)
    x_residual: wp.array(dtype=wp.vec3)
    v: wp.array(dtype=wp.vec3)
    omega: wp.array(dtype=wp.vec3)


@wp.struct
class NeighborSlots:
    """The Verlet list: particle i's count[i] neighbours in indices[i capacity ...] (the capacity is an
    argument of its own)."""

    count: wp.array(dtype=int)
    indices: wp.array(dtype=int)


@wp.struct
class HistorySlots:
    """One side of the double-buffered contact history: per particle its count, per slot (i capacity + s)
    the partner id and the tangential spring xi [m]."""

    count: wp.array(dtype=int)
    partner: wp.array(dtype=int)
    xi: wp.array(dtype=wp.vec3)


@wp.struct
class ContactResult:
    force: wp.vec3
    torque: wp.vec3
    xi: wp.vec3
    normal_force: float


@wp.func
def hertz_mindlin(
    n: wp.vec3,
    delta: float,
    v_rel: wp.vec3,
    lever: wp.vec3,
    xi_old: wp.vec3,
    e_star: float,
    tangent_ratio: float,
    r_star: float,
    m_star: float,
    friction: float,
    damping_ratio: float,
    dt: float,
):
    """Force and torque on body *i* of one Hertz--Mindlin contact.

    n         unit normal from body i towards its partner [-]
    delta     overlap > 0 [m]
    v_rel     velocity of i's contact point relative to the partner's [m/s]
    lever     vector from i's centre to the contact point [m]
    xi_old    tangential spring displacement carried from the last step [m]
    tangent_ratio  sqrt(k_t / k_n) = sqrt(4 G* / E*) of the material pair [-]

    Normal:      F_n = max(0, 4/3 E* sqrt(R*) delta^1.5 + c_n v_n),
                 k_n = 2 E* sqrt(R* delta),  c_n = 2 h sqrt(m* k_n)
                 (v_n = v_rel . n > 0 while approaching; never tensile).
    Tangential:  xi is rotated onto the current tangent plane keeping its length,
                 xi += v_t dt;  F_t = -k_t xi - c_t v_t,  k_t = 8 G* sqrt(R* delta),
                 c_t = 2 h sqrt(m* k_t); when |F_t| > mu F_n the force is cut to
                 the Coulomb limit and the spring is reset to xi = -F_t / k_t.
    Since k_t / k_n = 4 G* / E* is a constant of the pair, k_t = s^2 k_n and c_t = s c_n with
    s = ``tangent_ratio``; lengths are compared squared (a square root only to rescale).
    """
    sqrt_rd = wp.sqrt(r_star * delta)
    k_n = 2.0 * e_star * sqrt_rd
    c_n = 2.0 * damping_ratio * wp.sqrt(m_star * k_n)
    v_n = wp.dot(v_rel, n)
    f_n = wp.max((4.0 / 3.0) * e_star * sqrt_rd * delta + c_n * v_n, 0.0)

    v_t = v_rel - v_n * n
    # rotate the stored spring onto the current tangent plane, keeping its length
    xi = xi_old - wp.dot(xi_old, n) * n
    xi_proj_sq = wp.dot(xi, xi)
    if xi_proj_sq > 0.0:
        xi = xi * wp.sqrt(wp.dot(xi_old, xi_old) / xi_proj_sq)
    xi = xi + v_t * dt

    k_t = tangent_ratio * tangent_ratio * k_n
    c_t = tangent_ratio * c_n
    f_t = -k_t * xi - c_t * v_t
    f_t_sq = wp.dot(f_t, f_t)
    f_limit = friction * f_n
    if f_t_sq > f_limit * f_limit:
        f_t = f_t * (f_limit / wp.sqrt(f_t_sq))
        xi = -f_t / k_t

    r = ContactResult()
    r.force = -f_n * n + f_t
    r.torque = wp.cross(lever, f_t)
    r.xi = xi
    r.normal_force = f_n
    return r


@wp.func
def add_cell_force(
    x: wp.vec3,
    f_n: float,
    origin: wp.vec3,
    inv_spacing: wp.vec3,
    shape: wp.vec3i,
    cell_force_out: wp.array3d(dtype=wp.float64),
):
    """Add a contact's normal force magnitude to the pressure cell holding its contact point x."""
    c = wp.vec3i(0, 0, 0)
    for a in range(3):
        c[a] = int(wp.floor((x[a] - origin[a]) * inv_spacing[a]))
        if c[a] < 0 or c[a] >= shape[a]:
            return
    wp.atomic_add(cell_force_out, c[0], c[1], c[2], wp.float64(f_n))


@wp.func
def find_history(i: int, partner: int, capacity: int, history_in: HistorySlots):
    """Tangential displacement stored last step for contact (i, partner), zero if new."""
    count = wp.min(history_in.count[i], capacity)
    for s in range(count):
        if history_in.partner[i * capacity + s] == partner:
            return history_in.xi[i * capacity + s]
    return wp.vec3(0.0)


@wp.struct
class ContactSum:
    force: wp.vec3
    torque: wp.vec3
    max_overlap: float
    count: int


@wp.func
def particle_contacts(
    i: int,
    first: int,
    stride: int,
    model: ContactModel,
    dt: float,
    motion: ParticleMotion,
    neighbors: NeighborSlots,
    neighbor_capacity: int,
    history_in: HistorySlots,
    contact_capacity: int,
    cell_force_enabled: int,
    cell_origin: wp.vec3,
    cell_inv_spacing: wp.vec3,
    cell_shape: wp.vec3i,
    cell_force_out: wp.array3d(dtype=wp.float64),
    history_base: int,
    partner_out: wp.array(dtype=int),
    xi_out: wp.array(dtype=wp.vec3),
    max_overlap_in: float,
):
    """The contacts of free particle ``i`` with its neighbour slots first, first + stride, ... and its
    planes first, first + stride, ...: summed force and torque on i, largest overlap / smaller radius
    (starting from ``max_overlap_in``) and the number of contacts; each contact's partner and spring
    are written to ``partner_out``/``xi_out`` at ``history_base + c`` for c < ``contact_capacity``.
    With first = 0, stride = 1 that is all of i's contacts, in list order (:data:`eval_contacts`)."""
    x_i = motion.x[i]
    res_i = motion.x_residual[i]
    r_i = model.particle_radius[i]
    pair_row = model.particle_material[i] * model.material_count
    inv_m_i = model.particle_inv_mass[i]
    v_i = motion.v[i]
    w_i = motion.omega[i]
    f = wp.vec3(0.0)
    tau = wp.vec3(0.0)
    count = int(0)
    max_overlap = max_overlap_in

    # particle--particle contacts from the neighbour list
    for s in range(first, wp.min(neighbors.count[i], neighbor_capacity), stride):
        j = neighbors.indices[i * neighbor_capacity + s]
        # float32 difference of nearby centres is exact; the compensated remainders restore
        # the bits below float32 resolution (overlaps of stiff beads are ~1e-8 m, an ulp of
        # a 20 mm coordinate is 1.9e-9 m)
        d_vec = (motion.x[j] - x_i) + (motion.x_residual[j] - res_i)
        dist = wp.length(d_vec)
        r_j = model.particle_radius[j]
        delta = r_i + r_j - dist
        if delta > 0.0 and dist > 0.0:
            n = d_vec / dist
            pair = model.material_pair[pair_row + model.particle_material[j]]
            lever_i = r_i * n
            v_rel = (v_i + wp.cross(w_i, lever_i)) - (motion.v[j] - wp.cross(motion.omega[j], r_j * n))
            xi_old = find_history(i, j, contact_capacity, history_in)
            res = hertz_mindlin(
                n,
                delta,
                v_rel,
                lever_i,
                xi_old,
                pair[0],
                pair[1],
                r_i * r_j / (r_i + r_j),
                1.0 / (inv_m_i + model.particle_inv_mass[j]),
                pair[2],
                pair[3],
                dt,
            )
            f = f + res.force
            tau = tau + res.torque
            max_overlap = wp.max(max_overlap, delta / wp.min(r_i, r_j))
            # each contact counted once: by the lower index, or by the free side of a wall contact
            if cell_force_enabled != 0 and (i < j or model.particle_fixed[j] != 0):
                add_cell_force(
                    x_i + (r_i - 0.5 * delta) * n,
                    res.normal_force,
                    cell_origin,
                    cell_inv_spacing,
                    cell_shape,
                    cell_force_out,
                )
            if count < contact_capacity:
                partner_out[history_base + count] = j
                xi_out[history_base + count] = res.xi
            count += 1

    # particle--plane contacts
    for k in range(first, model.plane_count, stride):
        m = model.plane_normal[k]
        gap = wp.dot(x_i - model.plane_point[k], m) + wp.dot(res_i, m)
        delta = r_i - gap
        if delta > 0.0 and gap > -r_i:
            n = -m
            pair = model.material_pair[pair_row + model.plane_material[k]]
            lever_i = r_i * n
            v_rel = v_i + wp.cross(w_i, lever_i)
            xi_old = find_history(i, model.particle_count + k, contact_capacity, history_in)
            res = hertz_mindlin(
                n,
                delta,
                v_rel,
                lever_i,
                xi_old,
                pair[0],
                pair[1],
                r_i,
                1.0 / inv_m_i,
                pair[2],
                pair[3],
                dt,
            )
            f = f + res.force
            tau = tau + res.torque
            max_overlap = wp.max(max_overlap, delta / r_i)
            if cell_force_enabled != 0:
                add_cell_force(
                    x_i + (r_i - 0.5 * delta) * n,
                    res.normal_force,
                    cell_origin,
                    cell_inv_spacing,
                    cell_shape,
                    cell_force_out,
                )
            if count < contact_capacity:
                partner_out[history_base + count] = model.particle_count + k
                xi_out[history_base + count] = res.xi
            count += 1
    out = ContactSum()
    out.force = f
    out.torque = tau
    out.max_overlap = max_overlap
    out.count = count
    return out


@stage
def eval_contacts(
    i: int,  # particle
    # Model:
    model: ContactModel,
    dt_in: wp.array(dtype=float),
    # State in:
    motion: ParticleMotion,
    neighbors: NeighborSlots,
    neighbor_capacity: int,
    history_in: HistorySlots,
    contact_capacity: int,
    cell_force_enabled: int,
    cell_origin: wp.vec3,
    cell_inv_spacing: wp.vec3,
    cell_shape: wp.vec3i,
    # Out:
    cell_force_out: wp.array3d(dtype=wp.float64),
    history_out: HistorySlots,
    particle_f_out: wp.array(dtype=wp.vec3),
    particle_torque_out: wp.array(dtype=wp.vec3),
    particle_overlap_inout: wp.array(dtype=float),
    overflow_out: wp.array(dtype=int),
):
    """One thread per particle: all its contacts (:func:`particle_contacts`), written in place."""
    f = wp.vec3(0.0)
    tau = wp.vec3(0.0)
    count = int(0)
    max_overlap = particle_overlap_inout[i]
    if model.particle_fixed[i] == 0:
        r = particle_contacts(
            i, 0, 1, model, dt_in[0], motion, neighbors, neighbor_capacity, history_in, contact_capacity,
            cell_force_enabled, cell_origin, cell_inv_spacing, cell_shape, cell_force_out,
            i * contact_capacity, history_out.partner, history_out.xi, max_overlap,
        )  # fmt: skip
        f = r.force
        tau = r.torque
        count = r.count
        max_overlap = r.max_overlap
        if count > contact_capacity:
            wp.atomic_max(overflow_out, 1, count)

    history_out.count[i] = wp.min(count, contact_capacity)
    particle_f_out[i] = f
    particle_torque_out[i] = tau
    particle_overlap_inout[i] = max_overlap


@stage
def eval_contact_lanes(
    t: int,  # thread g n + i: lane g of particle i
    # Model:
    model: ContactModel,
    dt_in: wp.array(dtype=float),
    # State in:
    motion: ParticleMotion,
    neighbors: NeighborSlots,
    neighbor_capacity: int,
    history_in: HistorySlots,
    contact_capacity: int,
    cell_force_enabled: int,
    cell_origin: wp.vec3,
    cell_inv_spacing: wp.vec3,
    cell_shape: wp.vec3i,
    particle_overlap: wp.array(dtype=float),
    # Out:
    cell_force_out: wp.array3d(dtype=wp.float64),
    lane_partner_out: wp.array(dtype=int),
    lane_xi_out: wp.array(dtype=wp.vec3),
    lane_sum_out: wp.array(dtype=ContactSum),
):
    """Lane g of particle i (thread g n + i) takes i's neighbour slots and planes g, g + L, g + 2 L, ...
    (L lanes per particle, the launch is over L n threads): partial sums and its own history slots.
    :data:`merge_contact_lanes` adds the lanes up.  For tiny scenes run by one block, where a thread
    per particle leaves most of the block idle and each thread walks ~10 slots in a row."""
    n = model.particle_count
    i = t % n
    r = ContactSum()
    r.force = wp.vec3(0.0)
    r.torque = wp.vec3(0.0)
    r.max_overlap = particle_overlap[i]
    r.count = 0
    if model.particle_fixed[i] == 0:
        r = particle_contacts(
            i, t // n, lane_sum_out.shape[0] // n, model, dt_in[0], motion, neighbors, neighbor_capacity,
            history_in, contact_capacity, cell_force_enabled, cell_origin, cell_inv_spacing, cell_shape,
            cell_force_out, t * contact_capacity, lane_partner_out, lane_xi_out, r.max_overlap,
        )  # fmt: skip
    lane_sum_out[t] = r


@stage
def merge_contact_lanes(
    i: int,  # particle
    particle_count: int,
    contact_capacity: int,
    lane_partner: wp.array(dtype=int),
    lane_xi: wp.array(dtype=wp.vec3),
    lane_sum: wp.array(dtype=ContactSum),
    # Out:
    history_out: HistorySlots,
    particle_f_out: wp.array(dtype=wp.vec3),
    particle_torque_out: wp.array(dtype=wp.vec3),
    particle_overlap_out: wp.array(dtype=float),
    overflow_out: wp.array(dtype=int),
):
    """Particle i: the sums of its lanes (in lane order) and its history, lane after lane."""
    lanes = lane_sum.shape[0] // particle_count
    f = wp.vec3(0.0)
    tau = wp.vec3(0.0)
    max_overlap = lane_sum[i].max_overlap
    count = int(0)
    for g in range(lanes):
        t = g * particle_count + i
        r = lane_sum[t]
        f = f + r.force
        tau = tau + r.torque
        max_overlap = wp.max(max_overlap, r.max_overlap)
        for c in range(wp.min(r.count, contact_capacity)):
            if count + c < contact_capacity:
                history_out.partner[i * contact_capacity + count + c] = lane_partner[t * contact_capacity + c]
                history_out.xi[i * contact_capacity + count + c] = lane_xi[t * contact_capacity + c]
        count += r.count
    if count > contact_capacity:
        wp.atomic_max(overflow_out, 1, count)
    history_out.count[i] = wp.min(count, contact_capacity)
    particle_f_out[i] = f
    particle_torque_out[i] = tau
    particle_overlap_out[i] = max_overlap
