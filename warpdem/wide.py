"""Worlds as an array axis: a batch of worlds stepped by launches over (world, index), as MuJoCo Warp
steps ``nworld`` worlds.

The persistent step kernel (:mod:`warpdem.persistent`) gives each world a thread block that walks
the whole step.  Here the step's program (``warpdem.step.program``, one list of operations per step)
runs as launches instead: every operation of the step (a stage's launch, a ``zero_``, ``fill_`` or
``copy``) is one launch of dimension (worlds, lanes) for all worlds at once, thread (w, x) doing index
x of world w with world w's arguments.  No source is written: each stage has one wide kernel, made
from its own function (``kernel.inlined``, the body its single kernel runs) by :func:`stage_kernel`,
which takes one argument struct per world holding that world's arguments of the stage; zero, fill
and copy are kernels per element type.  The physics is written once for the three ways a step runs.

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

import functools
import inspect
import logging
import math
import sys

import warp as wp

from .ops import PYTHON_SCALARS, Copy, Fill, If, Launch, UnsupportedStep, While, Zero, record

log = logging.getLogger("warpdem")

#: the wide kernel of a stage, written from the stage's signature: world ``_w``'s arguments from its
#: struct, index ``_x`` unravelled row-major (the last index fastest, as ``wp.tid()``), nothing done in a
#: world whose predicate ``_slot`` is 0 or beyond the world's index count
_TEMPLATE = """def {name}(_args: wp.array(dtype=_Args), _pred: wp.array(dtype=wp.int32), _any: wp.array(dtype=wp.int32),
        _nslot: int, _slot: int, _out: int):
    _w, _x = wp.tid()
    if _world_off(_pred, _nslot, _slot, _w):
        return
    _a = _args[_w]
    if _x >= _a.n_:
        return
{unravel}    _stage({call})
"""
_UNRAVEL = {
    0: "",
    1: "    _i0 = _x\n",
    2: "    _i1 = _x % _a.d1_\n    _i0 = _x // _a.d1_\n",
    3: "    _i2 = _x % _a.d2_\n    _r = _x // _a.d2_\n    _i1 = _r % _a.d1_\n    _i0 = _r // _a.d1_\n",
}


@wp.func
def world_off(pred: wp.array(dtype=wp.int32), nslot: int, slot: int, w: int) -> bool:
    """Whether world ``w`` skips an operation inside a branch or loop: its predicate ``slot`` is 0
    (``slot`` < 0: outside any, no world skips)."""
    if slot < 0:  # (pred is never read outside a branch or loop: there is no slot -1)
        return False
    return pred[w * nslot + slot] == 0


def _parameters(kernel) -> list[tuple[str, object]]:
    """(name, Warp type) of a stage's parameters after its indices (Python scalars as Warp reads them)."""
    params = inspect.signature(kernel.func).parameters.values()
    return [(p.name, PYTHON_SCALARS.get(p.annotation, p.annotation)) for p in params]


def _struct(name: str, fields: dict, module):
    cls = type(name, (), {"__annotations__": fields, "__module__": __name__, "__qualname__": name})
    return wp.struct(cls, module=module)


@functools.cache
def _stage_module(module_name: str) -> dict:
    """{stage: (wide kernel, argument struct)} of every stage of kernel module ``module_name``, made at
    once into one Warp module (one compile, the same module in every process)."""
    stages = [
        k for k in vars(sys.modules[module_name]).values()
        if isinstance(k, wp.Kernel) and getattr(k, "inlined", None) is not None and k.func.__module__ == module_name
    ]  # fmt: skip
    module = wp.get_module(f"{module_name}_wide")
    out = {}
    for kernel in sorted(stages, key=lambda k: k.key):
        params = _parameters(kernel)
        fields = {"n_": wp.int32, "d1_": wp.int32, "d2_": wp.int32, **dict(params)}
        args = _struct(f"{kernel.key}_args", fields, module)
        index = [f"_i{d}" for d in range(kernel.indices)]
        name = f"{kernel.key}_wide"
        text = _TEMPLATE.format(
            name=name, unravel=_UNRAVEL[kernel.indices], call=", ".join(index + [f"_a.{n}" for n, _t in params])
        )
        scope = {"wp": wp, "_Args": args, "_stage": kernel.inlined, "_world_off": world_off}
        exec(compile(text, f"<wide {module_name}.{kernel.key}>", "exec"), scope)  # noqa: S102
        fn = scope[name]
        fn.__module__ = __name__
        wide = wp.Kernel(fn, key=name, module=module, options={"enable_backward": False}, source=text)
        out[kernel] = (wide, args)
    return out


