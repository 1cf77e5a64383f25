"""Many steps in one kernel launch, for tiny scenes: the persistent step kernel.

Why.  The seed's case is 10^6 steps of 81 particles on 25 cells.  Each step is ~20 kernel launches
(and a conditional and a loop node); in a captured CUDA graph every node still costs 2-4 us of
launch latency and ramp-up, so the step costs ~90 us on an H200 however little work it holds
(``docs/notes/step.md``).  Here one thread block runs the same launches one after another,
for a whole stretch of steps, with a barrier (:func:`warpdem.kernels.block.block_sync`) where a
launch boundary was.  No launch, no host round-trip, no graph node inside the stretch.

How -- the physics stays written once.  Nothing here knows what a step does:

1. *Record.*  ``Simulation.launch_steps`` is run for one period of steps with ``wp.launch``,
   ``wp.copy``, ``array.zero_``/``fill_``, ``wp.capture_if`` and ``wp.capture_while`` intercepted
   (nothing runs).  That gives the step's operations with their arguments; both branches of a
   conditional and the body of a device-side loop are recorded too.
2. *Twin functions.*  Each recorded kernel gets a ``wp.func`` twin generated from its own source:
   the same body, with ``wp.tid()`` replaced by index parameters (``<cache>/persistent/``).
3. *One kernel.*  A generated kernel walks the recorded operations: a launch of dimension n becomes
   ``for x in range(lane, n, block_dim)`` around the twin, then a barrier; a conditional reads its
   flag, waits, and branches (every lane takes the same branch); a ``capture_while`` becomes a
   ``while`` on its flag.  Arguments are not baked into the source: array pointers and shapes,
   scalars and launch dimensions sit in three device tables, so the kernel compiles once per step
   *structure* and block size (``__launch_bounds__``; cached by Warp), not per scene.  Steps of one
   period with the same structure (e.g. the two parities of the contact-history buffers) share their
   code and differ by table offsets.

Order of work on the CPU: without ``wp.config.enable_cpu_blocks`` a block has one lane and the
kernel runs every launch's indices in order, exactly as the captured graph does, so the two are
bit-identical.  With CPU blocks (fibers run in lane order) and ``block_dim`` >= every launch's
size, index i is lane i and the order is again the serial one.  On CUDA, atomics then accumulate
in another order, as they do across launches anyway.
"""

from __future__ import annotations

import ast
import hashlib
import importlib.util
import inspect
import logging
import sys
import textwrap

import numpy as np
import warp as wp

from .errors import SimulationError
from .precision import cache_root, write_generated

log = logging.getLogger("warpdem")


class UnsupportedStep(SimulationError):
    """The step does something the persistent kernel cannot replay (named in the message)."""


# ---------------------------------------------------------------------------- 1. recording
class _Launch:
    def __init__(self, kernel, dim, args):
        self.kernel, self.dim, self.args = kernel, dim, args


class _Zero:
    def __init__(self, array):
        self.array = array


class _Fill:
    def __init__(self, array, value):
        self.array, self.value = array, value


class _Copy:
    def __init__(self, dest, src, dest_offset, src_offset, count):
        self.dest, self.src, self.dest_offset, self.src_offset, self.count = dest, src, dest_offset, src_offset, count


class _If:
    def __init__(self, condition, on_true, on_false):
        self.condition, self.on_true, self.on_false = condition, on_true, on_false


class _While:
    def __init__(self, condition, body):
        self.condition, self.body = condition, body


