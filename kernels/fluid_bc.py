"""The 3-D MAC grid seen from a kernel: index conventions, boundary ghosts and which faces move.

Staggered (MAC) layout (Harlow & Welch 1965).  Cell ``(i, j, k)`` spans
``[x0 + i dx, x0 + (i+1) dx]`` (likewise in y, z).  Component ``a`` of the
velocity (0: u, 1: v, 2: w) lives on the faces normal to axis ``a``; its array
has ``n_a + 1`` entries along ``a`` (face index ``f``, at ``x0 + f dx``) and
``n_b`` along the other axes (cell index).  Pressure and porosity live at cell
centres (``n_x, n_y, n_z``).  The six domain faces are numbered
``2 a + side`` (side 0 the low face, 1 the high face).

Out-of-range indices are *ghosts*, resolved by :func:`ghost_face`: a ghost
value is ``scale * value(mirror) + offset`` of an interior face.

* Tangential to the boundary (``b != a``; one cell outside): mirrored about the
  boundary face (``-1 -> 0``, ``-2 -> 1``) and

  - ``BC_VELOCITY`` (no-slip wall, moving lid, inflow): ``2 U_a - u``, so the
    linear interpolation is the wall velocity on the boundary;
  - ``BC_FREE_SLIP`` and ``BC_PRESSURE``: ``u`` (zero normal gradient, no shear);
  - ``BC_PERIODIC``: the wrapped index.

* Normal to the boundary (``b == a``; beyond the boundary face): odd
  reflection about the prescribed boundary value ``2 U_n - u`` for walls and
  velocity boundaries, the boundary face itself (zero gradient) for a pressure
  outlet, and the wrapped index for a periodic pair (face ``n_a`` is a copy of
  face 0).

Pressure ghosts (:func:`cell_ghost`): ``2 p_0 - p`` on a pressure outlet
(so ``p = p_0`` on the boundary face), the wrapped cell for periodic, the
mirrored cell (zero gradient) on walls.

A face velocity is *free* (advanced by the predictor and corrected by HSMAC)
when it is interior, or on a pressure-outlet or periodic boundary; wall and
velocity boundary faces keep their prescribed normal velocity.
"""

import warp as wp

from .stage import stage

BC_VELOCITY = wp.constant(0)
BC_FREE_SLIP = wp.constant(1)
BC_PRESSURE = wp.constant(2)
BC_PERIODIC = wp.constant(3)


vec6i = wp.types.vector(length=6, dtype=int)
vec6 = wp.types.vector(length=6, dtype=float)
mat63 = wp.types.matrix(shape=(6, 3), dtype=float)
mat33i = wp.types.matrix(shape=(3, 3), dtype=int)


@wp.struct
class MacGrid:
    """Static description of the grid and its boundaries (one per solver; plain values, no arrays)."""

    shape: wp.vec3i  # cells (n_x, n_y, n_z)
    spacing: wp.vec3  # (dx, dy, dz) [m]
    inv_spacing: wp.vec3  # (1/dx, 1/dy, 1/dz) [1/m]
    bc_type: vec6i  # BC_* of the domain faces 2 a + side
    bc_velocity: mat63  # row f: prescribed wall velocity [m/s] of face f (BC_VELOCITY)
    bc_pressure: vec6  # outlet pressure p_0 [Pa] of face f (BC_PRESSURE), relative
    face_strides: mat33i  # row c: element strides of component c's face array (n_y' n_z', n_z', 1)
    cell_strides: wp.vec3i  # element strides of the cell arrays (n_y n_z, n_z, 1)
    # 1 for an axis b of one cell between free-slip walls, no velocity boundary moving along b:
    # every u_a (a != b) ghost along b is u_a itself and every q_b is 0, so b adds exactly 0 to the
    # predictor of the other components (the 2-D slab); the boundary path skips it
    inert_axes: wp.vec3i


@wp.func
def unit(axis: int):
    """The index offset one step along ``axis``."""
    e = wp.vec3i(0, 0, 0)
    e[axis] = 1
    return e


@wp.func
def wrap(x: int, n: int):
    """x mod n in [0, n)."""
    r = x % n
    if r < 0:
        r += n
    return r


