"""Diagnostics read by the host at output frames (not part of the step).

``measure_state`` writes, per particle, the largest overlap of its current position with
any neighbour or plane (as a fraction of the smaller radius) and whether its position,
velocity and angular velocity are finite.  The host reads these two small arrays at
frames to decide whether the run may go on.
"""

import warp as wp

from .contact import ContactModel, NeighborSlots, ParticleMotion
from .stage import stage


@stage
def measure_state(
    i: int,  # particle
    # Model:
    model: ContactModel,
    # State in:
    motion: ParticleMotion,
    neighbors: NeighborSlots,
    neighbor_capacity: int,
    # Out:
    overlap_out: wp.array(dtype=float),
    finite_out: wp.array(dtype=int),
):
    x = motion.x[i]
    v = motion.v[i]
    w = motion.omega[i]
    finite = int(1)
    for a in range(3):
        if not (wp.isfinite(x[a]) and wp.isfinite(v[a]) and wp.isfinite(w[a])):
            finite = 0
    finite_out[i] = finite
    worst = float(0.0)
    if model.particle_fixed[i] == 0:
        r_i = model.particle_radius[i]
        for s in range(wp.min(neighbors.count[i], neighbor_capacity)):
            j = neighbors.indices[i * neighbor_capacity + s]
            r_j = model.particle_radius[j]
            delta = r_i + r_j - wp.length(motion.x[j] - x)
            worst = wp.max(worst, delta / wp.min(r_i, r_j))
        for k in range(model.plane_count):
            gap = wp.dot(x - model.plane_point[k], model.plane_normal[k])
            if gap > -r_i:
                worst = wp.max(worst, (r_i - gap) / r_i)
    overlap_out[i] = worst