class _Recorder:
    """Intercepts Warp's launch-like calls (nothing runs) and collects them as operations."""

    def __init__(self) -> None:
        self.stack: list[list] = [[]]

    def _add(self, op) -> None:
        self.stack[-1].append(op)

    def _nested(self, fn) -> list:
        self.stack.append([])
        try:
            if fn is not None:
                if not callable(fn):
                    raise UnsupportedStep("a conditional node with a pre-captured graph body")
                fn()
        finally:
            ops = self.stack.pop()
        return ops

    def __enter__(self):
        rec = self
        self._saved = {
            name: getattr(wp, name)
            for name in ("launch", "launch_tiled", "copy", "capture_if", "capture_while", "synchronize")
        }
        self._saved_methods = {name: getattr(wp.array, name) for name in ("zero_", "fill_", "assign", "numpy")}

        def launch(kernel, dim, inputs=(), outputs=(), *args, **kwargs):
            if kwargs.get("adjoint"):
                raise UnsupportedStep(f"adjoint launch of {kernel.key}")
            if kwargs.get("block_dim") or kwargs.get("max_blocks"):
                raise UnsupportedStep(f"launch of {kernel.key} with a block size of its own")
            dims = (int(dim),) if np.isscalar(dim) else tuple(int(d) for d in dim)
            rec._add(_Launch(kernel, dims, [*inputs, *outputs]))

        def copy(dest, src, dest_offset=0, src_offset=0, count=0, stream=None):
            rec._add(_Copy(dest, src, int(dest_offset), int(src_offset), int(count) or int(src.size)))

        def capture_if(condition, on_true=None, on_false=None, stream=None, **kwargs):
            if kwargs:
                raise UnsupportedStep(f"wp.capture_if with arguments {sorted(kwargs)}")
            rec._add(_If(condition, rec._nested(on_true), rec._nested(on_false)))

        def capture_while(condition, while_body, stream=None, **kwargs):
            if kwargs:
                raise UnsupportedStep(f"wp.capture_while with arguments {sorted(kwargs)}")
            rec._add(_While(condition, rec._nested(while_body)))

        def refuse(name):
            def f(*a, **k):
                raise UnsupportedStep(f"the step calls {name}, which the persistent kernel cannot replay")

            return f

        wp.launch, wp.copy, wp.capture_if, wp.capture_while = launch, copy, capture_if, capture_while
        wp.launch_tiled, wp.synchronize = refuse("wp.launch_tiled"), refuse("wp.synchronize")
        wp.array.zero_ = lambda a: rec._add(_Zero(a))
        wp.array.fill_ = lambda a, value: rec._add(_Fill(a, value))
        wp.array.assign, wp.array.numpy = refuse("array.assign"), refuse("array.numpy")
        return self

    def __exit__(self, *exc) -> None:
        for name, f in self._saved.items():
            setattr(wp, name, f)
        for name, f in self._saved_methods.items():
            setattr(wp.array, name, f)


def record(launch_steps, count: int) -> list[list]:
    """The operations of steps 0 .. count - 1, one list per step (``launch_steps(count, first)`` launches)."""
    steps = []
    for k in range(count):
        with _Recorder() as rec:
            launch_steps(1, k)
        steps.append(rec.stack[0])
    return steps


# ---------------------------------------------------------------------------- 2. twin functions
def _is_tid(node) -> bool:
    return (
        isinstance(node, ast.Call)
        and not node.args
        and isinstance(node.func, ast.Attribute)
        and node.func.attr == "tid"
        and isinstance(node.func.value, ast.Name)
        and node.func.value.id == "wp"
    )


class _TidToParameters(ast.NodeTransformer):
    """``i = wp.tid()`` -> ``i = _t0``; ``i, j, k = wp.tid()`` -> ``i = _t0; j = _t1; k = _t2``."""

    def __init__(self) -> None:
        self.ndim = None

    def visit_Assign(self, node):
        if _is_tid(node.value):
            target = node.targets[0]
            names = target.elts if isinstance(target, ast.Tuple) else [target]
            if self.ndim not in (None, len(names)):
                raise UnsupportedStep("wp.tid() unpacked into different numbers of indices in one kernel")
            self.ndim = len(names)
            return [ast.Assign(targets=[t], value=ast.Name(id=f"_t{k}", ctx=ast.Load())) for k, t in enumerate(names)]
        return self.generic_visit(node)

    def visit_Call(self, node):
        if _is_tid(node):
            if self.ndim not in (None, 1):
                raise UnsupportedStep("wp.tid() used both as one index and as several")
            self.ndim = 1
            return ast.Name(id="_t0", ctx=ast.Load())
        return self.generic_visit(node)


def _function_def(func) -> ast.FunctionDef | None:
    """The ``def`` of a kernel's or wp.func's Python function, parsed from its source."""
    fn = ast.parse(textwrap.dedent(inspect.getsource(func))).body[0]
    return fn if isinstance(fn, ast.FunctionDef) else None


