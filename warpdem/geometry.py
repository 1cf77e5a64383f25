"""Scene geometry helpers: containers built of fixed particles, loose initial arrays, slabs."""

from __future__ import annotations

import numpy as np

from .errors import ConfigError, check_positive


def container_particles(
    inner_min: tuple[float, float, float],
    inner_max: tuple[float, float, float],
    wall_radius: float,
    slab: bool,
) -> np.ndarray:
    """Centres [m] of the fixed particles of an open-top container.

    The inner region is ``inner_min .. inner_max``: the floor's particle tops touch
    ``inner_min[2]``, the side walls' inner surfaces touch ``inner_min``/``inner_max``
    in x (and in y unless ``slab``), and the walls reach up to ``inner_max[2]``.
    Particles of radius ``wall_radius`` are spaced by one diameter.  With ``slab``
    the container is one particle layer at y = (inner_min[1] + inner_max[1]) / 2
    (front and back are closed by flat walls instead).
    """
    r = check_positive("wall_radius", wall_radius, "m")
    lo, hi = np.asarray(inner_min, float), np.asarray(inner_max, float)
    if np.any(hi <= lo):
        raise ConfigError(f"container inner_max {hi.tolist()} must exceed inner_min {lo.tolist()} on every axis")
    d = 2.0 * r

    def line(a: float, b: float) -> np.ndarray:
        """Centres from a to b inclusive, spaced by about one diameter."""
        count = max(1, round((b - a) / d)) + 1
        return np.linspace(a, b, count)

    xs = line(lo[0] - r, hi[0] + r)
    zs = line(lo[2] + r, hi[2] - r)
    z_floor = lo[2] - r
    pts = []
    if slab:
        yc = 0.5 * (lo[1] + hi[1])
        pts += [(x, yc, z_floor) for x in xs]
        for x_wall in (lo[0] - r, hi[0] + r):
            pts += [(x_wall, yc, z) for z in zs]
    else:
        ys = line(lo[1] - r, hi[1] + r)
        pts += [(x, y, z_floor) for x in xs for y in ys]
        for x_wall in (lo[0] - r, hi[0] + r):
            pts += [(x_wall, y, z) for y in ys for z in zs]
        for y_wall in (lo[1] - r, hi[1] + r):
            pts += [(x, y_wall, z) for x in xs[1:-1] for z in zs]
    return np.asarray(pts, dtype=np.float64)


def loose_array(
    count: int,
    region_min: tuple[float, float, float],
    region_max: tuple[float, float, float],
    radius_max: float,
    rng: np.random.Generator,
    slab: bool,
    spacing_factor: float = 1.25,
) -> np.ndarray:
    """``count`` non-overlapping centres in a jittered lattice filling the region from the bottom up.

    Lattice spacing is ``spacing_factor * 2 radius_max``; each site is jittered by up to a quarter of
    the free gap and kept radius_max inside the region, so no two spheres overlap and none crosses
    the region's faces.  With ``slab`` all centres share y = region centre.
    """
    lo, hi = np.asarray(region_min, float), np.asarray(region_max, float)
    a = spacing_factor * 2.0 * radius_max
    nx = int(np.floor((hi[0] - lo[0] - 2.0 * radius_max) / a)) + 1
    ny = 1 if slab else int(np.floor((hi[1] - lo[1] - 2.0 * radius_max) / a)) + 1
    if nx < 1 or ny < 1:
        raise ConfigError("the release region is narrower than one particle")
    per_layer = nx * ny
    layers = -(-count // per_layer)
    z_top = lo[2] + radius_max + (layers - 1) * a
    if z_top > hi[2] - radius_max + 1e-12:
        raise ConfigError(
            f"particle_count = {count}: {count} particles need {layers} layers up to z = "
            f"{z_top + radius_max:.4g} m, above the release region's top {hi[2]:.4g} m: raise the region or "
            "lower the count"
        )
    x0 = lo[0] + radius_max + 0.5 * (hi[0] - lo[0] - 2.0 * radius_max - (nx - 1) * a)
    y0 = 0.5 * (lo[1] + hi[1]) if slab else lo[1] + radius_max + 0.5 * (hi[1] - lo[1] - 2 * radius_max - (ny - 1) * a)
    sites = [
        (x0 + i * a, y0 + j * a, lo[2] + radius_max + k * a)
        for k in range(layers)
        for j in range(ny)
        for i in range(nx)
    ][:count]
    pts = np.asarray(sites, dtype=np.float64)
    jitter = 0.25 * (a - 2.0 * radius_max)
    pts[:, 0] += rng.uniform(-jitter, jitter, count)
    if not slab:
        pts[:, 1] += rng.uniform(-jitter, jitter, count)
    pts[:, 2] += rng.uniform(-jitter, jitter, count)
    # the lattice keeps radius_max from the region's faces; a jitter towards a face is cut off there
    # (a neighbour can then come at most 2 jitter = half the free gap closer: still no overlap)
    return np.clip(pts, lo + radius_max, hi - radius_max)
