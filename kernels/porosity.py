"""Stage 5 -- porosity: solid volume of every fluid cell from sphere--cell overlaps.

Each sphere's volume is split over the cells by a *separable* overlap: the fraction
of a sphere of radius R centred at c lying in the slab a_lo < x < a_hi is exactly

    Phi(t_hi) - Phi(t_lo),   Phi(t) = (2 + 3t - t^3) / 4,   t = clamp((a - c)/R, -1, 1)

(the spherical-cap volume pi h^2 (3R - h)/3 divided by 4/3 pi R^3), and the volume
given to a cell is V_p times the product of the three axes' fractions.  Properties:

* conservative: the fractions of each axis sum to one, so the cells' shares add up to
  V_p exactly.  For a sphere centred inside the grid, what lies beyond a non-periodic face is
  given to the boundary cell (a bead pressed against a wall that is the grid's face keeps its
  whole volume in the domain, so the volume sources of a closed domain sum to zero); a sphere
  centred outside counts only its part inside (a piston entering through a face); on a periodic
  axis the part beyond wraps round;
* smooth: Phi is C^1 in the particle position, so a particle crossing a face changes
  porosity continuously with a continuous rate -- no jump for K_w to turn into spikes;
* exact whenever the sphere is cut by the faces of one axis only (a particle crossing a
  face of a cell in a slab of one cell in y, for instance); where it straddles an edge
  or corner the share is approximate -- tests/test_porosity.py measures the error
  against numerical quadrature of the true sphere--box intersection.

Fixed particles without a prescribed velocity never move (unless the table moves them): their
volume is added once into a static base (SELECT_STATIC) and each fluid step starts from a copy
of it, adding only the other particles (SELECT_MOVING).

The solid volume is accumulated in float64 (``atomic_add`` from each particle onto the
at most (span)^3 cells it touches), each sphere taken at its centre plus the compensated
remainder of the float32 position (so a creeping bead's porosity rate is smooth, not a step
of an ulp every few dozen steps), so a packing at rest gives bit-identical volumes on
the CPU and changes below 1e-16 relative on CUDA (atomic ordering): with K_w = 2.04e9
Pa the porosity noise is far below a pascal.
"""

import warp as wp

from .fluid_bc import wrap
from .stage import stage

SELECT_ALL = wp.constant(0)  # every particle
SELECT_STATIC = wp.constant(1)  # fixed particles with no prescribed velocity (their volume never changes)
SELECT_MOVING = wp.constant(2)  # all the others


@wp.func
def cap_fraction(a: wp.float64, c: wp.float64, inv_r: wp.float64):
    """Fraction of a sphere (centre c, radius 1 / inv_r) on the side x < a of a plane: (2 + 3t - t^3)/4."""
    t = wp.clamp((a - c) * inv_r, wp.float64(-1.0), wp.float64(1.0))
    return (wp.float64(2.0) + wp.float64(3.0) * t - t * t * t) * wp.float64(0.25)


@wp.func
def axis_fraction(
    i: int, n: int, periodic: int, origin: wp.float64, h: wp.float64, c: wp.float64, r: wp.float64, inv_r: wp.float64
):
    """Fraction of the sphere (centre c, radius r) in slab i of an axis.  On a non-periodic axis, for a
    sphere whose centre is inside the grid, the first and last slabs extend to infinity: what pokes
    through a wall on the grid's face stays in the boundary cell.  A sphere centred outside (a
    piston entering through a face) counts only its part inside."""
    a_lo = origin + wp.float64(i) * h
    a_hi = a_lo + h
    top = origin + wp.float64(n) * h
    if periodic == 0 and c >= origin and c <= top:
        if i == 0:
            a_lo = c - wp.float64(2.0) * r
        if i == n - 1:
            a_hi = c + wp.float64(2.0) * r
    return cap_fraction(a_hi, c, inv_r) - cap_fraction(a_lo, c, inv_r)