@wp.func
def cell_mirror(grid: MacGrid, b: int, x: int):
    """(in-range coordinate, domain face 2 b + side, its BC_* kind) of the out-of-range cell coordinate
    ``x`` along ``b``: wrapped on a periodic pair, else mirrored about the boundary face (-1 -> 0,
    -2 -> 1, n -> n - 1)."""
    n = grid.shape[b]
    side = int(0)
    if x >= n:
        side = 1
    face = 2 * b + side
    kind = grid.bc_type[face]
    if kind == BC_PERIODIC:
        return wrap(x, n), face, kind
    mirror = -1 - x
    if side == 1:
        mirror = 2 * n - 1 - x
    return wp.clamp(mirror, 0, n - 1), face, kind


@wp.func
def ghost_face(grid: MacGrid, comp: int, idx: wp.vec3i):
    """Resolve an index of velocity component ``comp`` to (in-range index, scale, offset)."""
    m = wp.vec3i(idx[0], idx[1], idx[2])
    scale = float(1.0)
    offset = float(0.0)
    for b in range(3):
        n = grid.shape[b]
        x = m[b]
        if comp == b:
            if x < 0 or x > n:
                side = int(0)
                xb = int(0)
                if x > n:
                    side = 1
                    xb = n
                face = 2 * b + side
                kind = grid.bc_type[face]
                if kind == BC_PERIODIC:
                    m[b] = wrap(x, n)
                elif kind == BC_PRESSURE:
                    m[b] = xb
                else:
                    # odd reflection about the boundary value: 2 U_n - u(mirror)
                    m[b] = wp.clamp(2 * xb - x, 0, n)
                    offset += scale * 2.0 * grid.bc_velocity[face, b]
                    scale = -scale
        elif x < 0 or x >= n:
            mb, face, kind = cell_mirror(grid, b, x)
            m[b] = mb
            if kind == BC_VELOCITY:
                offset += scale * 2.0 * grid.bc_velocity[face, comp]
                scale = -scale
    return m, scale, offset


@wp.func
def cell_ghost(grid: MacGrid, idx: wp.vec3i):
    """The ghost of cell ``idx`` as (in-range index, scale, offset / outlet_weight): a cell-centred value
    there is ``scale value[index] + outlet_weight offset``, wrapped (periodic), mirrored (walls),
    ``2 outlet_weight p_0 - value`` (pressure outlet)."""
    m = wp.vec3i(idx[0], idx[1], idx[2])
    scale = float(1.0)
    offset = float(0.0)
    for b in range(3):
        x = m[b]
        if x < 0 or x >= grid.shape[b]:
            mb, face, kind = cell_mirror(grid, b, x)
            m[b] = mb
            if kind == BC_PRESSURE:
                offset += scale * 2.0 * grid.bc_pressure[face]
                scale = -scale
    return m, scale, offset


# ---------------------------------------------------------------------- flat arrays, ghost maps (hot kernels)
# The hot kernels (predictor, HSMAC) take 1-D views of the field arrays and flat indices: a 3-D
# access costs three sign tests and three 64-bit multiplications in Warp, a flat one one of
# each, and a stencil neighbour is the centre's flat index plus a stride.  Every point of the
# predictor and HSMAC stencils leaves the index range along one axis at most (the stencil is a
# cross through an in-range face or cell), so its ghost is a function of (component, axis,
# coordinate) alone: :class:`GhostMaps` tabulates it once per grid from :func:`ghost_face` and
# :func:`cell_ghost` themselves, and the boundary path of a kernel reads the mirror coordinate,
# scale and offset from the table (three loads from a few hundred bytes that stay in L1) instead of
# branching (per-point ghost branches cost 156 registers a component on sm_90, the table 40-60).
# The helpers are force-inlined and called with literal component and axis numbers, so every
# branch on ``c``, ``b`` and ``checked`` folds away; ``checked = 0`` (the interior fast path)
# reads the arrays directly.

#: ghost-map coordinates run from -GHOST_REACH to n + GHOST_REACH (the stencils reach two beyond)
GHOST_REACH = wp.constant(2)