def _twin(kernel, inline: bool | None = None) -> tuple[str, str, set[str], int]:
    """(function name, source of the wp.func twin, global names it uses, index count) of ``kernel``;
    ``inline``: Warp's inline hint of the twin (None: the compiler decides)."""
    func = kernel.func
    if func.__closure__:
        raise UnsupportedStep(f"kernel {kernel.key} is built in a closure; its twin would lose the closure")
    fn = _function_def(func)
    if fn is None:
        raise UnsupportedStep(f"kernel {kernel.key}: unexpected source")
    tid = _TidToParameters()
    fn.body = [tid.visit(s) for s in fn.body]
    fn.body = [s for b in fn.body for s in (b if isinstance(b, list) else [b])]
    ndim = tid.ndim or 1
    fn.name = f"{func.__name__}__twin"
    decorator = ast.Attribute(value=ast.Name(id="wp", ctx=ast.Load()), attr="func", ctx=ast.Load())
    if inline is not None:
        decorator = ast.Call(func=decorator, args=[], keywords=[ast.keyword(arg="inline", value=ast.Constant(inline))])
    fn.decorator_list = [decorator]
    index = [ast.arg(arg=f"_t{k}", annotation=ast.Name(id="int", ctx=ast.Load())) for k in range(ndim)]
    fn.args.args = index + fn.args.args
    used = {n.id for n in ast.walk(fn) if isinstance(n, ast.Name)}
    names = {n for n in used if n in func.__globals__ and n != "wp"}
    return fn.name, ast.unparse(ast.fix_missing_locations(fn)), names, ndim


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


def _twin_modules(kernels, inline: bool | None = None) -> dict:
    """{kernel: (module, twin name, index count)}: one generated module per source module."""
    by_module: dict[str, list] = {}
    for k in kernels:
        by_module.setdefault(k.func.__module__, []).append(k)
    out = {}
    for modname in sorted(by_module):
        ks = sorted(by_module[modname], key=lambda k: k.func.__name__)
        twins = [_twin(k, inline) for k in ks]
        names = sorted(set().union(*(t[2] for t in twins)))
        header = (
            f"# Generated by warpdem.persistent from {modname}: wp.func twins of its kernels (wp.tid() -> _t0..).\n"
            "# Do not edit; edit the kernels.\n"
            "import warp as wp\n"
        )
        imports = "".join(f"from {modname} import {n}\n" for n in names)
        text = header + imports + "\n\n" + "\n\n\n".join(t[1] for t in twins) + "\n"
        module = _import("_warpdem_twins_" + modname.rsplit(".", 1)[-1], text)
        for k, t in zip(ks, twins, strict=True):
            out[k] = (module, t[0], t[3])
    return out


# ---------------------------------------------------------------------------- 3. what an operation touches
#: builtins of ``wp`` whose first argument they write (an array's element or its address)
_WRITING_BUILTINS = ("atomic_", "tile_store", "tile_atomic", "address", "array_store")
#: Python names a kernel may call that read their arguments only
_READING_NAMES = frozenset({"len", "range", "int", "float", "bool", "min", "max", "abs", "round"})
#: expressions whose value is computed from the parameters (bound or returned: a read), views aside
_COMPUTED = (ast.Subscript, ast.Call, ast.BinOp, ast.UnaryOp, ast.Compare, ast.Constant)


def _callee_functions(node, glob):
    """The Python functions a call's name may run (a set: a wp.func and its overloads), "read" for a
    builtin that only reads, "write-first" for one that writes its first argument, None when unknown."""
    if isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name) and node.value.id == "wp":
        return "write-first" if node.attr.startswith(_WRITING_BUILTINS) else "read"
    if not isinstance(node, ast.Name):
        return None
    if node.id in _READING_NAMES and node.id not in glob:
        return "read"
    f = glob.get(node.id)
    if isinstance(f, type) or isinstance(f, wp._src.codegen.Struct):
        return "read"  # a vector, matrix or struct constructor
    if isinstance(f, wp._src.context.Function):
        if f.is_builtin():
            return "write-first" if f.key.startswith(_WRITING_BUILTINS) else "read"
        funcs = {f.func} | {o.func for o in getattr(f, "user_overloads", {}).values()}
        return funcs if None not in funcs else None
    return None


def _root(node):
    """The name at the root of ``a``, ``a.f``, ``a[i]``, ``a.f[i]``, ``a[i].f`` (None otherwise)."""
    while isinstance(node, (ast.Attribute, ast.Subscript)):
        node = node.value
    return node.id if isinstance(node, ast.Name) else None


_ACCESS_CACHE: dict = {}