def stage_kernel(kernel):
    """(the wide kernel, its argument struct) of stage ``kernel`` (warpdem.kernels.stage)."""
    if getattr(kernel, "inlined", None) is None:
        raise UnsupportedStep(f"kernel {kernel.key} is not a stage (warpdem.kernels.stage): it has no function to call")
    made = _stage_module(kernel.func.__module__).get(kernel)
    if made is None:
        raise UnsupportedStep(f"stage {kernel.key} is not a top-level name of its module {kernel.func.__module__}")
    return made


@functools.cache
def array_kernels(dtype) -> dict:
    """{"fill": (kernel, struct), "copy": (kernel, struct)} for arrays of ``dtype``, seen flat: a fill
    (a zero is a fill with ``dtype()``) writes ``v`` to every element; a copy ``n_`` elements from
    ``src[src_at:]`` to ``dst[dst_at:]``."""
    module = wp.get_module(f"{__name__}_{wp.types.type_repr(dtype).replace(' ', '')}")
    fill_args = _struct("fill_args", {"a": wp.array(dtype=dtype), "v": dtype}, module)
    copy_args = _struct("copy_args", {"dst": wp.array(dtype=dtype), "src": wp.array(dtype=dtype),
                                      "dst_at": wp.int32, "src_at": wp.int32, "n_": wp.int32}, module)  # fmt: skip

    def fill(_args: wp.array(dtype=fill_args), _pred: wp.array(dtype=wp.int32), _any: wp.array(dtype=wp.int32),
             _nslot: int, _slot: int, _out: int):  # fmt: skip
        w, x = wp.tid()
        if world_off(_pred, _nslot, _slot, w):
            return
        a = _args[w]
        if x < a.a.shape[0]:
            a.a[x] = a.v

    def copy(_args: wp.array(dtype=copy_args), _pred: wp.array(dtype=wp.int32), _any: wp.array(dtype=wp.int32),
             _nslot: int, _slot: int, _out: int):  # fmt: skip
        w, x = wp.tid()
        if world_off(_pred, _nslot, _slot, w):
            return
        a = _args[w]
        if x < a.n_:
            a.dst[a.dst_at + x] = a.src[a.src_at + x]

    options = {"enable_backward": False}
    return {
        "fill": (wp.Kernel(fill, key="fill_wide", module=module, options=options), fill_args),
        "copy": (wp.Kernel(copy, key="copy_wide", module=module, options=options), copy_args),
    }


@wp.struct
class FlagArgs:
    flag: wp.array(dtype=wp.int32)


@wp.kernel(enable_backward=False)
def world_flags(
    args: wp.array(dtype=FlagArgs),
    pred: wp.array(dtype=wp.int32),
    any_taken: wp.array(dtype=wp.int32),
    nslot: int,
    slot: int,
    out: int,
    both: int,
):
    """World w's predicate ``out``: its parent predicate ``slot`` and its flag; with ``both`` the
    predicate ``out + 1`` of the other branch too; ``any_taken`` set when some world takes it."""
    w = wp.tid()
    p = 1
    if slot >= 0:
        p = pred[w * nslot + slot]
    c = 0
    if args[w].flag[0] != 0:
        c = 1
    pred[w * nslot + out] = p * c
    if both != 0:
        pred[w * nslot + out + 1] = p * (1 - c)
    if p * c != 0:
        any_taken[0] = 1


def structure(ops: list) -> tuple:
    """What the worlds launched together must share: the operations' kinds, stages and element types,
    in order, with the branches and loop bodies (sizes, arrays and values are each world's own)."""
    out = []
    for op in ops:
        if isinstance(op, Launch):
            out.append(("launch", op.kernel, len(op.dim)))
        elif isinstance(op, (Zero, Fill)):
            out.append(("fill", op.array.dtype))
        elif isinstance(op, Copy):
            out.append(("copy", op.dest.dtype, op.src.dtype))
        elif isinstance(op, If):
            out.append(("if", structure(op.on_true), structure(op.on_false)))
        elif isinstance(op, While):
            out.append(("while", structure(op.body)))
        else:
            raise UnsupportedStep(f"operation {type(op).__name__}")
    return tuple(out)


def _flat(array):
    if not array.is_contiguous:
        raise UnsupportedStep("a non-contiguous array in a zero, fill or copy")
    return array.flatten() if array.ndim > 1 else array