@wp.struct
class GhostMaps:
    """Per-grid tables of the one-axis ghosts (:func:`build_ghost_maps`); entry t of coordinate x along
    axis b is at ``(3 c + b) span + x + GHOST_REACH`` (faces of component c) or ``b span + x + GHOST_REACH``
    (cells); in-range coordinates map to themselves with scale 1, offset 0."""

    span: int  # max(n) + 2 GHOST_REACH + 1
    face_coord: wp.array(dtype=int)  # in-range coordinate of the mirror face
    face_scale: wp.array(dtype=float)  # +-1
    face_offset: wp.array(dtype=float)  # 2 U [m/s] of a wall or velocity boundary, else 0
    cell_coord: wp.array(dtype=int)  # in-range coordinate of the mirror cell
    cell_scale: wp.array(dtype=float)  # +-1
    cell_offset: wp.array(dtype=float)  # 2 p_0 [Pa] of a pressure outlet (times outlet_weight), else 0


@stage
def build_ghost_maps(t: int, grid: MacGrid, maps: GhostMaps):
    """Fill ``maps`` from the generic resolvers; launched over 9 span entries (the first 3 span do the cells)."""
    cb = t // maps.span
    x = t - cb * maps.span - GHOST_REACH
    c = cb // 3
    b = cb - 3 * c
    idx = wp.vec3i(0, 0, 0)
    idx[b] = x
    m, scale, offset = ghost_face(grid, c, idx)
    maps.face_coord[t] = m[b]
    maps.face_scale[t] = scale
    maps.face_offset[t] = offset
    if cb < 3:
        idx = wp.vec3i(0, 0, 0)
        idx[cb] = x
        mc, scale_c, offset_c = cell_ghost(grid, idx)
        maps.cell_coord[t] = mc[cb]
        maps.cell_scale[t] = scale_c
        maps.cell_offset[t] = offset_c


