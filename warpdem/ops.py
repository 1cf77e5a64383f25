"""The device operations a step is made of: kernel launches, copies, zero and fill, and the device-side
conditional and loop.

Each call goes straight to Warp, except while :func:`recording` is active on the calling thread
(``warpdem.persistent`` recording a step): then nothing runs and the operation, with its arguments,
is appended to the recording; a conditional records both branches and a loop its body.  The step's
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


class Launch:
    def __init__(self, kernel, dim, args):
        self.kernel, self.dim, self.args = kernel, dim, args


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
    """Record instead of run, on this thread: yields the list the operations are appended to."""
    if _stack() is not None:
        raise RuntimeError("warpdem.ops.recording() is already active on this thread")
    _local.stack = [[]]
    try:
        yield _local.stack[0]
    finally:
        _local.stack = None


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
    stack[-1].append(Launch(kernel, dims, [*inputs, *outputs]))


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
