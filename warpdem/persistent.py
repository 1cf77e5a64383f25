"""Many steps in one kernel launch, for tiny scenes: the persistent step kernel.

Why.  The seed's case is 10^6 steps of 81 particles on 25 cells.  Each step is ~20 kernel launches
(and a conditional and a loop node); in a captured CUDA graph every node still costs 2-4 us of
launch latency and ramp-up, so the step costs ~90 us on an H200 however little work it holds
(``docs/notes/step.md``).  Here one thread block runs the same launches one after another,
for a whole stretch of steps, with a barrier (:func:`warpdem.kernels.block.block_sync`) where a
launch boundary was.  No launch, no host round-trip, no graph node inside the stretch.

How -- the physics stays written once.  Nothing here knows what a step does:

1. *The program.*  ``Simulation.program`` gives one period of steps as data (:mod:`warpdem.ops`:
   each launch, copy, zero and fill with its arguments, both branches of a conditional and the body
   of a device-side loop).
2. *Stages.*  Every kernel is a stage (:mod:`warpdem.kernels.stage`): a ``wp.func`` of the thread
   index, which its kernel calls with ``wp.tid()``.  The program's launches name the functions to call.
3. *One kernel.*  A generated kernel (``<cache>/persistent/``) walks the recorded operations: a launch
   of dimension n becomes ``for x in range(lane, n, block_dim)`` around a call of the stage, then a
   barrier; a conditional reads its flag, waits, and branches (every lane takes the same branch); a
   ``capture_while`` becomes a ``while`` on its flag.  Arguments are not baked into the source:
   array pointers and shapes, scalars and launch dimensions sit in three device tables (a struct of
   arrays and plain scalars, such as a FaceField, is built from its fields' entries; one with vector
   or matrix fields, such as MacGrid, is read from a per-world array of its values), so the kernel
   compiles once per step *structure* (and, on CUDA, block size: ``__launch_bounds__``; cached by
   Warp), not per scene.  Steps of one period with the same structure (e.g. the two parities of the
   contact-history buffers) share their code and differ by table offsets.

Order of work on the CPU: without ``wp.config.enable_cpu_blocks`` a block has one lane and the
kernel runs every launch's indices in order, exactly as the captured graph does, so the two are
bit-identical.  With CPU blocks (fibers run in lane order) and ``block_dim`` >= every launch's
size, index i is lane i and the order is again the serial one.  On CUDA, atomics then accumulate
in another order, as they do across launches anyway.
"""

from __future__ import annotations

import logging

import numpy as np
import warp as wp

from .codegen import Generator, StepWriter, check_stages, import_generated, kernels_of
from .errors import ConfigError, check_int_range
from .ops import Copy, Fill, If, Launch, UnsupportedStep, While, Zero, record

log = logging.getLogger("warpdem")

__all__ = [
    "PERSISTENT_CPU_MIN_STEPS",
    "STEP_KERNELS",
    "PersistentSteps",
    "UnsupportedStep",
    "batched_steps",
    "check_step_kernel",
    "choose_step_kernel",
    "launch_stretch",
    "record",
]

#: Simulation(step_kernel=...): how a stretch of steps is launched
STEP_KERNELS = ("auto", "graph", "persistent")


def check_step_kernel(step_kernel: str, block_dim: int) -> int:
    """Checks ``step_kernel`` (one of :data:`STEP_KERNELS`) and ``block_dim`` (1..1024 threads of one block);
    returns ``block_dim``.  Scenes call it before their deposition, not after."""
    if step_kernel not in STEP_KERNELS:
        raise ConfigError(f"step_kernel = {step_kernel!r} must be one of {STEP_KERNELS}")
    return check_int_range("block_dim", block_dim, 1, 1024, "threads of one block")


