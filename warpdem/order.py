"""The particles' memory order: a :class:`~warpdem.simulation.Simulation` may sort its per-particle arrays by
grid cell (Morton order of the hash cells) for memory locality; ids seen by the user never change.

:class:`MemoryOrder` keeps ``order[k]``, the scene id of the particle stored at position k of every
per-particle device array, and translates host copies back to the scene's order.  :func:`reorder` and
:func:`permute` move a simulation's Model and State (host work, between steps).
"""

from __future__ import annotations

import numpy as np

from . import ops


class MemoryOrder:
    """``order`` (N,) int: scene id at each memory position; ``last_reorder``: the step count of the last
    reordering."""

    def __init__(self, count: int) -> None:
        self.order = np.arange(count)
        self.last_reorder = 0

    @property
    def identity(self) -> bool:
        return bool(np.array_equal(self.order, np.arange(len(self.order))))

    def to_ids(self, a: np.ndarray) -> np.ndarray:
        """A per-particle host array in the scene's order (from the device's memory order)."""
        out = np.empty_like(a)
        out[self.order] = a
        return out

    def history_to_ids(self, count, partner, xi, capacity: int):
        """Contact history (count, partner, xi) in the scene's order, partner ids renumbered."""
        n = len(self.order)
        partner = renumber(partner.reshape(n, capacity), self.order)
        rows = np.empty(n, np.int64)
        rows[self.order] = np.arange(n)
        return count[rows], partner[rows].reshape(-1), xi.reshape(n, capacity, 3)[rows].reshape(-1, 3)


def renumber(partner: np.ndarray, mapping: np.ndarray) -> np.ndarray:
    """Contact partner ids through ``mapping``: other particles only (planes are n + k, free slots -1)."""
    n = len(mapping)
    particle = (partner >= 0) & (partner < n)
    return np.where(particle, mapping[np.clip(partner, 0, n - 1)], partner).astype(np.int32)


def morton_order(x: np.ndarray, cell_size: float) -> np.ndarray:
    """The permutation that sorts positions ``x`` (N, 3) by the Morton code of their hash cell (edge
    ``cell_size``; stable)."""
    n = x.shape[0]
    cell = np.floor((x - x.min(axis=0)) / cell_size).astype(np.int64)
    cell = np.minimum(cell, (1 << 21) - 1)
    key = np.zeros(n, np.int64)
    for bit in range(21):  # interleave the bits of the three cell coordinates
        for axis in range(3):
            key |= ((cell[:, axis] >> bit) & 1) << (3 * bit + axis)
    return np.argsort(key, kind="stable")


def reorder(sim) -> None:
    """Sort ``sim``'s particle arrays by the Morton code of their hash cell (host, between steps).

    Particles near each other in space then sit near each other in memory, so the contact gather reads its
    partners from the same cache lines.  Contact history moves with its particles and its partner ids are
    renumbered; the neighbour list is rebuilt.
    """
    sim.memory.last_reorder = sim.step_count
    if sim.model.particle_count < 2:
        return
    order = morton_order(sim.state_data.particle_x.numpy().astype(np.float64), sim.neighbors.cell_size)
    if not np.array_equal(order, np.arange(len(order))):
        permute(sim, order)


def permute(sim, order: np.ndarray) -> None:
    """Move every per-particle array of ``sim`` so that position k holds what position order[k] held: the
    Model's in a new Model (:meth:`~warpdem.model.Model.permuted`), the State's in place (those declared
    per particle, and the contact history, whose partner ids are renumbered)."""
    s, n = sim.state_data, sim.model.particle_count
    new_position = np.empty(n, np.int64)
    new_position[order] = np.arange(n)
    sim.model = sim.model.permuted(order)
    for a in s.per_particle_arrays():  # (declared per_particle: warpdem/model.py)
        a.assign(a.numpy()[order])
    cap = sim.contacts.capacity
    for b in sim.contacts.buffers:
        b.count.assign(b.count.numpy()[order])
        b.partner.assign(renumber(b.partner.numpy().reshape(n, cap)[order], new_position).reshape(-1))
        b.xi.assign(b.xi.numpy().reshape(n, cap, 3)[order].reshape(-1, 3))
    sim.memory.order = sim.memory.order[order]
    ops.fill(sim.neighbors.rebuild_flag, 1)
    sim.layout_changed()  # a new Model: the programs are made again
    sim.snapshots.last = None  # a snapshot holds the old memory order: no rewind across a reorder


__all__ = ["MemoryOrder", "morton_order", "permute", "renumber", "reorder"]
