"""The long-lived heap kept out of the cyclic garbage collector's way.

A full collection walks every object the interpreter tracks. With torch, a model and its runtime
loaded that is hundreds of thousands of objects, and a collection stalls every thread for
hundreds of milliseconds: long enough for the event loop to miss tracker samples of every session
at once (they look lost past `lost_ms` and their streams restart) and for a model process to hold
its windows past their budget. What is alive once a process has loaded its models stays alive, so
it is moved to the collector's permanent generation, which collections do not walk.
"""

from __future__ import annotations

import gc


def freeze_long_lived() -> None:
    """Collect once, then exclude every object alive now from later collections."""
    gc.collect()
    gc.freeze()
