"""Many array copies in one launch (the overflow snapshot of a step call and its restore).

``copy_words`` copies the spans of a table at once: span k runs from address ``table[2 k]`` to address
``table[2 k + 1]`` over ``words[k]`` 32-bit words; thread (k, j) of a (spans, lanes) launch copies the
words j, j + lanes, ... of span k (one lane on the CPU, where a thread is a loop; on CUDA enough for
the longest span: ``warpdem.capacity.copy_lanes``).  Every state array holds a whole number of
32-bit words (float32, int32, vec3, float64, int64).
"""

import warp as wp

from .stage import stage


@stage(indices=2)
def copy_words(k: int, j: int, table: wp.array(dtype=wp.uint64), words: wp.array(dtype=int), lanes: int):
    n = words[k]
    src = wp.array(ptr=table[2 * k], shape=(n,), dtype=wp.uint32)
    dst = wp.array(ptr=table[2 * k + 1], shape=(n,), dtype=wp.uint32)
    for i in range(j, n, lanes):
        dst[i] = src[i]
