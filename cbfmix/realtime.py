"""Process settings for the paced loops (agent, simulator): nothing the garbage collector does
may cost a control tick.

After start-up a process's heap holds numpy, scipy, PIQP and Zenoh's bindings: a full
collection walks all of it. Measured in one agent's loop on this project's 2-core machine
(k5_huil, 1500 ticks in process): a full collection took 66 ms, that is three missed ticks at
50 Hz; with :func:`freeze_heap` the longest collection was 1.6 ms (``benchmarks`` has no
table for this; ``tests/test_realtime.py`` checks the mechanism).
"""

from __future__ import annotations

import gc


def freeze_heap() -> int:
    """Collect once, then move every live object to the permanent generation, so that later
    collections only walk what the loop allocated. Returns the number of frozen objects."""
    gc.collect()
    gc.freeze()
    return gc.get_freeze_count()
