"""Many steps in one kernel launch, for tiny scenes: the persistent step kernel.

Why.  The seed's case is 10^6 steps of 81 particles on 25 cells.  Each step is ~20 kernel launches
(and a conditional and a loop node); in a captured CUDA graph every node still costs 2-4 us of
launch latency and ramp-up, so the step costs ~90 us on an H200 however little work it holds
(``docs/notes/step.md``).  Here one thread block runs the same launches one after another,
for a whole stretch of steps, with a barrier (:func:`warpdem.kernels.block.block_sync`) where a
launch boundary was.  No launch, no host round-trip, no graph node inside the stretch.

How -- the physics stays written once.  Nothing here knows what a step does:

1. *Record.*  ``Simulation.launch_steps`` is run for one period of steps inside
   :func:`warpdem.ops.recording`: the step launches, copies, zeroes, fills and branches through
   :mod:`warpdem.ops`, which then appends each operation with its arguments instead of running it
   (both branches of a conditional and the body of a device-side loop included).
2. *Stages.*  Every kernel is a stage (:mod:`warpdem.kernels.stage`): a ``wp.func`` of the thread
   index, which its kernel calls with ``wp.tid()``.  The recorded launches name the functions to call.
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

import hashlib
import importlib.util
import inspect
import logging
import sys

import numpy as np
import warp as wp

from .errors import SimulationError
from .ops import Copy, Fill, If, Launch, While, Zero, recording
from .precision import cache_root, write_generated

log = logging.getLogger("warpdem")


class UnsupportedStep(SimulationError):
    """The step does something the persistent kernel cannot replay (named in the message)."""


# ---------------------------------------------------------------------------- 1. recording
def record(launch_steps, count: int) -> list[list]:
    """The operations of steps 0 .. count - 1, one list per step (``launch_steps(count, first)`` launches
    through :mod:`warpdem.ops`, which records instead of running inside :func:`warpdem.ops.recording`)."""
    steps = []
    for k in range(count):
        with recording() as recorded:
            launch_steps(1, k)
        steps.append(recorded)
    return steps


# ---------------------------------------------------------------------------- 2. the stages
#: the Python scalar annotations of a kernel parameter and the Warp types they stand for (Warp's rule)
_PYTHON_SCALARS = {int: wp.int32, float: wp.float32, bool: wp.bool}


def _check_stages(kernels) -> None:
    """Every recorded kernel is a stage the generated kernel can import (from its module, by its name)."""
    for k in kernels:
        if getattr(k, "stage", None) is None:
            raise UnsupportedStep(f"kernel {k.key} is not a stage (warpdem.kernels.stage): it has no function to call")
        module, name = k.func.__module__, k.func.__name__
        if getattr(sys.modules.get(module), name, None) is not k:
            raise UnsupportedStep(
                f"stage {k.key} is not a top-level name of its module {module}: it cannot be imported"
            )


def _import(prefix: str, text: str):
    name = f"{prefix}_{hashlib.sha256(text.encode()).hexdigest()[:16]}"
    if name in sys.modules:
        return sys.modules[name]
    path = write_generated(cache_root() / "persistent" / f"{name}.py", text)
    spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    spec.loader.exec_module(module)
    return module


# ---------------------------------------------------------------------------- 3. the kernel
def _scalar_name(t) -> str:
    for name in ("float16", "float32", "float64", "int8", "int16", "int32", "int64", "uint8", "uint16", "uint32"):
        if t is getattr(wp, name):
            return f"wp.{name}"
    if t is wp.uint64:
        return "wp.uint64"
    if t is wp.bool:
        return "wp.bool"
    raise UnsupportedStep(f"scalar type {t}")


def _flat_fields(t) -> list | None:
    """[(name, annotation)] of struct type ``t`` when every field is an array or a plain scalar, else None."""
    fields = inspect.get_annotations(t.cls)
    plain = (int, float, wp.int32, wp.float32, wp.float64)
    if fields and all(isinstance(a, wp.array) or a in plain for a in fields.values()):
        return list(fields.items())
    return None


def _is_float(t) -> bool:
    return t in (wp.float16, wp.float32, wp.float64)


def _composite(t) -> tuple[str, tuple[int, ...], type] | None:
    """(kind, shape, scalar type) of a Warp vector, matrix or quaternion type, else None, through Warp's
    public API (which has no accessor for them): the element count and a zero instance's row and
    NumPy scalar type."""
    types = wp.types
    kind = next((k for k, test in (("vec", types.type_is_vector), ("mat", types.type_is_matrix)) if test(t)), None)
    kind = kind or ("quat" if types.type_is_quaternion(t) else None)
    if kind is None:
        return None
    zero, size = t(), types.type_size(t)
    shape = (size // len(zero[0]), len(zero[0])) if kind == "mat" else (size,)
    return kind, shape, wp.dtype_from_numpy(np.asarray(zero).dtype)


class _Generator:
    """Writes the kernel source and fills the tables (P: uint64 pointers, I: int32, F: float64)."""

    def __init__(self, profile: bool = False, struct_at_use: bool = False) -> None:
        self.profile = profile
        self.struct_at_use = struct_at_use  # struct arguments read at each use (CUDA) or once at the top
        self.sites: list[str] = ["step start"]  # profiling: what ends at each clock site
        self.types: dict[str, str] = {}  # type expression -> alias
        self.imports: list[str] = []
        self.structs: list = []  # instances, deduplicated by identity
        self.struct_classes: list = []  # their Warp struct types
        self.struct_types: list[str] = []  # the aliases of those in the generated text
        self.kernel_aliases: dict = {}
        self.P: list[int] = []
        self.I: list[int] = []
        self.F: list[float] = []
        self.keep: list = []  # every recorded array, kept alive as long as the kernel can read it

    # ---- names
    def type_alias(self, t) -> str:
        if wp.types.type_is_struct(t):
            expr = f"{t.cls.__module__}:{t.cls.__qualname__}"
            if expr not in self.types:
                alias = self.types[expr] = f"_T{len(self.types)}"
                self.imports.append(f"from {t.cls.__module__} import {t.cls.__qualname__} as {alias}")
            return self.types[expr]
        kind, shape, comp = _composite(t) or (None, (), None)
        if kind == "vec":
            expr = f"wp.types.vector(length={shape[0]}, dtype={_scalar_name(comp)})"
        elif kind == "mat":
            expr = f"wp.types.matrix(shape={shape}, dtype={_scalar_name(comp)})"
        elif kind == "quat":
            expr = f"wp.types.quaternion(dtype={_scalar_name(comp)})"
        else:
            expr = _scalar_name(t)
        if expr not in self.types:
            self.types[expr] = f"_T{len(self.types)}"
        return self.types[expr]

    def kernel_alias(self, kernel) -> str:
        if kernel not in self.kernel_aliases:
            n = len(self.kernel_aliases)
            alias = self.kernel_aliases[kernel] = f"_k{n}"
            self.imports.append(f"from {kernel.func.__module__} import {kernel.func.__name__} as _K{n}")
            self.imports.append(f"{alias} = _K{n}.stage")
        return self.kernel_aliases[kernel]


class _StepWriter:
    """The code of one step (relative table offsets) and its table entries.  Local names carry ``@@``,
    replaced by the number of the step's code variant."""

    def __init__(self, gen: _Generator) -> None:
        self.gen = gen
        self.P: list[int] = []
        self.I: list[int] = []
        self.F: list[float] = []
        self.lines: list[str] = []
        self.sites: list[str] = []  # profiling: labels of this step's clock sites, in code order
        self.uid = 0  # local names, numbered per step so that steps of one structure share their code

    def fresh(self) -> int:
        self.uid += 1
        return self.uid

    def p(self, value: int) -> str:
        self.P.append(int(value))
        return f"_P[_bp + {len(self.P) - 1}]"

    def i(self, value: int) -> str:
        value = int(value)
        if not -(2**31) <= value < 2**31:
            raise UnsupportedStep(f"integer argument {value} does not fit int32")
        self.I.append(value)
        return f"_I[_bi + {len(self.I) - 1}]"

    def f(self, value: float) -> str:
        self.F.append(float(value))
        return f"_F[_bf + {len(self.F) - 1}]"

    def emit(self, depth: int, line: str) -> None:
        self.lines.append("    " * depth + line)

    # ---- values
    def array(self, depth: int, value, dtype, ndim: int) -> str:
        if value is None:
            ptr, shape = 0, (0,) * ndim
        else:
            if not isinstance(value, wp.array):
                raise UnsupportedStep(f"argument of type {type(value).__name__} where an array is expected")
            if not value.is_contiguous:
                raise UnsupportedStep("a non-contiguous array argument")
            if value.ndim != ndim:
                raise UnsupportedStep(f"an array of {value.ndim} dimensions where {ndim} are declared")
            ptr, shape = (value.ptr or 0), value.shape
            self.gen.keep.append(value)
        u = self.fresh()
        dims = ", ".join(self.i(s) for s in shape)
        self.emit(depth, f"_a@@_{u} = wp.array(ptr={self.p(ptr)}, shape=({dims},), dtype={self.gen.type_alias(dtype)})")
        return f"_a@@_{u}"

    def flat_struct(self, depth: int, value, t) -> str:
        """A struct of arrays and plain scalars, built in the kernel from its fields' table entries, as plain
        arguments are (on sm_90 the seed case's kernel then spills 8 B less than with the struct read from
        its per-world array; every struct built so, MacGrid's 54 numbers too, tripled them: 572 -> 1 904 B)."""
        fields = [
            (n, self.array(depth, getattr(value, n), a.dtype, a.ndim) if isinstance(a, wp.array) else
             self.scalar(getattr(value, n), _PYTHON_SCALARS.get(a, a)))
            for n, a in _flat_fields(t)
        ]  # fmt: skip
        u = self.fresh()
        self.emit(depth, f"_s@@_{u} = {self.gen.type_alias(t)}()")
        for name, expr in fields:
            self.emit(depth, f"_s@@_{u}.{name} = {expr}")
        return f"_s@@_{u}"

    def scalar(self, value, t) -> str:
        if wp.types.type_is_struct(t):
            k = next((k for k, s in enumerate(self.gen.structs) if s is value), None)
            if k is None:
                self.gen.structs.append(value)
                self.gen.struct_classes.append(t)
                self.gen.struct_types.append(self.gen.type_alias(t))
                k = len(self.gen.structs) - 1
            # on CUDA read where it is used: copied whole into a local at the kernel's top, a struct held
            # live across the step loop doubled ptxas's spill stores on sm_90 (528 -> 1 216 B; at use 572);
            # on the CPU the copy at the top is the faster (a struct copied at every call costs time there)
            return f"_S{k}[_block]" if self.gen.struct_at_use else f"_st{k}"
        alias = self.gen.type_alias(t)
        composite = _composite(t)
        if composite is not None:
            _kind, shape, comp = composite
            cname = self.gen.type_alias(comp)
            flat = np.asarray(value, dtype=np.float64 if _is_float(comp) else np.int64).ravel()
            if flat.size != int(np.prod(shape)):
                raise UnsupportedStep(f"a {t.__name__} argument with {flat.size} components")
            parts = [f"{cname}({self.f(c) if _is_float(comp) else self.i(c)})" for c in flat]
            return f"{alias}({', '.join(parts)})"
        if t is wp.bool:
            return f"({self.i(bool(value))} != 0)"
        if _is_float(t):
            return f"{alias}({self.f(value)})"
        if t is wp.uint64:
            return self.p(value)
        return f"{alias}({self.i(value)})"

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

    # Each part_*: (label, index count expression, body(depth, index expression) emitting one index's work);
    # the tables' entries of the operation are taken (and its arrays' lines emitted) when it is called.
    def part_launch(self, depth: int, op: Launch):
        kernel = op.kernel
        params = list(inspect.signature(kernel.func).parameters.values())  # (annotations: Warp types)
        if len(params) != len(op.args):
            raise UnsupportedStep(f"kernel {kernel.key}: {len(op.args)} arguments for {len(params)} parameters")
        self.emit(depth, f"# {kernel.key}")  # (its size is in the tables: worlds of other sizes share the code)
        args = []
        for param, value in zip(params, op.args, strict=True):
            t = _PYTHON_SCALARS.get(param.annotation, param.annotation)
            if isinstance(t, wp.array):
                args.append(self.array(depth, value, t.dtype, t.ndim))
            elif wp.types.is_array(t):
                raise UnsupportedStep(f"kernel {kernel.key}: parameter {param.name} of type {t}")
            elif wp.types.type_is_struct(t) and _flat_fields(t):
                args.append(self.flat_struct(depth, value, t))
            else:
                args.append(self.scalar(value, t))
        ndim = kernel.indices
        u = self.fresh()
        dims = [self.i(d) for d in op.dim]
        if ndim not in (0, 1, len(dims)):
            raise UnsupportedStep(f"kernel {kernel.key} unpacks {ndim} indices from a {len(dims)}-d launch")
        self.emit(depth, f"_n@@_{u} = {' * '.join(dims)}")
        alias = self.gen.kernel_alias(kernel)

        def body(d: int, x: str) -> None:
            index = [x][:ndim]
            if ndim > 1:  # row-major unravel, the last index fastest (as wp.tid())
                index = []
                self.emit(d, f"_r@@_{u}_0 = {x}")
                rest = f"_r@@_{u}_0"
                for k in range(ndim - 1, 0, -1):
                    self.emit(d, f"_i@@_{u}_{k} = {rest} % {dims[k]}")
                    self.emit(d, f"_r@@_{u}_{k} = {rest} // {dims[k]}")
                    index.insert(0, f"_i@@_{u}_{k}")
                    rest = f"_r@@_{u}_{k}"
                index.insert(0, rest)
            self.emit(d, f"{alias}({', '.join(index + args)})")

        return kernel.key, f"_n@@_{u}", body

    def _flat(self, depth: int, array) -> str:
        return self.array(depth, array.flatten() if array.ndim > 1 else array, array.dtype, 1)

    def _zero_of(self, dtype) -> str:
        alias = self.gen.type_alias(dtype)
        return f"{alias}()" if _composite(dtype) else f"{alias}(0)"

    def part_zero(self, depth: int, op: Zero):
        self.emit(depth, "# zero_()")
        a, zero = self._flat(depth, op.array), self._zero_of(op.array.dtype)
        return "zero_()", self.i(op.array.size), lambda d, x: self.emit(d, f"{a}[{x}] = {zero}")

    def part_fill(self, depth: int, op: Fill):
        self.emit(depth, "# fill_()")
        a, u = self._flat(depth, op.array), self.fresh()
        self.emit(depth, f"_v@@_{u} = {self.scalar(op.value, op.array.dtype)}")
        return "fill_()", self.i(op.array.size), lambda d, x: self.emit(d, f"{a}[{x}] = _v@@_{u}")

    def part_copy(self, depth: int, op: Copy):
        if op.dest.dtype is not op.src.dtype and op.dest.dtype != op.src.dtype:
            raise UnsupportedStep("wp.copy between arrays of different types")
        if op.dest_offset + op.count > op.dest.size or op.src_offset + op.count > op.src.size:
            raise UnsupportedStep("wp.copy out of the arrays' bounds")
        self.emit(depth, "# wp.copy")
        dst, src = self._flat(depth, op.dest), self._flat(depth, op.src)
        do, so = self.i(op.dest_offset), self.i(op.src_offset)
        return "wp.copy", self.i(op.count), lambda d, x: self.emit(d, f"{dst}[{do} + {x}] = {src}[{so} + {x}]")

    def _flag(self, depth: int, condition) -> tuple[str, str]:
        if condition.dtype is not wp.int32 or condition.size < 1:
            raise UnsupportedStep("a conditional whose flag is not an int32 array")
        a, u = self._flat(depth, condition), self.fresh()
        return a, f"_c@@_{u}"

    def op_if(self, depth: int, op: If) -> None:
        self.emit(depth, "# wp.capture_if")
        a, c = self._flag(depth, op.condition)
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
        a, c = self._flag(depth, op.condition)
        self.emit(depth, f"{c} = {a}[0]")
        self.barrier(depth, "capture_while flag")
        self.emit(depth, f"while {c} != 0:")
        self.ops(depth + 1, op.body)
        self.emit(depth + 1, f"{c} = {a}[0]")
        self.barrier(depth + 1, "capture_while flag")


