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
    extern __shared__ __align__(16) char warpdem_stage[];
    return (uint64_t)(warpdem_stage);
#else
    return fallback;
#endif
"""
)
def stage_base(fallback: wp.uint64) -> wp.uint64:
    """Start of the block's dynamic shared memory on CUDA (the persistent kernel reserves it with a
    shared tile, Warp's first, which starts there); ``fallback`` on the CPU."""
    ...


@wp.func
def copy_words(src: wp.uint64, dst: wp.uint64, count: int, lane: int, lanes: int):
    """``count`` 4-byte words from ``src`` to ``dst``, shared among the block's ``lanes``."""
    a = wp.array(ptr=src, shape=(count,), dtype=wp.int32)
    b = wp.array(ptr=dst, shape=(count,), dtype=wp.int32)
    for k in range(lane, count, lanes):
        b[k] = a[k]
