"""Block-level helpers for the persistent step kernel (``warpdem/persistent.py``).

The persistent kernel runs a whole stretch of steps in one thread block.  Between two stages
every thread of the block waits at :func:`block_sync`, a ``__syncthreads()`` on CUDA, which also
makes the global-memory writes of the block visible to all its threads (CUDA C++ Programming
Guide, "Synchronization Functions").  On the CPU the lanes of a block are fibers run in order on
one thread (``wp.config.enable_cpu_blocks``), and without it a block has one lane, for which the
barrier does nothing.
"""

import warp as wp


@wp.func_native("WP_TILE_SYNC();")
def block_sync(): ...


@wp.func_native(
    """
#if defined(__CUDA_ARCH__)
return clock64();
#else
return (long long)__builtin_readcyclecounter();
#endif
"""
)
def block_clock() -> wp.int64:
    """The SM's cycle counter (CUDA ``clock64()``); on the CPU the processor's time-stamp counter.
    Only the profiling build of the persistent kernel calls it (``PersistentSteps(profile_steps=...)``)."""
    ...