def _kernels(ops: list, out: dict) -> dict:
    for op in ops:
        if isinstance(op, Launch):
            out.setdefault(op.kernel, None)
        elif isinstance(op, If):
            _kernels(op.on_true, out)
            _kernels(op.on_false, out)
        elif isinstance(op, While):
            _kernels(op.body, out)
    return out


class _WorldPlan:
    """One world's period of steps, written out: the kernel's step bodies (the same text for every world
    of one step structure) and the world's own tables and struct arguments."""

    def __init__(self, steps: list[list], gen: _Generator, period: int) -> None:
        variants: dict[str, int] = {}
        header: list[int] = []
        bodies: list[str] = []
        for ops in steps:
            w = _StepWriter(gen)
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
            tuple(gen.imports),
            tuple(gen.types.items()),
            tuple(gen.struct_types),
            len(self.P),
            len(self.I),
            len(self.F),
        )


def _plan_worlds(worlds, period, profile, struct_at_use=False) -> list:
    """A :class:`_WorldPlan` per world (``launch_steps`` callables)."""
    recorded = [record(f, period) for f in worlds]
    kernels: dict = {}
    for steps in recorded:
        _kernels([op for s in steps for op in s], kernels)
    _check_stages(kernels)
    return [_WorldPlan(steps, _Generator(profile, struct_at_use), period) for steps in recorded]


def batched_steps(worlds, period: int, device, block_dim: int) -> list[tuple[list[int], PersistentSteps]]:
    """The worlds (``launch_steps`` callables) as one :class:`PersistentSteps` per step structure:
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

    ``launch_steps(count, first)`` launches steps ``first .. first + count - 1`` (the period's
    pattern of launches repeats every ``period`` steps); a list of such callables makes a batch of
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
        launch_steps,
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
        worlds = list(launch_steps) if isinstance(launch_steps, list | tuple) else [launch_steps]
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
            "# Do not edit; it is written from the recorded launches of Simulation.launch_steps.\n"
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
        self.module = _import("_warpdem_persistent", text)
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