#: Simulation(run_steps=...): from this many steps on, step_kernel="auto" takes the persistent kernel on the
#: CPU (its one compile, ~10 s when Warp's kernel cache is cold, is then repaid: the seed case's 10^6 steps
#: took 40.6 s of shaking against 53.6 s with captured graphs, the 3-D case 333 against 439 us per step)
PERSISTENT_CPU_MIN_STEPS = 100_000


def choose_step_kernel(requested: str, device, particles: int, cells: int, block_dim: int, run_steps: int) -> str:
    """What ``Simulation(step_kernel="auto")`` runs: on CUDA "persistent" when every particle and every fluid
    cell has a thread of the block, else "graph"; on the CPU, where one lane runs every index in order
    whatever the size, "persistent" for runs of PERSISTENT_CPU_MIN_STEPS steps or more.  Another
    ``requested`` kernel is kept."""
    if requested != "auto":
        return requested
    if wp.get_device(device).is_cuda:
        return "persistent" if particles <= block_dim and cells <= block_dim else "graph"
    return "persistent" if run_steps >= PERSISTENT_CPU_MIN_STEPS else "graph"


def launch_stretch(sim, plans: dict, phase: int, count: int) -> bool:
    """``count`` steps of ``sim`` from phase ``phase`` as one launch of its persistent kernel (made once, kept
    in ``plans``); False, with nothing run, when the step cannot be replayed by one block and ``sim`` asked
    for "auto" (it then takes captured graphs)."""
    try:
        plan = plans.get("persistent")
        if plan is None:
            plan = plans["persistent"] = PersistentSteps(sim.program, sim.step_period, sim.device, sim.block_dim)
        plan.launch(phase, count)  # refused before it runs if the block is too large
    except UnsupportedStep as exc:
        if sim.requested_step_kernel != "auto":
            raise
        log.warning("persistent step kernel not possible (%s): using captured graphs", exc)
        return False
    return True


class _BlockWriter(StepWriter):
    """One step's code for the persistent kernel: every operation a loop of the block's lanes over its
    indices, then a barrier; conditionals and loops in place, on flags every lane has read."""

    # ---- operations
    def ops(self, depth: int, ops: list) -> None:
        """Conditionals and loops in place; every other operation between two barriers."""
        for op in ops:
            if isinstance(op, (Launch, Zero, Fill, Copy)):
                self.operation(depth, op)
            else:
                getattr(self, "op_" + type(op).__name__.lstrip("_").lower())(depth, op)

    def operation(self, depth: int, op) -> None:
        """One launch, zero_, fill_ or copy: lane x does indices x, x + block_dim, ...; then a barrier."""
        label, count, body = getattr(self, "part_" + type(op).__name__.lstrip("_").lower())(depth, op)
        u = self.fresh()
        self.emit(depth, f"for _x@@_{u} in range(_lane, {count}, _bd):")
        body(depth + 1, f"_x@@_{u}")
        self.barrier(depth, label)

    def barrier(self, depth: int, label: str) -> None:
        self.emit(depth, "block_sync()")
        if self.gen.profile:  # lane 0 stamps the cycle counter once every lane has finished the operation
            self.emit(depth, "if _lane == 0:")
            self.emit(depth + 1, f"_prof[_r * _nsite + @S{len(self.sites)}@] = block_clock()")
            self.sites.append(label)

    def op_if(self, depth: int, op: If) -> None:
        self.emit(depth, "# wp.capture_if")
        a, c = self.flag(depth, op.condition)
        self.emit(depth, f"{c} = {a}[0]")
        self.barrier(depth, "capture_if flag")  # every lane has read the flag before any lane may change it
        self.emit(depth, f"if {c} != 0:")
        self.emit(depth + 1, "pass")
        self.ops(depth + 1, op.on_true)
        if op.on_false:
            self.emit(depth, "else:")
            self.emit(depth + 1, "pass")
            self.ops(depth + 1, op.on_false)

    def op_while(self, depth: int, op: While) -> None:
        self.emit(depth, "# wp.capture_while")
        a, c = self.flag(depth, op.condition)
        self.emit(depth, f"{c} = {a}[0]")
        self.barrier(depth, "capture_while flag")
        self.emit(depth, f"while {c} != 0:")
        self.ops(depth + 1, op.body)
        self.emit(depth + 1, f"{c} = {a}[0]")
        self.barrier(depth + 1, "capture_while flag")