@wp.func
def axis_range(n: int, periodic: int, origin: wp.float64, inv_h: wp.float64, c: wp.float64, r: wp.float64):
    """First and last slab (of width 1 / inv_h) the sphere touches (clamped to the grid unless the axis is periodic)."""
    lo = int(wp.floor((c - r - origin) * inv_h))
    hi = int(wp.floor((c + r - origin) * inv_h))
    if periodic == 0:
        lo = wp.max(lo, 0)
        hi = wp.min(hi, n - 1)
    return wp.vec2i(lo, hi)


@stage
def accumulate_solid_volume(
    p: int,  # particle
    # Model:
    grid_origin: wp.vec3d,
    grid_spacing: wp.vec3d,
    grid_inv_spacing: wp.vec3d,
    grid_shape: wp.vec3i,
    grid_periodic: wp.vec3i,
    particle_radius: wp.array(dtype=float),
    particle_fixed: wp.array(dtype=int),
    particle_prescribed_velocity: wp.array(dtype=wp.vec3),
    weighted: int,
    select: int,
    shifted: int,
    # State in:
    particle_x: wp.array(dtype=wp.vec3),
    particle_x_residual: wp.array(dtype=wp.vec3),
    particle_weight: wp.array(dtype=float),
    shift: wp.array(dtype=wp.vec3d),
    # Out (accumulated; zero it first):
    cell_solid_out: wp.array3d(dtype=wp.float64),
):
    if select != SELECT_ALL:
        static = int(0)
        if particle_fixed[p] != 0:
            if wp.length_sq(particle_prescribed_velocity[p]) == 0.0:
                static = 1
        if (select == SELECT_STATIC) != (static == 1):
            return
    r = wp.float64(particle_radius[p])
    # the centre with its compensated remainder (kernels/integrate.py), in float64: the float32
    # coordinate alone moves in steps of an ulp (1.9e-9 m at 20 mm), and each step of a bead on a
    # cell face changes the cell's porosity by ~3e-8 at once, a source of ~3e-2 1/s at dt = 1e-6 s
    # where the bead's true rate is 1e-5 1/s -- noise the gate would sort into pressure
    xf = particle_x[p]
    xr = particle_x_residual[p]
    x = wp.vec3d(wp.float64(xf[0]), wp.float64(xf[1]), wp.float64(xf[2])) + wp.vec3d(
        wp.float64(xr[0]), wp.float64(xr[1]), wp.float64(xr[2])
    )
    if shifted != 0:
        x = x - shift[0]
    volume = wp.float64(4.0) * wp.float64(wp.pi) / wp.float64(3.0) * r * r * r
    if weighted != 0:
        volume = volume * wp.float64(particle_weight[p])
    nx, ny, nz = grid_shape[0], grid_shape[1], grid_shape[2]
    px, py, pz = grid_periodic[0], grid_periodic[1], grid_periodic[2]
    inv_r = wp.float64(1.0) / r
    rx = axis_range(nx, px, grid_origin[0], grid_inv_spacing[0], x[0], r)
    ry = axis_range(ny, py, grid_origin[1], grid_inv_spacing[1], x[1], r)
    rz = axis_range(nz, pz, grid_origin[2], grid_inv_spacing[2], x[2], r)
    for i in range(rx[0], rx[1] + 1):
        fx = axis_fraction(i, nx, px, grid_origin[0], grid_spacing[0], x[0], r, inv_r)
        for j in range(ry[0], ry[1] + 1):
            fy = axis_fraction(j, ny, py, grid_origin[1], grid_spacing[1], x[1], r, inv_r)
            for k in range(rz[0], rz[1] + 1):
                fz = axis_fraction(k, nz, pz, grid_origin[2], grid_spacing[2], x[2], r, inv_r)
                share = volume * fx * fy * fz
                if share != wp.float64(0.0):
                    wp.atomic_add(cell_solid_out, wrap(i, nx), wrap(j, ny), wrap(k, nz), share)
