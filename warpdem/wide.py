"""Worlds as an array axis: a batch of worlds stepped by launches over (world, index).

The persistent step kernel (:mod:`warpdem.persistent`) gives each world a thread block that walks
the whole step.  Here the same recorded step becomes a program of launches instead: every operation
of the step (a stage's launch, a ``zero_``, ``fill_`` or ``copy``) is one launch of dimension
(worlds, lanes) for all worlds at once, thread (w, x) doing index x of world w with world w's
arguments, read from the tables of :mod:`warpdem.codegen` (the persistent kernel's).  Every stage is
the function its own kernel calls, so the physics is written once for the three ways a step runs.

Conditionals and loops are per world.  A flag kernel copies each world's flag into a per-world
predicate; every operation inside the branch or the loop body returns at once in the worlds whose
predicate is 0.  A branch is skipped, and a device-side loop (``capture_while``, the HSMAC sweeps)
ends, when no world's predicate is set (a flag set by any world that takes it); a world whose sweeps
have converged does nothing more in the loop while the others go on.

The launches of a stretch of steps are captured once as a graph and replayed (on CUDA and on the
CPU).  On the CPU a launch runs its threads in order, world by world and index by index, and a
world's operations run in its step's order: each world's result is its single run's bit for bit.
On CUDA atomics accumulate in another order, as they do across a single run's launches anyway.
"""

from __future__ import annotations

import logging
import math

import numpy as np
import warp as wp

from .codegen import Generator, StepWriter, UnsupportedStep, check_stages, import_generated, kernels_of, record
from .ops import Copy, Fill, If, Launch, While, Zero

log = logging.getLogger("warpdem")

#: the parameters every generated kernel takes (one signature: the program launches them all alike)
_SIGNATURE = (
    "_P: wp.array(dtype=wp.uint64), _I: wp.array(dtype=wp.int32), _F: wp.array(dtype=wp.float64){structs}, "
    "_pred: wp.array(dtype=wp.int32), _any: wp.array(dtype=wp.int32), _nP: int, _nI: int, _nF: int, "
    "_oP: int, _oI: int, _oF: int, _bd: int, _nslot: int, _slot: int, _out: int"
)
#: an operation inside a branch or a loop: nothing to do in a world whose predicate is 0
_GATE = ("    if _slot >= 0:", "        if _pred[_block * _nslot + _slot] == 0:", "            return")
#: a flag kernel: world w's predicate ``_out`` = its parent predicate ``_slot`` and its flag; for a
#: branch ``_out + 1`` holds the other branch's; ``_any`` is set when some world takes the branch
_FLAG = (
    "    _p = 1",
    "    if _slot >= 0:",
    "        _p = _pred[_block * _nslot + _slot]",
    "    _c = 0",
    "    if {flag}[0] != 0:",
    "        _c = 1",
    "    _pred[_block * _nslot + _out] = _p * _c",
    "{other}",
    "    if _p * _c != 0:",
    "        _any[0] = 1",
)


class _Op:
    """One operation: generated kernel ``kernel`` with table offsets ``offsets``, ``lanes`` threads per
    world (the largest index count among the worlds) in the worlds whose predicate ``slot`` is set."""

    def __init__(self, kernel: int, offsets: tuple, lanes: int, slot: int) -> None:
        self.kernel, self.offsets, self.lanes, self.slot = kernel, offsets, lanes, slot

    def shape(self) -> tuple:
        return ("op", self.kernel, self.offsets, self.slot)


class _Branch:
    """``capture_if``: flag kernel ``kernel`` writes predicates ``out`` (taken) and ``out + 1`` (not)."""

    def __init__(self, kernel: int, offsets: tuple, slot: int, out: int, on_true: list, on_false: list) -> None:
        self.kernel, self.offsets, self.slot, self.out = kernel, offsets, slot, out
        self.on_true, self.on_false = on_true, on_false
        self.flag = 0  # index of its any-flag

    def shape(self) -> tuple:
        branches = tuple(tuple(n.shape() for n in b) for b in (self.on_true, self.on_false))
        return ("if", self.kernel, self.offsets, self.slot, self.out, branches)