def _parameter_access(func) -> dict[str, tuple[bool, bool]]:
    """{parameter: (read, written)} of a kernel's or wp.func's Python function, from its source:
    written where it is the target (or part of one) of an assignment, the first argument of a
    writing builtin (``wp.atomic_add``, ...), an argument that a called wp.func writes, or used in
    any way this cannot follow (bound to another name, also as a view ``a[i]`` of fewer indices than
    its dimensions, returned, passed to an unknown callee).
    Conservative: what is not proven read-only counts as written."""
    if func in _ACCESS_CACHE:
        return _ACCESS_CACHE[func]
    fn = _function_def(func)
    if fn is None:
        raise UnsupportedStep(f"{func.__qualname__}: unexpected source")
    params = [a.arg for a in fn.args.args]
    access = {p: [False, False] for p in params}
    _ACCESS_CACHE[func] = {p: (True, True) for p in params}  # recursion: assume the worst
    glob = func.__globals__

    def mark(name, read=False, write=False):
        if name in access:
            access[name][0] |= read
            access[name][1] |= write

    types = getattr(func, "__annotations__", {})

    def ndim(node) -> int:
        """Dimensions of the array a parameter (or a struct parameter's field) is; 0: no array or not known."""
        if isinstance(node, ast.Name):
            t = types.get(node.id)
        elif isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name):
            t = getattr(getattr(types.get(node.value.id), "vars", {}).get(node.attr), "type", None)
        else:
            return 0
        return int(getattr(t, "ndim", 0) or 0)

    def computed(value) -> bool:
        """A value computed from the parameters, not an alias of one.  ``a[i]`` of an array of more
        dimensions than indices, or with a slice, is a view of ``a``: an alias a write goes through."""
        if not isinstance(value, _COMPUTED):
            return False
        if isinstance(value, ast.Subscript):
            index = value.slice.elts if isinstance(value.slice, ast.Tuple) else [value.slice]
            return not any(isinstance(k, ast.Slice) for k in index) and len(index) >= ndim(value.value)
        return True

    def visit(node, ctx: str):
        """ctx: "load" (a value is read), "store" (written: an assignment target), "escape" (unknown)."""
        if ctx != "load" and not isinstance(node, (ast.Name, ast.Attribute, ast.Subscript)):
            for n in ast.walk(node):  # e.g. ``a if c else b`` bound or passed on: every name in it, both ways
                if isinstance(n, ast.Name):
                    mark(n.id, read=True, write=True)
            return
        if isinstance(node, ast.Name):
            if ctx == "store":
                mark(node.id, write=True)
            elif ctx == "load":
                mark(node.id, read=True)
            else:
                mark(node.id, read=True, write=True)
            return
        if isinstance(node, ast.Attribute):
            if node.attr in ("shape", "ptr") and ctx == "load":
                mark(_root(node.value), read=True)  # metadata of an array
                return
            visit(node.value, ctx)
            return
        if isinstance(node, ast.Subscript):
            visit(node.value, ctx)
            visit(node.slice, "load")
            return
        if isinstance(node, ast.Call):
            callee = _callee_functions(node.func, glob)
            if isinstance(node.func, ast.Attribute) and not (
                isinstance(node.func.value, ast.Name) and node.func.value.id == "wp"
            ):
                visit(node.func.value, "escape")  # a method of a parameter: unknown
            args = list(node.args) + [k.value for k in node.keywords]
            if callee is None:
                for a in args:
                    visit(a, "escape")
                return
            if callee == "read":
                for a in args:
                    visit(a, "load")
                return
            if callee == "write-first":
                for k, a in enumerate(args):
                    if k == 0:
                        visit(a, "store")
                    visit(a, "load")
                return
            for f in callee:
                inner = _parameter_access(f)
                names = list(inner)
                bound = list(zip(names, node.args, strict=False))
                bound += [(k.arg, k.value) for k in node.keywords]
                for pname, a in bound:
                    r, w = inner.get(pname, (True, True))
                    if w:
                        visit(a, "store")
                    if r or not w:
                        visit(a, "load")
            return
        if isinstance(node, ast.Assign):
            for t in node.targets:
                for el in t.elts if isinstance(t, ast.Tuple) else [t]:
                    if isinstance(el, ast.Name):
                        pass  # binding a local name writes no parameter
                    else:
                        visit(el, "store")
            value = node.value
            if computed(value):
                visit(value, "load")  # a value computed from the parameters
            elif isinstance(value, ast.Attribute) and _root(value) not in access:
                visit(value, "load")
            else:
                visit(value, "escape")  # a parameter bound to another name (perhaps through a, b or x if c else y)
            return
        if isinstance(node, ast.AugAssign):
            if not isinstance(node.target, ast.Name):
                visit(node.target, "store")
                visit(node.target, "load")
            visit(node.value, "load")
            return
        if isinstance(node, ast.Return) and node.value is not None:
            value = node.value
            if computed(value):
                visit(value, "load")
            else:
                visit(value, "escape")  # an array returned is an alias the caller may write through
            return
        for child in ast.iter_child_nodes(node):
            visit(child, "load")

    for stmt in fn.body:
        visit(stmt, "load")
    result = {p: (bool(r), bool(w)) for p, (r, w) in access.items()}
    _ACCESS_CACHE[func] = result
    return result


