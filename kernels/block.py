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