class _Loop:
    """``capture_while``: flag kernel ``kernel`` sets predicate ``out`` before each pass over ``body``."""

    def __init__(self, kernel: int, offsets: tuple, slot: int, out: int, body: list) -> None:
        self.kernel, self.offsets, self.slot, self.out, self.body = kernel, offsets, slot, out, body
        self.flag = 0

    def shape(self) -> tuple:
        return ("while", self.kernel, self.offsets, self.slot, self.out, tuple(n.shape() for n in self.body))


def _index_count(op) -> int:
    if isinstance(op, Launch):
        return int(math.prod(op.dim))
    return int(op.count if isinstance(op, Copy) else op.array.size)


class _WorldProgram:
    """One world's period of steps as a program: [nodes per step], the generated kernels' bodies (the
    same for every world of one step structure) and the world's table entries."""

    def __init__(self, steps: list[list], gen: Generator) -> None:
        self.gen = gen
        self.P: list[int] = []
        self.I: list[int] = []
        self.F: list[float] = []
        self.bodies: dict[str, int] = {}
        self.labels: dict[int, str] = {}  # kernel -> what it does (a stage's name, zero_(), a flag)
        self.slots = 0
        self.steps = [self.ops(ops, -1) for ops in steps]
        self.structure = (
            tuple(self.bodies),
            *gen.names(),
            len(self.P),
            len(self.I),
            len(self.F),
            self.slots,
            tuple(tuple(n.shape() for n in s) for s in self.steps),
        )

    def _kernel(self, lines: list[str], label: str) -> int:
        body = "\n".join(lines).replace("@@", "0")
        k = self.bodies.setdefault(body, len(self.bodies))
        self.labels.setdefault(k, label)
        return k

    def _entries(self, w: StepWriter) -> tuple[int, int, int]:
        offsets = (len(self.P), len(self.I), len(self.F))
        self.P += w.P
        self.I += w.I
        self.F += w.F
        return offsets

    def ops(self, ops: list, slot: int) -> list:
        nodes = []
        for op in ops:
            w = StepWriter(self.gen)
            if isinstance(op, (Launch, Zero, Fill, Copy)):
                label, count, body = getattr(w, "part_" + type(op).__name__.lower())(1, op)
                w.emit(1, f"for _x in range(_lane, {count}, _bd):")
                body(2, "_x")
                kernel = self._kernel([*_GATE, *w.lines], label)
                nodes.append(_Op(kernel, self._entries(w), _index_count(op), slot))
                continue
            if not isinstance(op, (If, While)):
                raise UnsupportedStep(f"operation {type(op).__name__}")
            flag, _c = w.flag(1, op.condition)
            out = self.slots
            self.slots += 2 if isinstance(op, If) else 1
            other = "    _pred[_block * _nslot + _out + 1] = _p * (1 - _c)" if isinstance(op, If) else ""
            lines = [line.format(flag=flag, other=other) for line in _FLAG]
            kernel = self._kernel([*w.lines, *(line for line in lines if line)], f"{type(op).__name__.lower()} flag")
            offsets = self._entries(w)
            if isinstance(op, If):
                on_true, on_false = self.ops(op.on_true, out), self.ops(op.on_false, out + 1)
                nodes.append(_Branch(kernel, offsets, slot, out, on_true, on_false))
            else:
                nodes.append(_Loop(kernel, offsets, slot, out, self.ops(op.body, out)))
        return nodes


def _nodes(steps: list[list]):
    for nodes in steps:
        for n in nodes:
            yield n
            if isinstance(n, _Branch):
                yield from _nodes([n.on_true, n.on_false])
            elif isinstance(n, _Loop):
                yield from _nodes([n.body])


