"""A stage of the step: a ``wp.func`` of the thread index, and the kernel that launches it.

Every kernel of ``warpdem.kernels`` is written as a stage::

    @stage
    def integrate_particles(i: int, particle_inv_mass: wp.array(dtype=float), ...):
        ...

    @stage(indices=3)
    def generate_excess_pressure(i: int, j: int, k: int, ...):
        ...

The decorated name is the kernel (``wp.launch(integrate_particles, dim=n, ...)``), whose thread
``wp.tid()`` calls the function with its ``indices`` leading index arguments (0 to 3; 0 for a
stage with no index, launched with dim 1) and the kernel's own parameters.  The function is the
kernel's ``stage``: the persistent step kernel (``warpdem/persistent.py``) calls it in a loop over
the launch's indices, so the body of every stage is written once, for both.

The kernel is made with Warp's public :class:`warp.Kernel`, from a three-line function written out
of the stage's signature (its parameters, their annotations and the call), in the stage's module,
so it shares the module's options and its cache.  The kernel is forward-only (nothing in warpdem
is differentiated): Warp writes no adjoint code for it or for the functions it calls, which halves
the compile time.  The kernel calls a force-inlined copy of the function (left to the compiler, the
CPU build called ``build_neighbor_list``'s and ``predict_listed``'s out of line, copying their
struct arguments at every thread); the persistent kernel calls ``kernel.stage``, left to the
compiler (forced, the CPU compile of the seed's persistent kernel took 71 s instead of 18 s).
Warp compiles only the copy a module calls.  (For sm_90, 20 of the 30 kernels compile to the same
code as with the body written inside the kernel; the other ten differ by -0.2 to +2.4 kB:
``docs/notes/results.md``.)
"""

import inspect

import warp as wp

_INDEX_NAMES = ("_i0", "_i1", "_i2")


def stage(fn=None, *, indices: int = 1):
    """The kernel of the stage ``fn`` (see the module docstring); ``kernel.stage`` is its ``wp.func``
    and ``kernel.indices`` the number of index arguments it takes first."""
    if not 0 <= indices <= 3:
        raise ValueError(f"indices = {indices} must be 0, 1, 2 or 3 (the dimensions of a Warp launch)")

    def build(fn):
        params = list(inspect.signature(fn).parameters)
        if len(params) < indices:
            raise TypeError(f"stage {fn.__name__}: {len(params)} parameters, fewer than its {indices} indices")
        func = wp.func(fn, name=f"{fn.__name__}_stage")
        inlined = wp.func(fn, name=f"{fn.__name__}_inlined", inline=True)
        names = params[indices:]
        index = _INDEX_NAMES[:indices]
        text = f"def {fn.__name__}({', '.join(names)}):\n"
        if indices:
            text += f"    {', '.join(index)} = wp.tid()\n"
        text += f"    _stage({', '.join([*index, *names])})\n"
        scope = {"wp": wp, "_stage": inlined}
        exec(compile(text, f"<stage {fn.__module__}.{fn.__name__}>", "exec"), scope)  # noqa: S102
        launcher = scope[fn.__name__]
        annotations = inspect.get_annotations(fn, eval_str=True)
        launcher.__annotations__ = {n: annotations[n] for n in names}
        launcher.__module__, launcher.__qualname__, launcher.__doc__ = fn.__module__, fn.__qualname__, fn.__doc__
        module = wp.get_module(fn.__module__)
        kernel = wp.Kernel(launcher, key=fn.__name__, module=module, options={"enable_backward": False}, source=text)
        kernel.stage, kernel.inlined, kernel.indices, kernel.__doc__ = func, inlined, indices, fn.__doc__
        return kernel

    return build if fn is None else build(fn)
