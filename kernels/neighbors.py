"""Stage 1 -- neighbours: a Verlet list with skin, built from ``wp.HashGrid`` (or, for scenes of at
most ``ALL_PAIRS_MAX`` particles, by testing all pairs: one launch and no sort, which a conditional
CUDA graph node accepts).

Every free particle ``i`` keeps the indices of the particles ``j`` with
``|x_j - x_i| < r_i + r_j + skin`` in fixed-capacity slots (fixed--fixed pairs
are never listed: they exert nothing on each other).  The list is rebuilt only
when some particle has moved more than ``skin / 2`` since the last build
(Verlet 1967): then no pair can have closed the skin in between.  The check is
done on the device (:func:`flag_rebuild` inside the integrator writes the flag)
and the rebuild runs under ``wp.capture_if``, so the step stays graph-capturable.  On CUDA the
hash-grid build (a radix sort with its own scratch memory) is refused inside a conditional graph node,
so large scenes rebuild there every step; small ones take the all-pairs build, under ``capture_if``
on every device.
"""

import warp as wp

#: Simulation(neighbor_search="auto") builds the list from all pairs up to this many particles
ALL_PAIRS_MAX = 2048


@wp.func
def list_partner(i: int, j: int, count: int, capacity: int, neighbor_list_out: wp.array(dtype=int)):
    """Put ``j`` in slot ``count`` of particle ``i``'s list (when there is room); the new count."""
    if count < capacity:
        neighbor_list_out[i * capacity + count] = j
    return count + 1


@wp.func
def close_list(
    i: int, count: int, capacity: int, neighbor_count_out: wp.array(dtype=int), overflow_out: wp.array(dtype=int)
):
    """Store particle ``i``'s count; report a list longer than ``capacity`` (the host grows it)."""
    if count > capacity:
        wp.atomic_max(overflow_out, 0, count)
    neighbor_count_out[i] = wp.min(count, capacity)


@wp.kernel
def build_neighbor_list(
    # Model:
    grid: wp.uint64,
    all_pairs: int,
    particle_count: int,
    particle_radius: wp.array(dtype=float),
    particle_fixed: wp.array(dtype=int),
    radius_max: float,
    skin: float,
    capacity: int,
    # State in:
    particle_x: wp.array(dtype=wp.vec3),
    # Out:
    neighbor_count_out: wp.array(dtype=int),
    neighbor_list_out: wp.array(dtype=int),
    particle_x_ref_out: wp.array(dtype=wp.vec3),
    rebuild_flag_out: wp.array(dtype=int),
    overflow_out: wp.array(dtype=int),
):
    """Particle i's partners j with |x_j - x_i| < r_i + r_j + skin: candidates from the hash grid
    (built beforehand), or with ``all_pairs`` every particle in increasing index."""
    i = wp.tid()
    x_i = particle_x[i]
    particle_x_ref_out[i] = x_i
    if i == 0:
        rebuild_flag_out[0] = 0
    count = int(0)
    if particle_fixed[i] == 0:
        r_i = particle_radius[i] + skin
        if all_pairs != 0:
            for j in range(particle_count):
                if j != i and wp.length(particle_x[j] - x_i) < r_i + particle_radius[j]:
                    count = list_partner(i, j, count, capacity, neighbor_list_out)
        else:
            # the hash grid holds float32 points (a no-op cast in the float32 build); its cells only
            # propose candidates, the test below is in the build's precision
            query = wp.hash_grid_query(grid, wp.vec3f(x_i), wp.float32(r_i + radius_max))
            j = int(0)
            while wp.hash_grid_query_next(query, j):
                if j != i and wp.length(particle_x[j] - x_i) < r_i + particle_radius[j]:
                    count = list_partner(i, j, count, capacity, neighbor_list_out)
    close_list(i, count, capacity, neighbor_count_out, overflow_out)


@wp.kernel
def points_to_float32(particle_x: wp.array(dtype=wp.vec3), points_out: wp.array(dtype=wp.vec3f)):
    """The hash grid's float32 copy of the positions (float64 build only)."""
    i = wp.tid()
    points_out[i] = wp.vec3f(particle_x[i])


@wp.func
def flag_rebuild(
    x_new: wp.vec3,
    x_ref: wp.vec3,
    half_skin: float,
    rebuild_flag: wp.array(dtype=int),
):
    """Raise the rebuild flag when a particle has moved more than skin/2 since the last build."""
    if wp.length(x_new - x_ref) > half_skin:
        rebuild_flag[0] = 1


def build_neighbors(model, state, neighbors, overflow):
    """Rebuild the Verlet list (from all pairs, or the hash grid and then the list: ``neighbors.all_pairs``)."""
    if not neighbors.all_pairs:
        points = state.particle_x
        if points.dtype != wp.vec3f:  # the float64 build: wp.HashGrid takes float32 points
            wp.launch(
                points_to_float32,
                dim=points.shape[0],
                inputs=[points],
                outputs=[neighbors.grid_points],
                device=model.device,
            )
            points = neighbors.grid_points
        neighbors.grid.build(points, neighbors.cell_size)
    wp.launch(
        build_neighbor_list,
        dim=model.particle_count,
        inputs=[
            neighbors.grid.id,
            int(neighbors.all_pairs),
            model.particle_count,
            model.particle_radius,
            model.particle_fixed,
            model.radius_max,
            neighbors.skin,
            neighbors.capacity,
            state.particle_x,
        ],
        outputs=[neighbors.count, neighbors.indices, neighbors.x_ref, neighbors.rebuild_flag, overflow],
        device=model.device,
    )


def update_neighbors(model, state, neighbors, overflow):
    """Rebuild the neighbour list on the device when the displacement check asked for it.

    On CUDA a hash-grid build is not allowed inside a conditional graph node, so there a large
    scene's list is rebuilt every step; elsewhere only on demand.
    """
    if wp.get_device(model.device).is_cuda and not neighbors.all_pairs:
        build_neighbors(model, state, neighbors, overflow)
        return
    wp.capture_if(
        neighbors.rebuild_flag,
        on_true=lambda: build_neighbors(model, state, neighbors, overflow),
    )