def batched_wide(worlds, period: int, device) -> list[tuple[list[int], WideSteps]]:
    """The worlds (``launch_steps`` callables) as one :class:`WideSteps` per step structure:
    [(indices of its worlds, in order), program], the structures in the order of their first world."""
    recorded = [record(f, int(period)) for f in worlds]
    kernels: dict = {}
    for steps in recorded:
        kernels_of([op for s in steps for op in s], kernels)
    check_stages(kernels)
    programs = [_WorldProgram(steps, Generator(struct_at_use=True)) for steps in recorded]
    groups: dict = {}
    for w, program in enumerate(programs):
        groups.setdefault(program.structure, []).append(w)
    return [(members, WideSteps([programs[w] for w in members], period, device)) for members in groups.values()]


class WideSteps:
    """A batch of worlds of one step structure (:class:`_WorldProgram` each, from :func:`batched_wide`)
    stepped by launches over (world, index); :meth:`launch` runs any number of steps from any phase of
    the period, as a captured graph per (phase, count), made at its first use."""

    def __init__(self, programs: list[_WorldProgram], period: int, device) -> None:
        first = programs[0]
        for w, program in enumerate(programs[1:], 1):
            if program.structure != first.structure:
                raise UnsupportedStep(f"world {w} does not share world 0's step structure")
        self.device = wp.get_device(device)
        self.period = int(period)
        self.worlds = len(programs)
        gen = first.gen
        structs = "".join(f", _S{k}: wp.array(dtype={t})" for k, t in enumerate(gen.struct_types))
        header = (
            "    _block, _lane = wp.tid()\n"
            "    _bp = _block * _nP + _oP\n"
            "    _bi = _block * _nI + _oI\n"
            "    _bf = _block * _nF + _oF\n"
        )
        text = (
            "# Generated by warpdem.wide: each operation of a step as a launch over (world, index).\n"
            "# Do not edit; it is written from the recorded launches of Simulation.launch_steps.\n"
            "import warp as wp\n"
            "wp.set_module_options({'enable_backward': False})\n"
            + "".join(line + "\n" for line in gen.imports)
            + "".join(f"{alias} = {expr}\n" for expr, alias in gen.types.items() if ":" not in expr)
            + "".join(
                f"\n\n@wp.kernel\ndef _w{k}({_SIGNATURE.format(structs=structs)}):\n{header}{body}\n"
                for body, k in first.bodies.items()
            )
        )
        module = import_generated("_warpdem_wide", text)
        self.kernels = [getattr(module, f"_w{k}") for k in range(len(first.bodies))]
        self.steps = first.steps
        self.labels = [first.labels[k] for k in range(len(self.kernels))]
        # lanes per operation: the most indices any world has there (the others' extra threads return)
        for nodes_of_worlds in zip(*(list(_nodes(p.steps)) for p in programs), strict=True):
            if isinstance(nodes_of_worlds[0], _Op):
                nodes_of_worlds[0].lanes = max(n.lanes for n in nodes_of_worlds)
        dev = self.device
        self.lengths = [max(len(first.P), 1), max(len(first.I), 1), max(len(first.F), 1)]

        def table(name: str, dtype, np_type, length: int):
            rows = np.zeros((len(programs), length), np_type)  # an empty table gets one unread entry
            for row, p in zip(rows, programs, strict=True):
                row[: len(getattr(p, name))] = getattr(p, name)
            return wp.array(rows.reshape(-1), dtype=dtype, device=dev)

        self.P = table("P", wp.uint64, np.uint64, self.lengths[0])
        self.I = table("I", wp.int32, np.int32, self.lengths[1])
        self.F = table("F", wp.float64, np.float64, self.lengths[2])
        self.structs = [
            wp.array([p.gen.structs[k] for p in programs], dtype=gen.struct_classes[k], device=dev)
            for k in range(len(gen.struct_types))
        ]
        self._keep = [p.gen.keep for p in programs]
        self.slots = max(first.slots, 1)
        self.pred = wp.zeros(self.worlds * self.slots, dtype=wp.int32, device=dev)
        flagged = [n for n in _nodes(self.steps) if not isinstance(n, _Op)]
        for k, n in enumerate(flagged):
            n.flag = k
        self.flags = [wp.zeros(1, dtype=wp.int32, device=dev) for _ in range(max(len(flagged), 1))]
        self._graphs: dict = {}
        log.info(
            "wide step: %d launches of %d kernels per period of %d steps, %d world(s)",
            sum(isinstance(n, _Op) for n in _nodes(self.steps)),
            len(self.kernels),
            self.period,
            self.worlds,
        )

    def launch(self, first: int, count: int) -> None:
        """Run ``count`` steps, the first of which is step ``first`` of the period's pattern."""
        key = (int(first) % self.period, int(count))
        graph = self._graphs.get(key)
        if graph is None:
            with wp.ScopedCapture(device=self.device) as capture:
                for r in range(key[1]):
                    self._run(self.steps[(key[0] + r) % self.period])
            graph = self._graphs[key] = capture.graph
        wp.capture_launch(graph)

    def outline(self, step: int = 0) -> str:
        """Step ``step`` of the period as text: one line per launch (what it runs, its lanes per world),
        branches and loops indented."""
        lines: list[str] = []

        def walk(nodes: list, depth: int) -> None:
            for n in nodes:
                pad = "  " * depth
                if isinstance(n, _Op):
                    lines.append(f"{pad}{self.labels[n.kernel]} x {n.lanes}")
                elif isinstance(n, _Branch):
                    lines.append(f"{pad}if (per world):")
                    walk(n.on_true, depth + 1)
                    if n.on_false:
                        lines.append(f"{pad}else:")
                        walk(n.on_false, depth + 1)
                else:
                    lines.append(f"{pad}while (any world):")
                    walk(n.body, depth + 1)

        walk(self.steps[step % self.period], 0)
        return "\n".join(lines)

    def profile(self, first: int, count: int) -> list[tuple[str, float, int]]:
        """(what, total ms, launches) per generated kernel, most time first, over ``count`` steps from
        step ``first`` of the period, launched one by one under Warp's CUDA timing (benchmarks)."""
        wp.synchronize_device(self.device)
        wp.timing_begin(cuda_filter=wp.TIMING_KERNEL)
        for r in range(int(count)):
            self._run(self.steps[(int(first) + r) % self.period])
        wp.synchronize_device(self.device)
        total: dict[str, list] = {}
        for result in wp.timing_end():
            tail = result.name.rsplit("_w", 1)[-1].split("_")[0]
            k = int(tail) if tail.isdigit() and int(tail) < len(self.labels) else -1
            entry = total.setdefault(self.labels[k] if k >= 0 else result.name, [0.0, 0])
            entry[0] += result.elapsed
            entry[1] += 1
        return sorted(((name, ms, n) for name, (ms, n) in total.items()), key=lambda row: -row[1])

    def _kernel(self, kernel: int, offsets, lanes: int, slot: int, out: int, flag) -> None:
        wp.launch(
            self.kernels[kernel],
            dim=(self.worlds, lanes),
            inputs=[self.P, self.I, self.F, *self.structs, self.pred, flag, *self.lengths, *offsets]
            + [lanes, self.slots, slot, out],
            device=self.device,
        )

    def _run(self, nodes: list) -> None:
        for n in nodes:
            if isinstance(n, _Op):
                self._kernel(n.kernel, n.offsets, n.lanes, n.slot, -1, self.flags[0])
            elif isinstance(n, _Branch):
                flag = self.flags[n.flag]
                flag.zero_()
                self._kernel(n.kernel, n.offsets, 1, n.slot, n.out, flag)
                if n.on_true:
                    wp.capture_if(flag, on_true=lambda n=n: self._run(n.on_true))
                self._run(n.on_false)
            else:
                flag = self.flags[n.flag]
                flag.zero_()
                self._kernel(n.kernel, n.offsets, 1, n.slot, n.out, flag)

                def body(n=n, flag=flag) -> None:
                    self._run(n.body)
                    flag.zero_()
                    self._kernel(n.kernel, n.offsets, 1, n.out, n.out, flag)

                wp.capture_while(flag, while_body=body)


__all__ = ["WideSteps", "batched_wide"]