def _ranges(value, out: list) -> None:
    """Byte ranges [start, end) of the arrays in an argument (an array, or a struct's array fields)."""
    if isinstance(value, wp.array):
        if value.ptr:
            out.append((int(value.ptr), int(value.ptr) + int(value.size) * wp.types.type_size_in_bytes(value.dtype)))
        return
    cls = getattr(value, "_cls", None)
    if cls is not None and hasattr(cls, "vars"):
        for name in cls.vars:
            _ranges(getattr(value, name), out)


def touches(op) -> tuple[list, list]:
    """(read, written) byte ranges of a recorded launch, zero_, fill_ or copy."""
    reads: list = []
    writes: list = []
    if isinstance(op, _Launch):
        if any(p.type is wp.uint64 for p in op.kernel.adj.args):  # an address: it may reach any array
            return [(0, 2**64)], [(0, 2**64)]
        access = _parameter_access(op.kernel.func)
        for param, value in zip(op.kernel.adj.args, op.args, strict=True):
            r, w = access.get(param.label, (True, True))
            if r:
                _ranges(value, reads)
            if w:
                _ranges(value, writes)
    elif isinstance(op, (_Zero, _Fill)):
        _ranges(op.array, writes)
    elif isinstance(op, _Copy):
        size = wp.types.type_size_in_bytes(op.src.dtype)
        reads.append((op.src.ptr + op.src_offset * size, op.src.ptr + (op.src_offset + op.count) * size))
        size = wp.types.type_size_in_bytes(op.dest.dtype)
        writes.append((op.dest.ptr + op.dest_offset * size, op.dest.ptr + (op.dest_offset + op.count) * size))
    else:
        raise TypeError(op)
    return reads, writes


def _overlap(a: list, b: list) -> bool:
    return any(s < e2 and s2 < e for s, e in a for s2, e2 in b)


def items(op) -> int:
    """Threads' worth of work of a launch, zero_, fill_ or copy (its index count)."""
    if isinstance(op, _Launch):
        return int(np.prod(op.dim))
    if isinstance(op, (_Zero, _Fill)):
        return int(op.array.size)
    return int(op.count)


#: a group's operations start at multiples of this index (CUDA's warp), so that no warp runs two of them
GROUP_ALIGN = 32


