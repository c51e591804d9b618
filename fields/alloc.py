"""Device-side row reservation shared by the containers with a capacity and a 0-D live count."""

import taichi as ti


@ti.func
def ti_reserve_row(count, dropped, capacity):
    """Reserve one row of a dense container: its index, or -1 (and ``dropped`` + 1) when full.

    ``count``/``dropped``: 0-D i32 fields; ``capacity``: the static row count. An atomic add
    hands out the row; a refused thread takes its increment back, so ``count`` ends at most at
    capacity. Inside the appending loop ``count`` may read above capacity for a moment: read it
    only after the loop.
    """
    slot = ti.atomic_add(count[None], 1)
    if slot >= capacity:
        ti.atomic_sub(count[None], 1)
        ti.atomic_add(dropped[None], 1)
        slot = -1
    return slot