def _arguments(op):
    """(kernel, argument struct type, the world's argument struct, index count) of one world's operation."""
    if isinstance(op, Launch):
        kernel, args = stage_kernel(op.kernel)
        params = _parameters(op.kernel)
        if len(params) != len(op.args):
            raise UnsupportedStep(f"kernel {op.kernel.key}: {len(op.args)} arguments for {len(params)} parameters")
        if op.kernel.indices not in (0, 1, len(op.dim)):
            raise UnsupportedStep(
                f"kernel {op.kernel.key} unpacks {op.kernel.indices} indices from a {len(op.dim)}-d launch"
            )
        a = args()
        dims = [*op.dim, 1, 1]
        a.n_, a.d1_, a.d2_ = math.prod(op.dim), dims[1], dims[2]
        for (name, _t), value in zip(params, op.args, strict=True):
            if value is not None:
                setattr(a, name, value)
        return kernel, args, a, a.n_
    if isinstance(op, (Zero, Fill)):
        kernel, args = array_kernels(op.array.dtype)["fill"]
        a = args()
        a.a = _flat(op.array)
        a.v = op.array.dtype() if isinstance(op, Zero) else op.value
        return kernel, args, a, op.array.size
    if op.dest.dtype != op.src.dtype:
        raise UnsupportedStep("wp.copy between arrays of different types")
    if op.dest_offset + op.count > op.dest.size or op.src_offset + op.count > op.src.size:
        raise UnsupportedStep("wp.copy out of the arrays' bounds")
    kernel, args = array_kernels(op.dest.dtype)["copy"]
    a = args()
    a.dst, a.src, a.dst_at, a.src_at, a.n_ = _flat(op.dest), _flat(op.src), op.dest_offset, op.src_offset, op.count
    return kernel, args, a, op.count


class _Op:
    """One operation: ``kernel`` over (worlds, ``lanes``) with the worlds' argument structs ``args``, in
    the worlds whose predicate ``slot`` is set (-1: all)."""

    def __init__(self, kernel, args, lanes: int, slot: int, label: str) -> None:
        self.kernel, self.args, self.lanes, self.slot, self.label = kernel, args, lanes, slot, label


class _Flagged:
    """``capture_if`` (``bodies``: on_true, on_false; predicates ``out`` and ``out + 1``) or
    ``capture_while`` (``bodies``: the loop body; predicate ``out``) on the worlds' flags ``args``."""

    def __init__(self, loop: bool, args, slot: int, out: int, bodies: list, device) -> None:
        self.loop, self.args, self.slot, self.out, self.bodies = loop, args, slot, out, bodies
        self.any = wp.zeros(1, dtype=wp.int32, device=device)  # some world takes it


class _Builder:
    """The nodes of the worlds' programs (one list of operations per world), walked side by
    side: one node per operation, holding every world's arguments."""

    def __init__(self, device) -> None:
        self.device = device
        self.slots = 0
        self.keep: list = []  # the worlds' operations: every array a struct points to stays alive

    def nodes(self, worlds: list[list], slot: int) -> list:
        out = []
        for ops in zip(*worlds, strict=True):
            first = ops[0]
            if isinstance(first, (If, While)):
                flags = []
                for op in ops:
                    if op.condition.dtype is not wp.int32 or op.condition.size < 1:
                        raise UnsupportedStep("a conditional whose flag is not an int32 array")
                    f = FlagArgs()
                    f.flag = _flat(op.condition)
                    flags.append(f)
                out_slot = self.slots
                self.slots += 1 if isinstance(first, While) else 2
                if isinstance(first, While):
                    bodies = [self.nodes([op.body for op in ops], out_slot)]
                else:
                    bodies = [self.nodes([op.on_true for op in ops], out_slot),
                              self.nodes([op.on_false for op in ops], out_slot + 1)]  # fmt: skip
                flag_args = wp.array(flags, dtype=FlagArgs, device=self.device)
                out.append(_Flagged(isinstance(first, While), flag_args, slot, out_slot, bodies, self.device))
                continue
            made = [_arguments(op) for op in ops]
            kernel, args = made[0][0], wp.array([m[2] for m in made], dtype=made[0][1], device=self.device)
            label = first.kernel.key if isinstance(first, Launch) else type(first).__name__.lower() + "_"
            out.append(_Op(kernel, args, max(max(m[3] for m in made), 1), slot, label))
        self.keep.append(worlds)
        return out