def _aligned(n: int) -> int:
    return -(-n // GROUP_ALIGN) * GROUP_ALIGN


def schedule(ops: list, max_items: int) -> list[list]:
    """The straight run ``ops`` (launches, zero_, fill_, copies; no conditional) in groups that may run
    at once, each group after a barrier: an operation joins the earliest group after every earlier
    operation it depends on -- one that writes what it reads or writes, or reads what it writes
    (:func:`touches`) -- whose index counts, with its own, fit ``max_items`` (the block's lanes, so
    that no thread runs two items where it ran one; each operation from a multiple of
    :data:`GROUP_ALIGN`).  Within a group the recorded order is kept.
    Operations that touch nothing in common commute exactly, so any such order gives the same result."""
    groups: list[list] = []
    sizes: list[int] = []
    placed: list[tuple[int, list, list]] = []  # (group, reads, writes)
    for op in ops:
        r, w = touches(op)
        level = 0
        for g, r2, w2 in placed:
            if _overlap(w2, r) or _overlap(w2, w) or _overlap(r2, w):
                level = max(level, g + 1)
        n = items(op)
        while level < len(groups) and _aligned(sizes[level]) + n > max_items:
            level += 1
        if level == len(groups):
            groups.append([])
            sizes.append(0)
        groups[level].append(op)
        sizes[level] = _aligned(sizes[level]) + n
        placed.append((level, r, w))
    return groups


# ---------------------------------------------------------------------------- 4. the kernel
def _scalar_name(t) -> str:
    for name in ("float16", "float32", "float64", "int8", "int16", "int32", "int64", "uint8", "uint16", "uint32"):
        if t is getattr(wp, name):
            return f"wp.{name}"
    if t is wp.uint64:
        return "wp.uint64"
    if t is wp.bool:
        return "wp.bool"
    raise UnsupportedStep(f"scalar type {t}")


def _is_float(t) -> bool:
    return t in (wp.float16, wp.float32, wp.float64)


class _Generator:
    """Writes the kernel source and fills the tables (P: uint64 pointers, I: int32, F: float64)."""

    def __init__(
        self, twins: dict, profile: bool = False, concurrent: bool = False, group_items: int = 1, reverse_groups=False
    ) -> None:
        self.twins = twins
        self.profile = profile
        self.concurrent = concurrent  # independent operations share a barrier (schedule)
        self.group_items = group_items  # at most this many indices in a group of them
        self.reverse_groups = reverse_groups  # tests: a group's operations in the other order
        self.joint: set[str] = set()  # labels of the groups of more than one operation
        self.sites: list[str] = ["step start"]  # profiling: what ends at each clock site
        self.types: dict[str, str] = {}  # type expression -> alias
        self.imports: list[str] = []
        self.structs: list = []  # instances, deduplicated by identity
        self.struct_types: list[str] = []
        self.kernel_aliases: dict = {}
        self.P: list[int] = []
        self.I: list[int] = []
        self.F: list[float] = []
        self.keep: list = []  # every recorded array, kept alive as long as the kernel can read it

    # ---- names
    def type_alias(self, t) -> str:
        if isinstance(t, wp._src.codegen.Struct):
            expr = f"{t.cls.__module__}:{t.cls.__qualname__}"
            if expr not in self.types:
                alias = self.types[expr] = f"_T{len(self.types)}"
                self.imports.append(f"from {t.cls.__module__} import {t.cls.__qualname__} as {alias}")
            return self.types[expr]
        kind = getattr(t, "_wp_generic_type_str_", None)
        if kind == "vec_t":
            expr = f"wp.types.vector(length={t._length_}, dtype={_scalar_name(t._wp_scalar_type_)})"
        elif kind == "mat_t":
            expr = f"wp.types.matrix(shape={tuple(t._shape_)}, dtype={_scalar_name(t._wp_scalar_type_)})"
        elif kind == "quat_t":
            expr = f"wp.types.quaternion(dtype={_scalar_name(t._wp_scalar_type_)})"
        else:
            expr = _scalar_name(t)
        if expr not in self.types:
            self.types[expr] = f"_T{len(self.types)}"
        return self.types[expr]

    def kernel_alias(self, kernel) -> str:
        if kernel not in self.kernel_aliases:
            module, name, _ndim = self.twins[kernel]
            alias = self.kernel_aliases[kernel] = f"_k{len(self.kernel_aliases)}"
            self.imports.append(f"from {module.__name__} import {name} as {alias}")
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

    def scalar(self, value, t) -> str:
        if isinstance(t, wp._src.codegen.Struct):
            k = next((k for k, s in enumerate(self.gen.structs) if s is value), None)
            if k is None:
                self.gen.structs.append(value)
                self.gen.struct_types.append(self.gen.type_alias(t))
                k = len(self.gen.structs) - 1
            return f"_st{k}"
        alias = self.gen.type_alias(t)
        kind = getattr(t, "_wp_generic_type_str_", None)
        if kind in ("vec_t", "mat_t", "quat_t"):
            comp = t._wp_scalar_type_
            cname = self.gen.type_alias(comp)
            flat = np.asarray(value, dtype=np.float64 if _is_float(comp) else np.int64).ravel()
            if flat.size != int(np.prod(t._shape_)):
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
        """Conditionals and loops in place; each straight run between them in groups (:func:`schedule`
        when the kernel runs independent operations at once, else one operation a group)."""
        run: list = []
        for op in ops + [None]:
            if isinstance(op, (_Launch, _Zero, _Fill, _Copy)):
                run.append(op)
                continue
            if run:
                gen = self.gen
                groups = schedule(run, gen.group_items) if gen.concurrent else [[o] for o in run]
                for group in groups:
                    self.group(depth, group[::-1] if gen.reverse_groups else group)
                run = []
            if op is not None:
                getattr(self, "op_" + type(op).__name__.lstrip("_").lower())(depth, op)

    def group(self, depth: int, group: list) -> None:
        """Operations that touch nothing in common, one index space: the first's indices, then the
        second's from the next multiple of :data:`GROUP_ALIGN` (a warp on CUDA runs one operation's
        code only), ...; one barrier after all of them."""
        parts = [getattr(self, "part_" + type(op).__name__.lstrip("_").lower())(depth, op) for op in group]
        u = self.fresh()
        if len(parts) == 1:
            _label, count, body = parts[0]
            self.emit(depth, f"for _x@@_{u} in range(_lane, {count}, _bd):")
            body(depth + 1, f"_x@@_{u}")
        else:
            starts = ["0"]
            for k, (_label, count, _body) in enumerate(parts[:-1]):
                a = GROUP_ALIGN
                self.emit(depth, f"_s@@_{u}_{k + 1} = (({starts[k]} + {count} + {a - 1}) // {a}) * {a}")
                starts.append(f"_s@@_{u}_{k + 1}")
            self.emit(depth, f"for _x@@_{u} in range(_lane, {starts[-1]} + {parts[-1][1]}, _bd):")
            for k, (_label, count, body) in enumerate(parts):
                if k == 0:
                    self.emit(depth + 1, f"if _x@@_{u} < {count}:")
                elif k < len(parts) - 1:
                    self.emit(depth + 1, f"elif _x@@_{u} >= {starts[k]} and _x@@_{u} < {starts[k]} + {count}:")
                else:
                    self.emit(depth + 1, f"elif _x@@_{u} >= {starts[k]}:")
                body(depth + 2, f"_x@@_{u}" if k == 0 else f"(_x@@_{u} - {starts[k]})")
        label = " + ".join(label for label, _c, _b in parts)
        if len(parts) > 1:
            self.gen.joint.add(label)
        self.barrier(depth, label)

    def barrier(self, depth: int, label: str) -> None:
        self.emit(depth, "block_sync()")
        if self.gen.profile:  # lane 0 stamps the cycle counter once every lane has finished the operation
            self.emit(depth, "if _lane == 0:")
            self.emit(depth + 1, f"_prof[_r * _nsite + @S{len(self.sites)}@] = block_clock()")
            self.sites.append(label)

    # Each part_*: (label, index count expression, body(depth, index expression) emitting one index's work);
    # the tables' entries of the operation are taken (and its arrays' lines emitted) when it is called.
    def part_launch(self, depth: int, op: _Launch):
        kernel = op.kernel
        if kernel not in self.gen.twins:
            raise UnsupportedStep(f"kernel {kernel.key} has no twin")
        params = kernel.adj.args
        if len(params) != len(op.args):
            raise UnsupportedStep(f"kernel {kernel.key}: {len(op.args)} arguments for {len(params)} parameters")
        self.emit(depth, f"# {kernel.key}")  # (its size is in the tables: worlds of other sizes share the code)
        args = []
        for param, value in zip(params, op.args, strict=True):
            if isinstance(param.type, wp.array):
                args.append(self.array(depth, value, param.type.dtype, param.type.ndim))
            elif wp._src.types.is_array(param.type):
                raise UnsupportedStep(f"kernel {kernel.key}: parameter {param.label} of type {param.type}")
            else:
                args.append(self.scalar(value, param.type))
        _module, _name, ndim = self.gen.twins[kernel]
        u = self.fresh()
        dims = [self.i(d) for d in op.dim]
        if ndim not in (1, len(dims)):
            raise UnsupportedStep(f"kernel {kernel.key} unpacks {ndim} indices from a {len(dims)}-d launch")
        self.emit(depth, f"_n@@_{u} = {' * '.join(dims)}")
        alias = self.gen.kernel_alias(kernel)

        def body(d: int, x: str) -> None:
            index = [x]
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
        return f"{alias}()" if getattr(dtype, "_wp_generic_type_str_", None) else f"{alias}(0)"

    def part_zero(self, depth: int, op: _Zero):
        self.emit(depth, "# zero_()")
        a, zero = self._flat(depth, op.array), self._zero_of(op.array.dtype)
        return "zero_()", self.i(op.array.size), lambda d, x: self.emit(d, f"{a}[{x}] = {zero}")

    def part_fill(self, depth: int, op: _Fill):
        self.emit(depth, "# fill_()")
        a, u = self._flat(depth, op.array), self.fresh()
        self.emit(depth, f"_v@@_{u} = {self.scalar(op.value, op.array.dtype)}")
        return "fill_()", self.i(op.array.size), lambda d, x: self.emit(d, f"{a}[{x}] = _v@@_{u}")

    def part_copy(self, depth: int, op: _Copy):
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

    def op_if(self, depth: int, op: _If) -> None:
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

    def op_while(self, depth: int, op: _While) -> None:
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
        if isinstance(op, _Launch):
            out.setdefault(op.kernel, None)
        elif isinstance(op, _If):
            _kernels(op.on_true, out)
            _kernels(op.on_false, out)
        elif isinstance(op, _While):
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


def _plan_worlds(worlds, period, profile, twin_inline, concurrent, group_items, reverse_groups=False) -> list:
    """A :class:`_WorldPlan` per world (``launch_steps`` callables), their kernels' twins made once."""
    recorded = [record(f, period) for f in worlds]
    kernels: dict = {}
    for steps in recorded:
        _kernels([op for s in steps for op in s], kernels)
    twins = _twin_modules(list(kernels), twin_inline)
    return [
        _WorldPlan(steps, _Generator(twins, profile, concurrent, group_items, reverse_groups), period)
        for steps in recorded
    ]


def batched_steps(worlds, period: int, device, block_dim: int, **options) -> list[tuple[list[int], PersistentSteps]]:
    """The worlds (``launch_steps`` callables) as one :class:`PersistentSteps` per step structure:
    [(indices of its worlds, in order), kernel], the structures in the order of their first world."""
    plans = _plan_worlds(
        worlds,
        int(period),
        False,
        options.get("twin_inline"),
        options.get("concurrent", False),
        int(options.get("group_items") or block_dim),
        options.get("reverse_groups", False),
    )
    groups: dict = {}
    for w, plan in enumerate(plans):
        groups.setdefault(plan.structure, []).append(w)
    return [
        (
            members,
            PersistentSteps(
                [worlds[w] for w in members], period, device, block_dim, **options, _plans=[plans[w] for w in members]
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

    ``profile_steps`` > 0 builds a profiling twin (benchmarks only, one world): after every barrier,
    lane 0 writes the SM's cycle counter into a table of ``profile_steps`` rows, one per step of a launch
    (so a launch may then run at most that many steps); :meth:`profile` turns it into cycles per
    operation.  The stamps are stores only, so they lengthen no chain of dependent loads.
    ``module_options`` (benchmarks): extra Warp module options of the generated kernel, such as
    ``{"fast_math": True}``; they apply to every inlined twin.  ``twin_inline`` (benchmarks): Warp's
    inline hint of the twins (False: each twin's code once, called from each of its launches).

    ``concurrent``: operations of a straight run that touch no array in common (:func:`schedule`) run
    side by side, lane x taking index x of their joint index space, with one barrier after them, as
    long as their index counts together fit ``group_items`` (default: the block's lanes).  On one CPU
    lane they run one after another in an order the dependences allow, bit for bit the graph's.
    ``reverse_groups`` (tests): each such group in the other order, which changes a result only if two
    of its operations do depend on each other.
    """

    def __init__(
        self,
        launch_steps,
        period: int,
        device,
        block_dim: int,
        profile_steps: int = 0,
        module_options=None,
        twin_inline: bool | None = None,
        concurrent: bool = False,
        group_items: int | None = None,
        reverse_groups: bool = False,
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
        options = (twin_inline, concurrent, self.block_dim if group_items is None else int(group_items))
        plans = _plans if _plans is not None else _plan_worlds(worlds, self.period, profile, *options, reverse_groups)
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
        text = (
            "# Generated by warpdem.persistent: a period of steps as one kernel, one thread block per world.\n"
            "# Do not edit; it is written from the recorded launches of Simulation.launch_steps.\n"
            "import warp as wp\n"
            + f"from warpdem.kernels.block import {'block_clock, ' if profile else ''}block_sync\n"
            + f"wp.set_module_options({ {'enable_backward': False, **(module_options or {})}!r})\n"
            + "".join(line + "\n" for line in gen.imports)
            + "".join(f"{alias} = {expr}\n" for expr, alias in gen.types.items() if ":" not in expr)
            # launch_bounds: ptxas fits the registers to the block (at 512 threads, 128 a thread, spilling
            # the rest) instead of taking up to 255, which CUDA then refuses to launch above 256 threads
            + f"\n\n@wp.kernel(launch_bounds=({self.block_dim}, 1))\n"
            "def persistent_steps(_P: wp.array(dtype=wp.uint64), _I: wp.array(dtype=wp.int32), "
            f"_F: wp.array(dtype=wp.float64){structs}, _first: int, _count: int, _period: int, "
            "_nP: int, _nI: int, _nF: int):\n"
            "    _block, _lane = wp.tid()\n"
            "    _bd = wp.block_dim()\n"
            # world _block's tables start at _block times their lengths; its struct arguments at _block
            "    _oP = _block * _nP\n"
            "    _oI = _block * _nI\n"
            "    _oF = _block * _nF\n"
            + "".join(f"    _st{k} = _S{k}[_block]\n" for k in range(len(gen.struct_types)))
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
            wp.array([p.gen.structs[k] for p in plans], dtype=gen.structs[k]._cls, device=dev)
            for k in range(len(gen.struct_types))
        ]
        self._keep = [p.gen.keep for p in plans]
        self.sites = gen.sites
        #: the groups of operations that run side by side (``concurrent``), labelled "a + b + ..."
        self.joint_groups = sorted(gen.joint)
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