class _WorldPlan:
    """One world's period of steps, written out: the kernel's step bodies (the same text for every world
    of one step structure) and the world's own tables and struct arguments."""

    def __init__(self, steps: list[list], gen: Generator, period: int) -> None:
        variants: dict[str, int] = {}
        header: list[int] = []
        bodies: list[str] = []
        for ops in steps:
            w = _BlockWriter(gen)
            w.ops(3, ops)
            code = "\n".join(w.lines)
            if code not in variants:  # local names get the variant's number: one flat scope in Warp
                variants[code] = len(variants)
                body = code.replace("@@", str(variants[code]))
                for k in range(len(w.sites)):  # clock sites numbered across the variants
                    body = body.replace(f"@S{k}@", str(len(gen.sites) + k))
                gen.sites += w.sites
                bodies.append(f"        if _v == {variants[code]}:\n" + body)
            header += [variants[code], len(gen.P), len(gen.I) + 4 * period, len(gen.F)]
            gen.P += w.P
            gen.I += w.I
            gen.F += w.F
        self.gen = gen
        self.operations = sum(len(s) for s in steps)
        self.variants = len(variants)
        self.bodies = bodies
        self.P, self.I, self.F = gen.P or [0], header + gen.I, gen.F or [0.0]
        #: what makes two worlds share the kernel: the step bodies and every name they use
        self.structure = (
            tuple(bodies),
            *gen.names(),
            len(self.P),
            len(self.I),
            len(self.F),
        )


def _plan_worlds(worlds, period, profile, struct_at_use=False) -> list:
    """A :class:`_WorldPlan` per world (``program(first, count)`` callables)."""
    recorded = [record(f, period) for f in worlds]
    kernels: dict = {}
    for steps in recorded:
        kernels_of([op for s in steps for op in s], kernels)
    check_stages(kernels)
    return [_WorldPlan(steps, Generator(profile, struct_at_use), period) for steps in recorded]


def batched_steps(worlds, period: int, device, block_dim: int) -> list[tuple[list[int], PersistentSteps]]:
    """The worlds (``program(first, count)`` callables) as one :class:`PersistentSteps` per step structure:
    [(indices of its worlds, in order), kernel], the structures in the order of their first world."""
    cuda = wp.get_device(device).is_cuda
    plans = _plan_worlds(worlds, int(period), False, cuda)
    groups: dict = {}
    for w, plan in enumerate(plans):
        groups.setdefault(plan.structure, []).append(w)
    return [
        (
            members,
            PersistentSteps(
                [worlds[w] for w in members], period, device, block_dim, _plans=[plans[w] for w in members]
            ),
        )
        for members in groups.values()
    ]