def _walk(nodes: list):
    for n in nodes:
        yield n
        if isinstance(n, _Flagged):
            for body in n.bodies:
                yield from _walk(body)


def batched_wide(worlds, period: int, device) -> list[tuple[list[int], "WideSteps"]]:
    """The worlds (``program(first, count)`` callables) as one :class:`WideSteps` per step structure:
    [(indices of its worlds, in order), program], the structures in the order of their first world."""
    programs = [record(f, int(period)) for f in worlds]
    groups: dict = {}
    for w, steps in enumerate(programs):
        groups.setdefault(tuple(structure(s) for s in steps), []).append(w)
    return [(members, WideSteps([programs[w] for w in members], period, device)) for members in groups.values()]


class WideSteps:
    """A batch of worlds of one step structure (each world's steps as lists of operations, from :func:`batched_wide`)
    stepped by launches over (world, index); :meth:`launch` runs any number of steps from any phase of
    the period, as a captured graph per (phase, count), made at its first use."""

    def __init__(self, programs: list[list[list]], period: int, device) -> None:
        first = [tuple(structure(s) for s in programs[0])]
        for w, steps in enumerate(programs[1:], 1):
            if [tuple(structure(s) for s in steps)] != first:
                raise UnsupportedStep(f"world {w} does not share world 0's step structure")
        self.device = wp.get_device(device)
        self.period = int(period)
        self.worlds = len(programs)
        builder = _Builder(self.device)
        self.steps = [builder.nodes([r[k] for r in programs], -1) for k in range(self.period)]
        self._keep = builder.keep
        self.slots = max(builder.slots, 1)
        self.pred = wp.zeros(self.worlds * self.slots, dtype=wp.int32, device=self.device)
        self._none = wp.zeros(1, dtype=wp.int32, device=self.device)
        self._graphs: dict = {}
        nodes = [n for s in self.steps for n in _walk(s)]
        log.info(
            "wide step: %d launches of %d kernels per period of %d steps, %d world(s)",
            sum(isinstance(n, _Op) for n in nodes),
            len({n.kernel for n in nodes if isinstance(n, _Op)}),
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
                    lines.append(f"{pad}{n.label} x {n.lanes}")
                elif n.loop:
                    lines.append(f"{pad}while (any world):")
                    walk(n.bodies[0], depth + 1)
                else:
                    lines.append(f"{pad}if (per world):")
                    walk(n.bodies[0], depth + 1)
                    if n.bodies[1]:
                        lines.append(f"{pad}else:")
                        walk(n.bodies[1], depth + 1)

        walk(self.steps[step % self.period], 0)
        return "\n".join(lines)

    def profile(self, first: int, count: int) -> list[tuple[str, float, int]]:
        """(what, total ms, launches) per kernel, most time first, over ``count`` steps from step
        ``first`` of the period, launched one by one under Warp's CUDA timing (benchmarks)."""
        wp.synchronize_device(self.device)
        wp.timing_begin(cuda_filter=wp.TIMING_KERNEL)
        for r in range(int(count)):
            self._run(self.steps[(int(first) + r) % self.period])
        wp.synchronize_device(self.device)
        total: dict[str, list] = {}
        for result in wp.timing_end():
            name = result.name.removesuffix("_wide")
            entry = total.setdefault(name, [0.0, 0])
            entry[0] += result.elapsed
            entry[1] += 1
        return sorted(((name, ms, n) for name, (ms, n) in total.items()), key=lambda row: -row[1])

    def _flags(self, n: _Flagged, slot: int) -> None:
        n.any.zero_()
        inputs = [n.args, self.pred, n.any, self.slots, slot, n.out, 0 if n.loop else 1]
        wp.launch(world_flags, dim=self.worlds, inputs=inputs, device=self.device)

    def _run(self, nodes: list) -> None:
        for n in nodes:
            if isinstance(n, _Op):
                inputs = [n.args, self.pred, self._none, self.slots, n.slot, -1]
                wp.launch(n.kernel, dim=(self.worlds, n.lanes), inputs=inputs, device=self.device)
            elif not n.loop:
                self._flags(n, n.slot)
                if n.bodies[0]:
                    wp.capture_if(n.any, on_true=lambda n=n: self._run(n.bodies[0]))
                self._run(n.bodies[1])
            else:
                self._flags(n, n.slot)

                def body(n=n) -> None:
                    self._run(n.bodies[0])
                    self._flags(n, n.out)

                wp.capture_while(n.any, while_body=body)


__all__ = ["WideSteps", "batched_wide", "stage_kernel"]
