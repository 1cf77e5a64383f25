"""Diagnostics read by the host at output frames (not part of the step).

``measure_state`` writes, per particle, the largest overlap of its current position with
any neighbour or plane (as a fraction of the smaller radius) and whether its position,
velocity and angular velocity are finite.  The host reads these two small arrays at
frames to decide whether the run may go on.
"""

import warp as wp


@wp.kernel
def measure_state(
    # Model:
    particle_radius: wp.array(dtype=float),
    particle_fixed: wp.array(dtype=int),
    plane_point: wp.array(dtype=wp.vec3),
    plane_normal: wp.array(dtype=wp.vec3),
    plane_count: int,
    # State in:
    particle_x: wp.array(dtype=wp.vec3),
    particle_v: wp.array(dtype=wp.vec3),
    particle_omega: wp.array(dtype=wp.vec3),
    neighbor_count: wp.array(dtype=int),
    neighbor_list: wp.array(dtype=int),
    neighbor_capacity: int,
    # Out:
    overlap_out: wp.array(dtype=float),
    finite_out: wp.array(dtype=int),
):
    i = wp.tid()
    x = particle_x[i]
    v = particle_v[i]
    w = particle_omega[i]
    finite = int(1)
    for a in range(3):
        if not (wp.isfinite(x[a]) and wp.isfinite(v[a]) and wp.isfinite(w[a])):
            finite = 0
    finite_out[i] = finite
    worst = float(0.0)
    if particle_fixed[i] == 0:
        r_i = particle_radius[i]
        for s in range(wp.min(neighbor_count[i], neighbor_capacity)):
            j = neighbor_list[i * neighbor_capacity + s]
            r_j = particle_radius[j]
            delta = r_i + r_j - wp.length(particle_x[j] - x)
            worst = wp.max(worst, delta / wp.min(r_i, r_j))
        for k in range(plane_count):
            gap = wp.dot(x - plane_point[k], plane_normal[k])
            if gap > -r_i:
                worst = wp.max(worst, (r_i - gap) / r_i)
    overlap_out[i] = worst
