"""Source text from a step's program: what the persistent step kernel (:mod:`warpdem.persistent`) is
written from.

A step is a list of operations (``Simulation.program``; :func:`warpdem.ops.record`: one list per
step).  A :class:`StepWriter` turns one operation into Warp source that reads its arguments from
three device tables (``_P`` uint64 pointers, ``_I`` int32, ``_F`` float64) at offsets ``_bp``,
``_bi``, ``_bf`` of a world's own entries, and appends those entries; a :class:`Generator` holds
what the operations of a world share (imports, type aliases, struct arguments).  Every launched
kernel is a stage (:mod:`warpdem.kernels.stage`): the text calls its ``wp.func`` for one index.
"""

from __future__ import annotations

import functools
import hashlib
import importlib.util
import inspect
import sys

import numpy as np
import warp as wp

from .ops import PYTHON_SCALARS, Copy, Fill, If, Launch, UnsupportedStep, While, Zero
from .precision import cache_root, write_generated

# ---------------------------------------------------------------------------- 2. the stages


def check_stages(kernels) -> None:
    """Every launched kernel is a stage the generated kernel can import (from its module, by its name)."""
    for k in kernels:
        if getattr(k, "stage", None) is None:
            raise UnsupportedStep(f"kernel {k.key} is not a stage (warpdem.kernels.stage): it has no function to call")
        module, name = k.func.__module__, k.func.__name__
        if getattr(sys.modules.get(module), name, None) is not k:
            raise UnsupportedStep(
                f"stage {k.key} is not a top-level name of its module {module}: it cannot be imported"
            )


def import_generated(prefix: str, text: str):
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
@functools.cache
def scalar_name(t) -> str:
    for name in ("float16", "float32", "float64", "int8", "int16", "int32", "int64", "uint8", "uint16", "uint32"):
        if t is getattr(wp, name):
            return f"wp.{name}"
    if t is wp.uint64:
        return "wp.uint64"
    if t is wp.bool:
        return "wp.bool"
    raise UnsupportedStep(f"scalar type {t}")


def flat_fields(t) -> list | None:
    """[(name, annotation)] of struct type ``t`` when every field is an array or a plain scalar, else None."""
    fields = inspect.get_annotations(t.cls)
    plain = (int, float, wp.int32, wp.float32, wp.float64)
    if fields and all(isinstance(a, wp.array) or a in plain for a in fields.values()):
        return list(fields.items())
    return None


def is_float(t) -> bool:
    return t in (wp.float16, wp.float32, wp.float64)


@functools.cache  # (a type's answer never changes; the writers ask it for every argument of every world)
def composite(t) -> tuple[str, tuple[int, ...], type] | None:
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


@functools.cache
def type_expression(t) -> str:
    """Warp type ``t`` as the text that makes it ("module:name" for a struct, imported by that name)."""
    if wp.types.type_is_struct(t):
        return f"{t.cls.__module__}:{t.cls.__qualname__}"
    kind, shape, comp = composite(t) or (None, (), None)
    if kind == "vec":
        return f"wp.types.vector(length={shape[0]}, dtype={scalar_name(comp)})"
    if kind == "mat":
        return f"wp.types.matrix(shape={shape}, dtype={scalar_name(comp)})"
    if kind == "quat":
        return f"wp.types.quaternion(dtype={scalar_name(comp)})"
    return scalar_name(t)


class Generator:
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
        self.keep: list = []  # every array of the program, kept alive as long as the kernel can read it

    # ---- names
    def names(self) -> tuple:
        """Every name the written text uses (imports, type aliases, struct types): part of what makes two
        worlds' code the same."""
        return tuple(self.imports), tuple(self.types.items()), tuple(self.struct_types)

    def type_alias(self, t) -> str:
        expr = type_expression(t)
        alias = self.types.get(expr)
        if alias is None:
            alias = self.types[expr] = f"_T{len(self.types)}"
            if ":" in expr:  # a struct: imported from its module
                module, name = expr.split(":")
                self.imports.append(f"from {module} import {name} as {alias}")
        return alias

    def kernel_alias(self, kernel) -> str:
        if kernel not in self.kernel_aliases:
            n = len(self.kernel_aliases)
            alias = self.kernel_aliases[kernel] = f"_k{n}"
            self.imports.append(f"from {kernel.func.__module__} import {kernel.func.__name__} as _K{n}")
            self.imports.append(f"{alias} = _K{n}.stage")
        return self.kernel_aliases[kernel]


