"""The device operations a step is made of, as data: kernel launches, copies, zero and fill, and the
device-side conditional and loop.

A stage launcher returns the operations it makes (``[Launch(...), ...]``); ``warpdem.step.program``
joins them into the steps' program, the step as data.  :func:`run` runs a program through Warp
(graph-capturable: what a captured graph holds); the persistent step kernel (``warpdem/persistent.py``)
and the wide launches over worlds (``warpdem/wide.py``) are made from the same lists.  Set-up code
that launches once, outside any step, calls :func:`launch`, :func:`copy`, :func:`zero` and
:func:`fill`, which run at once.  The step's modules (the stage launchers, the solvers, ``Simulation``)
call these instead of Warp's own: ``tests/test_architecture.py`` checks that they call no launch-like
Warp function directly.
"""

from __future__ import annotations

import inspect

import numpy as np
import warp as wp

from .errors import SimulationError


class UnsupportedStep(SimulationError):
    """The step does something a batched launch (the persistent kernel, the wide launches) cannot replay
    (named in the message)."""


#: the Python scalar annotations of a kernel parameter and the Warp types they stand for (Warp's rule)
PYTHON_SCALARS = {int: wp.int32, float: wp.float32, bool: wp.bool}


class Launch:
    """``wp.launch(kernel, dim, inputs, outputs, device)``: ``args`` the inputs then the outputs."""

    def __init__(self, kernel, dim, inputs=(), outputs=(), device=None):
        self.kernel, self.device = kernel, device
        self.dim = (int(dim),) if np.isscalar(dim) else tuple(int(d) for d in dim)
        self.args = [*inputs, *outputs]


class Zero:
    """``array.zero_()``."""

    def __init__(self, array):
        self.array = array


class Fill:
    """``array.fill_(value)``."""

    def __init__(self, array, value):
        self.array, self.value = array, value


class Copy:
    """``wp.copy(dest, src, dest_offset, src_offset, count)`` (``count`` 0: all of ``src``)."""

    def __init__(self, dest, src, dest_offset: int = 0, src_offset: int = 0, count: int = 0):
        self.dest, self.src = dest, src
        self.dest_offset, self.src_offset, self.count = int(dest_offset), int(src_offset), int(count) or int(src.size)


class If:
    """``wp.capture_if(condition, ...)``: the operations ``on_true`` (else ``on_false``) when the device
    flag ``condition`` (an int32 array) is set."""

    def __init__(self, condition, on_true=(), on_false=()):
        self.condition, self.on_true, self.on_false = condition, list(on_true), list(on_false)


class While:
    """``wp.capture_while(condition, ...)``: the operations ``body`` while the device flag ``condition``
    is set."""

    def __init__(self, condition, body):
        self.condition, self.body = condition, list(body)


def record(program_of, count: int) -> list[list]:
    """Steps 0 .. count - 1 of ``program_of(first, count)`` (a program of those steps), one list per step."""
    return [list(program_of(k, 1)) for k in range(count)]


def run(program: list) -> None:
    """The operations ``program`` in order, through Warp (graph-capturable: a conditional's and a loop's
    bodies become their callables)."""
    for op in program:
        if isinstance(op, Launch):
            wp.launch(op.kernel, dim=op.dim, inputs=op.args, device=op.device)
        elif isinstance(op, Zero):
            op.array.zero_()
        elif isinstance(op, Fill):
            op.array.fill_(op.value)
        elif isinstance(op, Copy):
            wp.copy(op.dest, op.src, op.dest_offset, op.src_offset, op.count)
        elif isinstance(op, If):
            on_false = (lambda body=op.on_false: run(body)) if op.on_false else None
            wp.capture_if(op.condition, on_true=lambda body=op.on_true: run(body), on_false=on_false)
        elif isinstance(op, While):
            wp.capture_while(op.condition, while_body=lambda body=op.body: run(body))
        else:
            raise TypeError(f"not an operation: {op!r}")


def launch(kernel, dim, inputs=(), outputs=(), device=None) -> None:
    """``wp.launch(kernel, dim, inputs, outputs, device)`` now (set-up code)."""
    wp.launch(kernel, dim=dim, inputs=inputs, outputs=outputs, device=device)


def copy(dest, src, dest_offset: int = 0, src_offset: int = 0, count: int = 0) -> None:
    """``wp.copy(dest, src, dest_offset, src_offset, count)`` now (set-up code)."""
    wp.copy(dest, src, dest_offset, src_offset, count)


def zero(array) -> None:
    """``array.zero_()`` now (set-up code)."""
    array.zero_()


def fill(array, value) -> None:
    """``array.fill_(value)`` now (set-up code)."""
    array.fill_(value)


def struct(cache: dict, cls, source=None, **fields):
    """The Warp struct ``cls`` holding ``fields`` (a launch argument), kept in ``cache`` under its fields'
    identities: the same object at every launch of the same arrays (a struct is packed once, and the
    persistent kernel's program sees one argument), made again when an array is replaced.  The fields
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
