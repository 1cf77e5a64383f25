"""Excess pore water pressure: the contact-force gate and the seed paper's generation rule.

The seed paper (Kikumoto, Takahara & Yamagami) generates excess pore water pressure per fluid
cell from the cell's porosity change times the bulk modulus of water K_w, only in cells whose
skeleton is being loaded: those where the sum of the contact normal forces rose since the last
fluid step (the gate G).  docs/model.md, "Excess pore pressure", derives the three readings built
on these two pieces (``warpdem.pore_pressure``):

* ``paper``: p_ex is a field of its own, ``p_ex = -K_w G d(eps)`` with d(eps) the porosity change
  over the last fluid interval (:func:`generate_excess_pressure`).  The fluid is incompressible and
  carries the whole -d(eps)/dt in its continuity; the particles feel -V_p grad(p + p_ex).  The
  field lives one fluid interval, each fluid step replacing it (a pressure added to an incompressible
  solver is taken back by its next projection: docs/model.md says why).
* ``conservative``: no field of its own; storage 1/K_w and the ungated -d(eps)/dt in the
  continuity (kernels/hsmac.py), p_ex is the fluid's relative pressure.
* ``gated_storage``: the same storage with the gated source (the gate in a mass balance).

The gate itself (:func:`contact_gate`) is evaluated in the porosity stage (kernels/coupling.py,
``porosity_from_solid``), where the cell's contact-force sums of this and the last fluid step meet.
"""

import warp as wp

from .stage import stage


@wp.func
def contact_gate(force: wp.float64, force_prev: wp.float64):
    """G = 1 where the cell's sum of contact normal forces [N] rose since the last fluid step, else 0
    (the seed paper's condition for generating excess pore pressure: the skeleton is being loaded)."""
    if force > force_prev:
        return int(1)
    return int(0)


@stage(indices=3)
def generate_excess_pressure(
    i: int,  # cell (i, j, k)
    j: int,
    k: int,
    # Model:
    bulk_modulus: wp.float64,
    # State in:
    cell_gate: wp.array3d(dtype=int),
    cell_delta_porosity: wp.array3d(dtype=wp.float64),
    # Out:
    cell_p_ex_out: wp.array3d(dtype=float),
):
    """The paper's p_ex of the interval: p_ex = -K_w G d(eps) [Pa] (compaction, d(eps) < 0, gives p_ex > 0)."""
    cell_p_ex_out[i, j, k] = float(-bulk_modulus * wp.float64(cell_gate[i, j, k]) * cell_delta_porosity[i, j, k])
