"""The device operations a step is made of: kernel launches, copies, zero and fill, and the device-side
conditional and loop.

Each call goes straight to Warp, except while :func:`recording` is active on the calling thread: then
nothing runs and the operation, with its arguments, is appended to the recording; a conditional records
both branches and a loop its body.  A recording is the step as data (``warpdem.step.program``):
:func:`run` runs it again (what a captured graph holds), the persistent step kernel and the wide launches
over worlds are written from it.  The step's
code (the stage launchers of ``warpdem.kernels``, the solvers' step methods, ``Simulation``) calls
these instead of Warp's own, so the persistent step kernel sees every operation of a step without
intercepting Warp; ``tests/test_architecture.py`` checks that those modules call no launch-like Warp
function directly.
"""

from __future__ import annotations

import inspect
import threading
from contextlib import contextmanager

import numpy as np
import warp as wp

from .errors import SimulationError


class UnsupportedStep(SimulationError):
    """The step does something a batched launch (the persistent kernel, the wide launches) cannot replay
    (named in the message)."""


#: the Python scalar annotations of a kernel parameter and the Warp types they stand for (Warp's rule)
PYTHON_SCALARS = {int: wp.int32, float: wp.float32, bool: wp.bool}


class Launch:
    def __init__(self, kernel, dim, args, device=None):
        self.kernel, self.dim, self.args, self.device = kernel, dim, args, device


class Zero:
    def __init__(self, array):
        self.array = array


class Fill:
    def __init__(self, array, value):
        self.array, self.value = array, value


class Copy:
    def __init__(self, dest, src, dest_offset, src_offset, count):
        self.dest, self.src, self.dest_offset, self.src_offset, self.count = dest, src, dest_offset, src_offset, count


class If:
    def __init__(self, condition, on_true, on_false):
        self.condition, self.on_true, self.on_false = condition, on_true, on_false


class While:
    def __init__(self, condition, body):
        self.condition, self.body = condition, body


_local = threading.local()


def _stack() -> list | None:
    return getattr(_local, "stack", None)


@contextmanager
def recording():
    """Record instead of run, on this thread: yields the list the operations are appended to.  A recording
    inside another takes the operations of its block; the outer one goes on after it."""
    before = _stack()
    _local.stack = [[]]
    try:
        yield _local.stack[0]
    finally:
        _local.stack = before


def _nested(fn) -> list:
    stack = _stack()
    stack.append([])
    try:
        if fn is not None:
            if not callable(fn):
                raise TypeError("a recorded conditional or loop needs a callable body, not a captured graph")
            fn()
    finally:
        ops = stack.pop()
    return ops


def launch(kernel, dim, inputs=(), outputs=(), device=None) -> None:
    """``wp.launch(kernel, dim, inputs, outputs, device)``."""
    stack = _stack()
    if stack is None:
        wp.launch(kernel, dim=dim, inputs=inputs, outputs=outputs, device=device)
        return
    dims = (int(dim),) if np.isscalar(dim) else tuple(int(d) for d in dim)
    stack[-1].append(Launch(kernel, dims, [*inputs, *outputs], device))


def copy(dest, src, dest_offset: int = 0, src_offset: int = 0, count: int = 0) -> None:
    """``wp.copy(dest, src, dest_offset, src_offset, count)``."""
    stack = _stack()
    if stack is None:
        wp.copy(dest, src, dest_offset, src_offset, count)
        return
    stack[-1].append(Copy(dest, src, int(dest_offset), int(src_offset), int(count) or int(src.size)))


def zero(array) -> None:
    """``array.zero_()``."""
    stack = _stack()
    if stack is None:
        array.zero_()
    else:
        stack[-1].append(Zero(array))


def fill(array, value) -> None:
    """``array.fill_(value)``."""
    stack = _stack()
    if stack is None:
        array.fill_(value)
    else:
        stack[-1].append(Fill(array, value))


def capture_if(condition, on_true=None, on_false=None) -> None:
    """``wp.capture_if(condition, on_true, on_false)``: a branch on a device flag (callables)."""
    stack = _stack()
    if stack is None:
        wp.capture_if(condition, on_true=on_true, on_false=on_false)
    else:
        stack[-1].append(If(condition, _nested(on_true), _nested(on_false)))


def capture_while(condition, body) -> None:
    """``wp.capture_while(condition, body)``: a loop on a device flag (a callable)."""
    stack = _stack()
    if stack is None:
        wp.capture_while(condition, while_body=body)
    else:
        stack[-1].append(While(condition, _nested(body)))


def record(launch_steps, count: int) -> list[list]:
    """The operations of steps 0 .. count - 1, one list per step (``launch_steps(count, first)`` launches
    through :mod:`warpdem.ops`, which records instead of running inside :func:`warpdem.ops.recording`)."""
    steps = []
    for k in range(count):
        with recording() as recorded:
            launch_steps(1, k)
        steps.append(recorded)
    return steps


def run(program: list) -> None:
    """The recorded operations ``program`` (a :func:`recording`'s list) in order, through the functions
    above: run (graph-capturable: a conditional's and a loop's bodies become their callables), or, inside
    a recording, recorded again as they are."""
    for op in program:
        if isinstance(op, Launch):
            launch(op.kernel, op.dim, inputs=op.args, device=op.device)
        elif isinstance(op, Zero):
            zero(op.array)
        elif isinstance(op, Fill):
            fill(op.array, op.value)
        elif isinstance(op, Copy):
            copy(op.dest, op.src, op.dest_offset, op.src_offset, op.count)
        elif isinstance(op, If):
            on_false = (lambda body=op.on_false: run(body)) if op.on_false else None
            capture_if(op.condition, on_true=lambda body=op.on_true: run(body), on_false=on_false)
        elif isinstance(op, While):
            capture_while(op.condition, lambda body=op.body: run(body))
        else:
            raise TypeError(f"not a recorded operation: {op!r}")


def struct(cache: dict, cls, source=None, **fields):
    """The Warp struct ``cls`` holding ``fields`` (a launch argument), kept in ``cache`` under its fields'
    identities: the same object at every launch of the same arrays (a struct is packed once, and the
    persistent kernel's recording sees one argument), made again when an array is replaced.  The fields
    not given are ``source``'s attributes of the same names."""
    if source is not None:
        fields = {k: fields[k] if k in fields else getattr(source, k) for k in inspect.get_annotations(cls.cls)}
    key = (cls, *((k, id(v) if isinstance(v, wp.array) else v) for k, v in fields.items()))
    held = cache.get(key)
    if held is None:
        held = cache[key] = cls()
        for k, v in fields.items():
            setattr(held, k, v)
    return held