class PersistentSteps:
    """One period of a simulation's steps as one generated kernel, run by one block -- or of several
    simulations' steps (worlds), one block per world, in one launch.

    ``program(first, count)`` gives steps ``first .. first + count - 1`` as data (the period's
    pattern of operations repeats every ``period`` steps); a list of such callables makes a batch of
    worlds, which must share their step structure (the same operations in the same order, on arrays
    of their own; sizes, pointers and scalar values may differ: they sit in each world's tables).
    :meth:`launch` runs any number of steps from any phase in one kernel launch, world w in block w.
    The worlds' blocks share nothing: world w's results are those of its launch alone, bit for bit.

    ``profile_steps`` > 0 builds a profiling variant (benchmarks only, one world): after every barrier,
    lane 0 writes the SM's cycle counter into a table of ``profile_steps`` rows, one per step of a launch
    (so a launch may then run at most that many steps); :meth:`profile` turns it into cycles per
    operation.  The stamps are stores only, so they lengthen no chain of dependent loads.
    ``written_for`` (benchmarks): "cuda" or "cpu", the code's target (None: the device's).  For CUDA the
    worlds' struct arguments are read where they are used and the kernel carries ``launch_bounds`` of
    the block; for the CPU the structs are copied into locals once, and with no bound the CPU build of
    every block size is one compile.  A CPU-built plan written for CUDA gives the benchmarks the sm_90
    code without a GPU.
    """

    def __init__(
        self,
        program,
        period: int,
        device,
        block_dim: int,
        profile_steps: int = 0,
        written_for: str | None = None,
        _plans: list | None = None,
    ) -> None:
        self.device = wp.get_device(device)
        self.period = int(period)
        self.block_dim = int(block_dim)
        self.profile_steps = int(profile_steps)
        worlds = list(program) if isinstance(program, list | tuple) else [program]
        if not worlds:
            raise ValueError("PersistentSteps needs at least one world")
        profile = self.profile_steps > 0
        if profile and len(worlds) > 1:
            raise ValueError("a profiling build runs one world")
        if written_for not in (None, "cuda", "cpu"):
            raise ValueError(f"written_for = {written_for!r} must be 'cuda', 'cpu' or None")
        cuda = self.device.is_cuda if written_for is None else written_for == "cuda"
        plans = _plans if _plans is not None else _plan_worlds(worlds, self.period, profile, cuda)
        first = plans[0]
        for w, plan in enumerate(plans[1:], 1):
            if plan.structure != first.structure:
                raise UnsupportedStep(
                    f"world {w} does not share world 0's step structure (operations, their order or their "
                    "kinds of argument differ): batch it with worlds of its own structure"
                )
        gen = first.gen
        structs = "".join(f", _S{k}: wp.array(dtype={t})" for k, t in enumerate(gen.struct_types))
        if profile:
            structs += ", _prof: wp.array(dtype=wp.int64), _nsite: int"
        # launch_bounds: ptxas fits the registers to the block (at 512 threads, 128 a thread, spilling the
        # rest) instead of taking up to 255, which CUDA then refuses to launch above 256 threads
        bounds = f"(launch_bounds=({self.block_dim}, 1))" if cuda else ""
        text = (
            "# Generated by warpdem.persistent: a period of steps as one kernel, one thread block per world.\n"
            "# Do not edit; it is written from the operations of Simulation.program.\n"
            "import warp as wp\n"
            + f"from warpdem.kernels.block import {'block_clock, ' if profile else ''}block_sync\n"
            + "wp.set_module_options({'enable_backward': False})\n"
            + "".join(line + "\n" for line in gen.imports)
            + "".join(f"{alias} = {expr}\n" for expr, alias in gen.types.items() if ":" not in expr)
            + f"\n\n@wp.kernel{bounds}\n"
            "def persistent_steps(_P: wp.array(dtype=wp.uint64), _I: wp.array(dtype=wp.int32), "
            f"_F: wp.array(dtype=wp.float64){structs}, _first: int, _count: int, _period: int, "
            "_nP: int, _nI: int, _nF: int):\n"
            "    _block, _lane = wp.tid()\n"
            "    _bd = wp.block_dim()\n"
            # world _block's tables start at _block times their lengths; its struct arguments are _S*[_block]
            "    _oP = _block * _nP\n"
            "    _oI = _block * _nI\n"
            "    _oF = _block * _nF\n"
            + "".join(f"    _st{k} = _S{k}[_block]\n" for k in range(len(gen.struct_types)) if not gen.struct_at_use)
            + "    for _r in range(_count):\n"
            "        _s = (_first + _r) % _period\n"
            "        _v = _I[_oI + 4 * _s]\n"
            "        _bp = _oP + _I[_oI + 4 * _s + 1]\n"
            "        _bi = _oI + _I[_oI + 4 * _s + 2]\n"
            "        _bf = _oF + _I[_oI + 4 * _s + 3]\n"
            + ("        if _lane == 0:\n            _prof[_r * _nsite] = block_clock()\n" if profile else "")
            + "\n".join(first.bodies)
            + "\n"
        )
        self.worlds = len(plans)
        self.source_variants = first.variants
        log.info(
            "persistent step kernel: %d operations in %d code variant(s) for a period of %d steps, block %d, "
            "%d world(s) (compiled on its first launch, then cached)",
            first.operations,
            first.variants,
            self.period,
            self.block_dim,
            self.worlds,
        )
        self.module = import_generated("_warpdem_persistent", text)
        self.kernel = self.module.persistent_steps
        dev = self.device
        self.lengths = [len(first.P), len(first.I), len(first.F)]
        self.P = wp.array(np.concatenate([np.array(p.P, np.uint64) for p in plans]), dtype=wp.uint64, device=dev)
        self.I = wp.array(np.concatenate([np.array(p.I, np.int32) for p in plans]), dtype=wp.int32, device=dev)
        self.F = wp.array(np.concatenate([np.array(p.F, np.float64) for p in plans]), dtype=wp.float64, device=dev)
        self.structs = [
            wp.array([p.gen.structs[k] for p in plans], dtype=gen.struct_classes[k], device=dev)
            for k in range(len(gen.struct_types))
        ]
        self._keep = [p.gen.keep for p in plans]
        self.sites = gen.sites
        self.prof = None
        if profile:
            self.prof = wp.zeros(self.profile_steps * len(self.sites), dtype=wp.int64, device=dev)
            self.structs = [*self.structs, self.prof, len(self.sites)]

    def launch(self, first: int, count: int) -> None:
        """Run ``count`` steps, the first of which is step ``first`` of the period's pattern."""
        if self.prof is not None:
            if count > self.profile_steps:
                raise ValueError(f"count = {count}: a profiling launch runs at most {self.profile_steps} steps")
            self.prof.zero_()
        try:
            wp.launch_tiled(
                self.kernel,
                dim=[self.worlds],
                inputs=[
                    self.P,
                    self.I,
                    self.F,
                    *self.structs,
                    int(first) % self.period,
                    int(count),
                    self.period,
                    *self.lengths,
                ],
                block_dim=self.block_dim,
                device=self.device,
            )
        except RuntimeError as exc:
            if "too many resources" not in str(exc):
                raise
            raise UnsupportedStep(
                f"block_dim = {self.block_dim}: the persistent step kernel needs more registers than a block of "
                f"that size has on {self.device} (take a smaller one, or step_kernel='graph')"
            ) from None

    def profile(self, count: int) -> list[tuple[str, float, int]]:
        """(label, mean cycles, steps that ran it) per clock site, in code order, over the ``count`` steps
        of the last launch; a site's cycles run from the previous stamp of its step to its own.  Inside a
        device-side loop a site keeps its last pass, so the first site after the loop's flag carries the
        earlier passes.  The cycles of a step's last site to the next step's start are the step header's.
        """
        if self.prof is None:
            raise ValueError("not a profiling build: pass profile_steps > 0")
        stamps = self.prof.numpy().reshape(self.profile_steps, len(self.sites))[:count].astype(np.int64)
        total = np.zeros(len(self.sites))
        runs = np.zeros(len(self.sites), dtype=np.int64)
        for r in range(count):
            hit = np.flatnonzero(stamps[r])
            if hit.size < 2:
                continue
            d = np.diff(stamps[r, hit])
            total[hit[1:]] += d
            runs[hit[1:]] += 1
            if r + 1 < count and stamps[r + 1, 0]:
                total[0] += stamps[r + 1, 0] - stamps[r, hit[-1]]
                runs[0] += 1
        return [(self.sites[k], total[k] / max(runs[k], 1), int(runs[k])) for k in range(len(self.sites))]