@wp.func(inline=True)
def unravel(t: int, ny: int, nz: int):
    """(i, j, k) of row-major linear index ``t`` over (., ny, nz) in 32-bit arithmetic.

    The hot kernels are launched 1-D and unravel here: Warp unravels a 3-D launch index with
    64-bit divisions (software-emulated on a GPU, tens of cycles on a CPU), 20 % of a red--black
    cell update on the CPU.
    """
    k = t % nz
    r = t // nz
    return wp.vec3i(r // ny, r % ny, k)


@wp.func(inline=True)
def face_flat(grid: MacGrid, c: int, idx: wp.vec3i):
    """Flat index of face ``idx`` in the (row-major) array of component ``c``."""
    return idx[0] * grid.face_strides[c, 0] + idx[1] * grid.face_strides[c, 1] + idx[2]


@wp.func(inline=True)
def cell_flat(grid: MacGrid, idx: wp.vec3i):
    """Flat index of cell ``idx`` (row-major)."""
    return idx[0] * grid.cell_strides[0] + idx[1] * grid.cell_strides[1] + idx[2]


@wp.struct
class FaceField:
    """A field on the faces: the flat arrays of its three components (u-, v- and w-faces)."""

    u: wp.array(dtype=float)
    v: wp.array(dtype=float)
    w: wp.array(dtype=float)


@wp.func(inline=True)
def face_load(field: FaceField, c: int, f: int):
    """Entry ``f`` of the (flat) array of component ``c``."""
    if c == 0:
        return field.u[f]
    if c == 1:
        return field.v[f]
    return field.w[f]


@wp.func(inline=True)
def face_store(field_out: FaceField, c: int, f: int, x: float):
    """Entry ``f`` of the (flat) array of component ``c`` = x."""
    if c == 0:
        field_out.u[f] = x
    elif c == 1:
        field_out.v[f] = x
    else:
        field_out.w[f] = x


@wp.func(inline=True)
def face_atomic_add(field_out: FaceField, c: int, f: int, x: float):
    """Entry ``f`` of the (flat) array of component ``c`` += x, atomically."""
    if c == 0:
        wp.atomic_add(field_out.u, f, x)
    elif c == 1:
        wp.atomic_add(field_out.v, f, x)
    else:
        wp.atomic_add(field_out.w, f, x)


@wp.func(inline=True)
def shifted(idx: wp.vec3i, b: int, x: int):
    """``idx`` with coordinate ``b`` replaced by ``x``."""
    m = wp.vec3i(idx[0], idx[1], idx[2])
    m[b] = x
    return m


@wp.func(inline=True)
def face_at(
    grid: MacGrid, maps: GhostMaps, vel: FaceField, c: int, idx: wp.vec3i, flat: int, b: int, x: int, checked: int
):
    """Interstitial velocity [m/s] of component ``c`` at ``idx`` (flat index ``flat``) moved to ``x``
    along ``b``; ``checked``: the ghost resolved from the map, ``scale u[mirror] + offset``."""
    stride = grid.face_strides[c, b]
    if checked == 0:
        return face_load(vel, c, flat + (x - idx[b]) * stride)
    t = (3 * c + b) * maps.span + x + GHOST_REACH
    value = face_load(vel, c, flat + (maps.face_coord[t] - idx[b]) * stride)
    return maps.face_scale[t] * value + maps.face_offset[t]


@wp.func(inline=True)
def face_state_at(
    grid: MacGrid,
    maps: GhostMaps,
    vel: FaceField,
    eps: FaceField,
    c: int,
    idx: wp.vec3i,
    flat: int,
    b: int,
    x: int,
    checked: int,
):
    """(u, q = eps u) of component ``c`` at ``idx`` (flat ``flat``) moved to ``x`` along ``b``
    (the ghost porosity mirrored)."""
    stride = grid.face_strides[c, b]
    if checked == 0:
        f = flat + (x - idx[b]) * stride
        value = face_load(vel, c, f)
        return value, face_load(eps, c, f) * value
    t = (3 * c + b) * maps.span + x + GHOST_REACH
    f = flat + (maps.face_coord[t] - idx[b]) * stride
    value = maps.face_scale[t] * face_load(vel, c, f) + maps.face_offset[t]
    return value, face_load(eps, c, f) * value


@wp.func(inline=True)
def cell_at(
    grid: MacGrid,
    maps: GhostMaps,
    field: wp.array(dtype=float),
    idx: wp.vec3i,
    flat: int,
    b: int,
    x: int,
    outlet_weight: float,
    checked: int,
):
    """The (flat) cell-centred ``field`` at cell ``idx`` (flat index ``flat``, perhaps out of
    range along ``b``) moved to ``x`` along ``b``; the other coordinates in range."""
    stride = grid.cell_strides[b]
    if checked == 0:
        return field[flat + (x - idx[b]) * stride]
    t = b * maps.span + x + GHOST_REACH
    value = field[flat + (maps.cell_coord[t] - idx[b]) * stride]
    return maps.cell_scale[t] * value + outlet_weight * maps.cell_offset[t]


@wp.func(inline=True)
def boundary_kind(grid: MacGrid, b: int, high: bool):
    """BC_* of domain face 2 b + high (constant indices only: no dynamic indexing of the grid struct)."""
    if high:
        return grid.bc_type[2 * b + 1]
    return grid.bc_type[2 * b]


@wp.func(inline=True)
def face_free_at(grid: MacGrid, c: int, f: int):
    """True where the face at coordinate ``f`` along ``c`` (component ``c``) is advanced by the fluid: interior,
    pressure outlet or periodic (not held at a prescribed velocity)."""
    n = grid.shape[c]
    if f > 0 and f < n:
        return True
    kind = boundary_kind(grid, c, f == n)
    return kind == BC_PRESSURE or kind == BC_PERIODIC


@wp.func(inline=True)
def face_weight_at(grid: MacGrid, c: int, f: int):
    """How strongly the pressure of an adjacent cell moves the face at coordinate ``f`` along ``c``: 0, 1 or 2.

    0: prescribed face (or a periodic axis of one cell, where both sides are the same cell); 1: interior
    or periodic face; 2: pressure-outlet face, whose far side is the ghost 2 p_0 - p, half a cell away.
    """
    n = grid.shape[c]
    if f > 0 and f < n:
        return 1.0
    kind = boundary_kind(grid, c, f == n)
    if kind == BC_PRESSURE:
        return 2.0
    if kind == BC_PERIODIC and n > 1:
        return 1.0
    return 0.0