class StepWriter:
    """The code of one step (relative table offsets) and its table entries.  Local names carry ``@@``,
    replaced by the number of the step's code variant."""

    def __init__(self, gen: Generator) -> None:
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
             self.scalar(getattr(value, n), PYTHON_SCALARS.get(a, a)))
            for n, a in flat_fields(t)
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
        parts_of = composite(t)
        if parts_of is not None:
            _kind, shape, comp = parts_of
            cname = self.gen.type_alias(comp)
            flat = np.asarray(value, dtype=np.float64 if is_float(comp) else np.int64).ravel()
            if flat.size != int(np.prod(shape)):
                raise UnsupportedStep(f"a {t.__name__} argument with {flat.size} components")
            parts = [f"{cname}({self.f(c) if is_float(comp) else self.i(c)})" for c in flat]
            return f"{alias}({', '.join(parts)})"
        if t is wp.bool:
            return f"({self.i(bool(value))} != 0)"
        if is_float(t):
            return f"{alias}({self.f(value)})"
        if t is wp.uint64:
            return self.p(value)
        return f"{alias}({self.i(value)})"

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
            t = PYTHON_SCALARS.get(param.annotation, param.annotation)
            if isinstance(t, wp.array):
                args.append(self.array(depth, value, t.dtype, t.ndim))
            elif wp.types.is_array(t):
                raise UnsupportedStep(f"kernel {kernel.key}: parameter {param.name} of type {t}")
            elif wp.types.type_is_struct(t) and flat_fields(t):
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

    def flat(self, depth: int, array) -> str:
        return self.array(depth, array.flatten() if array.ndim > 1 else array, array.dtype, 1)

    def zero_of(self, dtype) -> str:
        alias = self.gen.type_alias(dtype)
        return f"{alias}()" if composite(dtype) else f"{alias}(0)"

    def part_zero(self, depth: int, op: Zero):
        self.emit(depth, "# zero_()")
        a, zero = self.flat(depth, op.array), self.zero_of(op.array.dtype)
        return "zero_()", self.i(op.array.size), lambda d, x: self.emit(d, f"{a}[{x}] = {zero}")

    def part_fill(self, depth: int, op: Fill):
        self.emit(depth, "# fill_()")
        a, u = self.flat(depth, op.array), self.fresh()
        self.emit(depth, f"_v@@_{u} = {self.scalar(op.value, op.array.dtype)}")
        return "fill_()", self.i(op.array.size), lambda d, x: self.emit(d, f"{a}[{x}] = _v@@_{u}")

    def part_copy(self, depth: int, op: Copy):
        if op.dest.dtype is not op.src.dtype and op.dest.dtype != op.src.dtype:
            raise UnsupportedStep("wp.copy between arrays of different types")
        if op.dest_offset + op.count > op.dest.size or op.src_offset + op.count > op.src.size:
            raise UnsupportedStep("wp.copy out of the arrays' bounds")
        self.emit(depth, "# wp.copy")
        dst, src = self.flat(depth, op.dest), self.flat(depth, op.src)
        do, so = self.i(op.dest_offset), self.i(op.src_offset)
        return "wp.copy", self.i(op.count), lambda d, x: self.emit(d, f"{dst}[{do} + {x}] = {src}[{so} + {x}]")

    def flag(self, depth: int, condition) -> tuple[str, str]:
        if condition.dtype is not wp.int32 or condition.size < 1:
            raise UnsupportedStep("a conditional whose flag is not an int32 array")
        a, u = self.flat(depth, condition), self.fresh()
        return a, f"_c@@_{u}"


def kernels_of(ops: list, out: dict) -> dict:
    for op in ops:
        if isinstance(op, Launch):
            out.setdefault(op.kernel, None)
        elif isinstance(op, If):
            kernels_of(op.on_true, out)
            kernels_of(op.on_false, out)
        elif isinstance(op, While):
            kernels_of(op.body, out)
    return out
